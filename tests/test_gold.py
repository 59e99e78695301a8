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


KEY = bytes(range(32))


@pytest.mark.parametrize("rate", [0.0, 0.05, 0.1, 1 / 3, 1.0])
def test_gold_due_keeps_each_workers_share_at_the_rate(rate):
    from annotation.gold import gold_due
    firsts = set()
    for w in ("ann-1", "ann-2", "ann-3", "ann-4"):
        gold, first = 0, None
        for n in range(200):
            if gold_due(w, n, gold, rate, key=KEY):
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
            gold_due(*args, key=KEY)
    for key in (b"", b"short", "a string key of enough length", None):
        with pytest.raises(ValueError, match="secret key"):
            gold_due("w", 3, 0, 0.1, key=key)


# ------------------------------------------------ issue 37.2: a schedule nobody can compute

def _positions(worker: str, rate: float, key: bytes, n: int = 400) -> list[int]:
    from annotation.gold import gold_due
    out, gold = [], 0
    for i in range(n):
        if gold_due(worker, i, gold, rate, key=key):
            out.append(i)
            gold += 1
    return out


def _old_formula_positions(worker: str, rate: float, n: int = 400) -> list[int]:
    """What the code before issue 37 served: a phase from sha256 of the public seed "gold" and
    the worker id, the same for every store; anyone could run this for a new worker id."""
    import hashlib
    u = int.from_bytes(hashlib.sha256(f"gold\x1f{worker}".encode()).digest()[:8], "big") / 2.0**64
    out, gold = [], 0
    for i in range(n):
        if int(np.floor(rate * (i + 1) + u)) > gold:
            out.append(i)
            gold += 1
    return out


def test_gold_positions_are_not_the_public_formulas():
    """40 new worker ids at the documented rate 0.1: the old formula predicted every one of
    them; with the schedule keyed by a secret it predicts almost none."""
    import os
    key = os.urandom(32)
    workers = [f"new-worker-{i}" for i in range(40)]
    exact = sum(_positions(w, 0.1, key) == _old_formula_positions(w, 0.1) for w in workers)
    assert exact <= 1
    # position by position, a guess from the old formula is right about as often as chance
    # (one position in each stretch of ten: 1 in 10)
    hits = total = 0
    for w in workers:
        mine, guess = _positions(w, 0.1, key), _old_formula_positions(w, 0.1)
        hits += len(set(mine) & set(guess))
        total += len(mine)
    assert hits / total < 0.2, hits / total


def test_different_secrets_give_different_schedules_and_one_secret_the_same():
    import os
    k1, k2 = os.urandom(32), os.urandom(32)
    workers = [f"w{i}" for i in range(20)]
    assert all(_positions(w, 0.1, k1) == _positions(w, 0.1, bytes(k1)) for w in workers)
    differ = sum(_positions(w, 0.1, k1) != _positions(w, 0.1, k2) for w in workers)
    assert differ == len(workers)


def test_one_gold_position_says_nothing_about_the_next():
    """Knowing where a worker's first gold item fell does not fix the later ones (a fixed
    phase made them every 1/rate objects after it): the gaps vary."""
    import os
    gaps = set()
    for w in ("a", "b", "c"):
        p = _positions(w, 0.1, os.urandom(32))
        gaps |= set(np.diff(p).tolist())
    assert len(gaps) >= 5 and min(gaps) >= 1 and max(gaps) <= 19


# --------------------------------------------------- issue 37.13: answers no rating can match

@pytest.mark.parametrize("column, bad, match", [
    ("value", True, r"gold row 0: value True is a yes/no, not a number"),
    ("value", np.bool_(True), r"gold row 0: value True is a yes/no"),
    ("tolerance", False, r"gold row 0: tolerance False is a yes/no"),
])
def test_yes_no_values_are_refused_not_read_as_one(column, bad, match):
    frame = GOLD.iloc[:1].astype(object)
    frame.loc[0, column] = bad
    with pytest.raises(ValueError, match=match):
        check_gold(frame)


@pytest.mark.parametrize("value, tolerance, least", [(2.5, 0, 0.5), (2.5, 0.4, 0.5), (4.3, 0.2, 0.3)])
def test_an_answer_no_whole_point_rating_can_match_is_refused(value, tolerance, least):
    frame = GOLD.iloc[:1].assign(value=[value], tolerance=[tolerance])
    with pytest.raises(ValueError, match=rf"gold row 0: value {value:g} with tolerance "
                                         rf"{tolerance:g} matches no rating .*at least {least:g}"):
        check_gold(frame)


@pytest.mark.parametrize("value, tolerance", [(2.5, 0.5), (4.3, 0.3), (3, 0), (1.5, 2)])
def test_answers_some_rating_can_match_are_kept(value, tolerance):
    out = check_gold(GOLD.iloc[:1].assign(value=[value], tolerance=[tolerance]))
    assert out[["value", "tolerance"]].values.tolist() == [[value, tolerance]]
    r = _ratings([("o1", "a", "x", max(1, int(np.ceil(value - tolerance - 1e-9))))])
    assert gold_accuracy(r, out)["gold_correct"].iloc[0] == 1  # and one does


# ------------------------------------- gold marked (or refilled) late: no burst of gold items

@pytest.mark.parametrize("rate", [0.05, 0.1, 0.3, 1 / 3, 0.5])
def test_gold_appearing_late_is_served_at_the_rate_not_in_a_burst(rate):
    """Gold marked only after a worker has 200 objects: the old code served them gold until
    caught up (22 gold objects in a row at 0.1, the same run for everyone). Now, from the
    first object after gold appears, at most one gold item falls in each stretch of 1/rate
    objects (two in a row only where one stretch's item is its last object and the next one's
    its first, as on the schedule itself), the share stays at the rate, and workers still meet
    gold at different places."""
    from annotation.gold import gold_due
    window = int(np.ceil(1 / rate))
    firsts = set()
    for w in [f"late-{i}" for i in range(40)]:
        gold, got = 0, []
        for n in range(200, 500):
            due = gold_due(w, n, gold, rate, key=KEY)
            gold += due
            got.append(due)
        firsts.add(got.index(True))
        if float(200 * rate).is_integer():       # 200 begins a stretch: one item in it
            assert sum(got[:window]) <= 1, (w, got[:window])
        for i in range(len(got) - window + 1):   # never more than the schedule's own two
            assert sum(got[i:i + window]) <= 2, (w, i)
        assert abs(sum(got) - rate * 300) < 2, (w, sum(got))
    assert len(firsts) > 1


def test_the_reviewers_case_has_no_run_of_gold():
    from annotation.gold import gold_due
    gold, got = 0, ""
    for n in range(200, 230):
        due = gold_due("w1", n, gold, 0.1, key=KEY)
        gold += due
        got += "G" if due else "."
    assert got.count("G") == 3 and "GG" not in got, got
