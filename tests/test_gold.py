"""Gold items (annotation.gold): the table's checks, each worker's gold accuracy, and flags."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from annotation.gold import check_gold, gold_accuracy

GOLD = pd.DataFrame({"object_id": ["o1", "o1", "o2"], "attribute": ["x", "y", "x"],
                     "value": [5, 1, 3], "tolerance": [1, 0, 1]})


def _ratings(rows):
    return pd.DataFrame(rows, columns=["object_id", "annotator_id", "attribute", "value"])


def test_known_answers_with_tolerances():
    r = _ratings([
        ("o1", "a", "x", 4), ("o1", "a", "y", 1), ("o2", "a", "x", 2),   # 4 vs 5 ±1, exact, 2 vs 3 ±1
        ("o1", "b", "x", 3), ("o1", "b", "y", 2), ("o2", "b", "x", 5),   # all off
        ("o3", "c", "x", 1),                                               # no gold rated
    ])
    out = gold_accuracy(r, GOLD, min_ratings=1).set_index("worker_id")
    assert list(out.index) == ["a", "b"]
    assert out.loc["a", "gold_correct"] == 3 and out.loc["a", "gold_accuracy"] == 1.0
    assert out.loc["b", "gold_correct"] == 0 and out.loc["b", "gold_mae"] == pytest.approx(5 / 3)
    assert not out.loc["a", "flagged"] and out.loc["b", "flagged"]


def test_flag_needs_enough_gold_ratings():
    r = _ratings([("o1", "b", "x", 1), ("o1", "b", "y", 5)])
    out = gold_accuracy(r, GOLD)  # default minimum is more than two
    assert out["gold_accuracy"].iloc[0] == 0.0 and not out["flagged"].iloc[0]
    assert gold_accuracy(r, GOLD, min_ratings=2)["flagged"].iloc[0]


def test_no_gold_rated_gives_an_empty_table():
    out = gold_accuracy(_ratings([("o9", "a", "x", 3)]), GOLD)
    assert out.empty and "gold_accuracy" in out.columns


@pytest.mark.parametrize("change, match", [
    ({"value": [5, 0, 3]}, "gold row 1: value 0 is not within 1..5"),
    ({"tolerance": [1, -1, 1]}, "gold row 1: tolerance -1 is not within 0..2"),
    ({"tolerance": [1, 0, 3]}, "gold row 2: tolerance 3"),
    ({"value": [5, 1, "high"]}, "gold row 2: value high"),
    ({"attribute": ["x", "x", "x"], "object_id": ["o1", "o1", "o2"]}, "gold row 1: .* is gold twice"),
    ({"object_id": ["o1", " ", "o2"]}, "gold row 1: object_id is empty"),
])
def test_bad_gold_rows_are_refused_by_position(change, match):
    with pytest.raises(ValueError, match=match):
        check_gold(GOLD.assign(**change))
    with pytest.raises(ValueError, match="lacks column"):
        check_gold(GOLD.drop(columns="tolerance"))


def test_gold_flags_injected_spammers_in_the_simulated_crowd():
    """Gold = the rounded true score ±1 on a tenth of the objects: injected uniform spammers are
    flagged far more often than the rest of the demo's pool."""
    from evaluation.studies.worker_model import bad_worker_pool, simulate_crowd
    ratings, truth = simulate_crowd(0, 0.2, "spammer", n_objects=100)
    _, spammers = bad_worker_pool(0, 0.2, "spammer")
    objs = sorted(truth["object_id"].unique())[::10]
    g = truth[truth["object_id"].isin(objs)]
    gold = pd.DataFrame({"object_id": g["object_id"], "attribute": g["attribute"],
                         "value": np.clip(np.rint(g["score"]), 1, 5), "tolerance": 1.0})
    out = gold_accuracy(ratings, gold, min_ratings=6)
    is_spam = out["worker_id"].isin(spammers)
    assert is_spam.sum() >= 20 and (~is_spam).sum() >= 100
    assert out.loc[is_spam, "flagged"].mean() > 0.7
    assert out.loc[~is_spam, "flagged"].mean() < 0.1


@pytest.mark.parametrize("rate", [0.0, 0.05, 0.1, 1 / 3, 1.0])
def test_gold_due_keeps_each_workers_share_at_the_rate(rate):
    from annotation.gold import gold_due
    firsts = set()
    for w in ("ann-1", "ann-2", "ann-3", "ann-4"):
        gold, first = 0, None
        for n in range(200):
            if gold_due(w, n, gold, rate):
                gold += 1
                first = n if first is None else first
            assert abs(gold - rate * (n + 1)) < 1.0     # never a whole item off the rate
        firsts.add(first)
    if 0 < rate < 0.5:
        assert len(firsts) > 1                           # workers meet gold at different places


def test_gold_due_refuses_impossible_counts():
    from annotation.gold import gold_due
    for args in [("w", 3, 4, 0.1), ("w", -1, 0, 0.1), ("w", 3, 0, 1.5), ("w", 3, 0, float("nan"))]:
        with pytest.raises(ValueError):
            gold_due(*args)
