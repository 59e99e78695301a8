"""Per-annotator quality statistics against answers computed by hand."""
from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from annotation.quality import annotator_quality, leave_one_out, straight_lined

# Three annotators, two objects, two attributes:
#            o1.a o1.b   o2.a o2.b
#   A         1    1      2    4      (rA1 straight-lined)
#   B         3    5      4    2
#   C         5    3      -    -
RESPONSES = {
    "rA1": ("A", "o1", {"a": 1, "b": 1}), "rA2": ("A", "o2", {"a": 2, "b": 4}),
    "rB1": ("B", "o1", {"a": 3, "b": 5}), "rB2": ("B", "o2", {"a": 4, "b": 2}),
    "rC1": ("C", "o1", {"a": 5, "b": 3}),
}
TIMES = pd.DataFrame({"response_id": ["rA1", "rA2", "rB1", "rB2"], "seconds": [3.0, 5.0, 30.0, 40.0]})


@pytest.fixture
def ratings():
    return pd.DataFrame([(rid, oid, who, attr, v) for rid, (who, oid, vals) in RESPONSES.items()
                         for attr, v in vals.items()],
                        columns=["response_id", "object_id", "annotator_id", "attribute", "value"])


def test_leave_one_out_means_by_hand(ratings):
    loo = leave_one_out(ratings).set_index(["annotator_id", "object_id", "attribute"])
    expected = {("A", "o1", "a"): (1, 4.0), ("A", "o1", "b"): (1, 4.0), ("A", "o2", "a"): (2, 4.0),
                ("A", "o2", "b"): (4, 2.0), ("B", "o1", "a"): (3, 3.0), ("B", "o1", "b"): (5, 2.0),
                ("B", "o2", "a"): (4, 2.0), ("B", "o2", "b"): (2, 4.0), ("C", "o1", "a"): (5, 2.0),
                ("C", "o1", "b"): (3, 3.0)}
    assert len(loo) == len(expected)
    for key, (value, others) in expected.items():
        assert loo.loc[key, "value"] == value and loo.loc[key, "others"] == pytest.approx(others)


def test_object_rated_by_one_person_has_no_leave_one_out_pair(ratings):
    solo = pd.DataFrame([("r9", "o9", "D", "a", 2)], columns=ratings.columns)
    loo = leave_one_out(pd.concat([ratings, solo]))
    assert "D" not in set(loo["annotator_id"])


def test_straight_lined_responses(ratings):
    s = straight_lined(ratings).set_index("response_id")["straight"]
    assert s.to_dict() == {"rA1": True, "rA2": False, "rB1": False, "rB2": False, "rC1": False}
    one = pd.DataFrame([("r1", "o1", "E", "a", 3)], columns=ratings.columns)
    assert not straight_lined(one)["straight"].any()  # a single rating is not a line


def test_annotator_quality_by_hand(ratings):
    q = annotator_quality(ratings, TIMES).set_index("annotator_id")
    assert q["responses"].to_dict() == {"A": 2, "B": 2, "C": 1}
    # A: values (1, 1, 2, 4) vs others (4, 4, 4, 2): |d| = 3, 3, 2, 2; r = -4 / sqrt(6 * 3)
    assert q.loc["A", "loo_mae"] == pytest.approx(2.5)
    assert q.loc["A", "loo_r"] == pytest.approx(-4 / math.sqrt(18))
    # B: (3, 5, 4, 2) vs (3, 2, 2, 4): |d| = 0, 3, 2, 2; r = -3.5 / sqrt(5 * 2.75)
    assert q.loc["B", "loo_mae"] == pytest.approx(1.75)
    assert q.loc["B", "loo_r"] == pytest.approx(-3.5 / math.sqrt(13.75))
    # C: two pairs only: |d| = 3, 0; too few for a correlation
    assert q.loc["C", "loo_mae"] == pytest.approx(1.5) and np.isnan(q.loc["C", "loo_r"])
    assert q["loo_pairs"].to_dict() == {"A": 4, "B": 4, "C": 2}
    assert q["straight_share"].to_dict() == {"A": 0.5, "B": 0.0, "C": 0.0}
    assert q["straight_lining"].to_dict() == {"A": True, "B": False, "C": False}
    assert q.loc["A", "median_seconds"] == 4.0 and q.loc["B", "median_seconds"] == 35.0
    assert np.isnan(q.loc["C", "median_seconds"])  # no time recorded: unknown, not fast
    assert q["too_fast_share"].iloc[:2].tolist() == [1.0, 0.0]
    assert q["too_fast"].to_dict() == {"A": True, "B": False, "C": False}


def test_thresholds_are_parameters(ratings):
    q = annotator_quality(ratings, TIMES, too_fast_seconds=3.5, straight_share=0.6)
    q = q.set_index("annotator_id")
    assert not q.loc["A", "straight_lining"]          # 0.5 < 0.6
    assert not q.loc["A", "too_fast"]                 # median 4 s >= 3.5 s
    assert q.loc["A", "too_fast_share"] == 0.5        # one of 3 s and 5 s is under 3.5 s


def test_a_worker_who_follows_the_crowd_correlates_and_a_constant_one_does_not():
    rng = np.random.default_rng(0)
    truth = rng.integers(1, 6, size=(30, 6))
    rows = []
    for w in range(8):
        for o in range(30):
            for a in range(6):
                v = truth[o, a] if w < 7 else 3          # worker 7 answers 3 everywhere
                if w < 7 and rng.random() < 0.2:
                    v = int(rng.integers(1, 6))
                rows.append((f"r{w}-{o}", f"o{o}", f"w{w}", f"a{a}", int(v)))
    q = annotator_quality(pd.DataFrame(rows, columns=["response_id", "object_id",
                                                      "annotator_id", "attribute", "value"]))
    q = q.set_index("annotator_id")
    assert (q.loc[[f"w{w}" for w in range(7)], "loo_r"] > 0.6).all()
    assert np.isnan(q.loc["w7", "loo_r"])                  # no variance: no correlation
    assert q.loc["w7", "straight_share"] == 1.0 and q.loc["w7", "straight_lining"]
    assert not q.loc["w0", "straight_lining"]
    assert q["median_seconds"].isna().all() and not q["too_fast"].any()  # no times given
