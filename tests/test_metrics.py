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
