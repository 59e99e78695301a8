"""evaluation.metrics against known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation.metrics import (accuracy_with_ci, attribute_f1, iou, topk_hits, voxel_iou,
                                wilson_interval)


def test_iou():
    a = np.zeros((4, 4, 4), bool); a[:2] = True
    b = np.zeros((4, 4, 4), bool); b[1:3] = True
    assert iou(a, b) == pytest.approx(1 / 3)
    assert iou(a, a) == 1.0
    assert iou(np.zeros_like(a), np.zeros_like(a)) == 1.0


def test_voxel_iou_is_per_object_and_agrees_with_iou():
    rng = np.random.default_rng(0)
    a, b = rng.random((5, 4, 4, 4)) < 0.5, rng.random((5, 4, 4, 4))
    per = voxel_iou(a, b)
    assert per.shape == (5,)
    assert all(per[i] == pytest.approx(iou(a[i], b[i] > 0.5)) for i in range(5))


def test_wilson_matches_the_textbook_formula():
    k, n, z = 30, 100, 1.959963984540054
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(centre - half, abs=1e-9) and high == pytest.approx(centre + half, abs=1e-9)
    assert (round(low, 4), round(high, 4)) == (0.2189, 0.3958)
    assert wilson_interval(0, 10)[0] == 0.0 and 0 < wilson_interval(0, 10)[1] < 0.35
    assert all(math.isnan(x) for x in wilson_interval(0, 0))


def test_topk_counts_ties_against_the_target():
    scores = np.array([[0.9, 0.1, 0.0], [0.2, 0.5, 0.1], [0.3, 0.3, 0.3]])
    target = np.array([0, 0, 1])
    assert topk_hits(scores, target, 1).tolist() == [True, False, False]
    assert topk_hits(scores, target, 2).tolist() == [True, True, False]
    assert topk_hits(scores, target, 3).tolist() == [True, True, True]


def test_tie_rules_for_scorers_with_few_values():
    """Regression: the label-fit yardstick scores binary label vectors, which tie often; with
    ties against the target it fell to 45% on AMT airplanes where random tie-breaking gives 60%
    and ties-as-hits (the issue's convention) 77%."""
    scores = np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 2.0, 2.0]])
    target = np.array([0, 2, 1])
    assert topk_hits(scores, target, 1, "for").tolist() == [True, True, True]
    assert topk_hits(scores, target, 2, "for").tolist() == [True, True, True]
    assert topk_hits(scores, target, 1, "against").tolist() == [False, False, False]
    many = np.repeat(scores, 20000, axis=0)
    hits = topk_hits(many, np.repeat(target, 20000), 1, "random", np.random.default_rng(0))
    rates = hits.reshape(3, 20000).mean(axis=1)        # 1/2, 1/3, 1/2 of a tied top
    assert np.allclose(rates, [1 / 2, 1 / 3, 1 / 2], atol=0.015)
    with pytest.raises(ValueError, match="needs rng"):
        topk_hits(scores, target, 1, "random")
    with pytest.raises(ValueError, match="ties must be"):
        topk_hits(scores, target, 1, "maybe")


def test_random_scores_get_a_third_and_two_thirds():
    rng = np.random.default_rng(1)
    scores = rng.random((30000, 3))
    target = rng.integers(0, 3, 30000)
    top1 = accuracy_with_ci(topk_hits(scores, target, 1))
    top2 = accuracy_with_ci(topk_hits(scores, target, 2))
    assert top1["ci_low"] < 1 / 3 < top1["ci_high"] and abs(top1["value"] - 1 / 3) < 0.01
    assert top2["ci_low"] < 2 / 3 < top2["ci_high"] and abs(top2["value"] - 2 / 3) < 0.01


def test_attribute_f1_weighted_and_positive():
    y = np.array([1, 1, 1, 0, 0, 0, 0, 0])
    p = np.array([1, 1, 0, 0, 0, 0, 0, 1])
    f = attribute_f1(y, p)
    # positive class: precision 2/3, recall 2/3; negative: precision 4/5, recall 4/5
    assert f["f1_positive"] == pytest.approx(2 / 3)
    assert f["f1_weighted"] == pytest.approx((3 * 2 / 3 + 5 * 0.8) / 8)


def test_human_trials_become_a_full_view_row():
    import pandas as pd

    from evaluation.evaluate import Rows, human_baseline
    trials = pd.DataFrame({"class": ["couch"] * 5 + ["car"], "split": ["test"] * 4 + ["dev", "test"],
                           "correct": [True, True, False, True, True, False]})
    out = Rows("r", [])
    human_baseline(out, trials, "couch")
    (row,) = out.rows
    assert (row["model"], row["condition"], row["metric"], row["n"]) == ("human", "full-view", "top1", 4)
    assert row["value"] == 0.75 and (row["ci_low"], row["ci_high"]) == pytest.approx(wilson_interval(3, 4))
    out = Rows("r", [])
    human_baseline(out, trials, "airplane")
    assert out.rows == []


def test_distinct_labels_marks_trials_a_label_scorer_cannot_tie():
    """Trial 0: every distractor differs somewhere; trial 1: candidate 2 has the target's
    labels; trial 2: a NaN (dropped tie) matches only a NaN in the same place."""
    from evaluation.evaluate import distinct_labels
    nan = np.nan
    labels = np.array([[1, 0, 1], [1, 0, 0], [0, 0, 1], [1, 0, 1], [1, nan, 1], [1, 1, 1]])
    rows = np.array([[0, 1, 2], [0, 1, 3], [4, 0, 5]])
    target = np.array([0, 0, 0])
    assert distinct_labels(labels, rows, target).tolist() == [True, False, True]
    rows2 = np.array([[4, 4, 0]])  # two rows with the same NaN pattern tie
    assert distinct_labels(labels, rows2, np.array([1])).tolist() == [False]


# ----------------------------------------------------------------- cluster bootstrap (27.2)

def test_27_2_cluster_bootstrap_with_one_object_per_trial_is_the_ordinary_interval():
    """Known answer: independent trials (each its own object), p = 0.6, n = 400: the interval
    is the binomial one, half-width 1.96 * sqrt(p (1 - p) / n) = 0.048, as Wilson's."""
    from evaluation.metrics import cluster_bootstrap, wilson_interval
    hits = np.arange(400) % 5 < 3
    low, high = cluster_bootstrap(hits, np.arange(400), n_boot=4000, seed=1)
    half = 1.96 * np.sqrt(0.6 * 0.4 / 400)
    assert (high - low) / 2 == pytest.approx(half, rel=0.1)
    w = wilson_interval(240, 400)
    assert low == pytest.approx(w[0], abs=0.01) and high == pytest.approx(w[1], abs=0.01)


def test_27_2_cluster_bootstrap_counts_objects_not_trials():
    """Known answer: 20 objects, 50 trials each, every trial of an object hit or missed alike
    (10 objects of each): the data hold 20 independent outcomes, so the half-width is
    1.96 * sqrt(0.25 / 20) = 0.219, seven times Wilson's over the 1,000 trials (0.031)."""
    from evaluation.metrics import accuracy_with_ci, cluster_bootstrap
    objects = np.repeat(np.arange(20), 50)
    hits = objects % 2 == 0
    low, high = cluster_bootstrap(hits, objects, n_boot=4000, seed=2)
    assert (high - low) / 2 == pytest.approx(1.96 * np.sqrt(0.25 / 20), rel=0.15)
    wilson = accuracy_with_ci(hits)
    assert (wilson["ci_high"] - wilson["ci_low"]) / 2 < 0.035
    boot = accuracy_with_ci(hits, clusters=objects, seed=2)
    assert boot["value"] == 0.5 and boot["n"] == 1000 and boot["ci_low"] == low


def test_27_2_cluster_bootstrap_with_all_candidates():
    """Trials depending on three objects each (multiway weights): deterministic per seed,
    the estimate inside, all hits give (1, 1), no trials give NaN, and shapes are checked."""
    from evaluation.metrics import cluster_bootstrap
    rng = np.random.default_rng(0)
    cands = np.array([rng.choice(12, 3, replace=False) for _ in range(600)])
    hits = rng.random(600) < 0.7
    a = cluster_bootstrap(hits, cands, seed=5)
    assert a == cluster_bootstrap(hits, cands, seed=5) and a != cluster_bootstrap(hits, cands, seed=6)
    assert a[0] < hits.mean() < a[1]
    # 12 objects, not 600 trials: wider than the independent-trials interval
    assert a[1] - a[0] > 2 * 1.96 * np.sqrt(0.21 / 600)
    assert cluster_bootstrap(np.ones(30, bool), cands[:30]) == (1.0, 1.0)
    assert all(np.isnan(cluster_bootstrap([], np.zeros((0, 3)))))
    with pytest.raises(ValueError, match="5 cluster rows for 6 trials"):
        cluster_bootstrap(np.ones(6), np.zeros((5, 3)))
    ids = np.array([[f"obj{i:02d}" for i in row] for row in cands])   # ids as strings, same order
    assert cluster_bootstrap(hits, ids, seed=5) == a
