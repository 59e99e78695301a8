"""The retrieval sampler: distinct candidates, the target once, deterministic, order-free."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from evaluation.protocol import sample_trials


def _frames(n_objects=6, per_object=4):
    pool = pd.DataFrame({"object_id": [f"c{i}" for i in range(n_objects)] +
                         [f"k{i}" for i in range(n_objects)],
                         "class": ["couch"] * n_objects + ["car"] * n_objects})
    desc = pd.DataFrame([{"response_id": f"r-{o}-{j}", "object_id": o, "class": c}
                         for o, c in pool.itertuples(index=False) for j in range(per_object)])
    return desc, pool


def test_candidates_are_distinct_same_class_with_the_target_once():
    desc, pool = _frames()
    trials = sample_trials(desc, pool, seed=3)
    cls = dict(pool.itertuples(index=False))
    for t in trials.itertuples():
        assert len(t.candidates) == 3 == len(set(t.candidates))
        assert t.candidates.count(t.object_id) == 1 and t.candidates[t.target_index] == t.object_id
        assert {cls[c] for c in t.candidates} == {t._3}
    # the target's position is spread over all slots
    assert set(trials["target_index"]) == {0, 1, 2}


def test_deterministic_and_independent_of_other_rows():
    desc, pool = _frames()
    a = sample_trials(desc, pool, seed=1)
    b = sample_trials(desc.sample(frac=1.0, random_state=0), pool, seed=1).set_index("response_id")
    assert all(b.loc[r, "candidates"] == c for r, c in zip(a["response_id"], a["candidates"]))
    part = sample_trials(desc.iloc[:5], pool, seed=1)
    assert list(part["candidates"]) == list(a["candidates"].iloc[:5])
    other = sample_trials(desc, pool, seed=2)
    assert list(other["candidates"]) != list(a["candidates"])


def test_refuses_a_pool_too_small_or_a_target_outside_it():
    desc, pool = _frames(n_objects=2)
    with pytest.raises(ValueError, match="needs 3"):
        sample_trials(desc, pool)
    desc, pool = _frames()
    with pytest.raises(ValueError, match="not in the couch pool"):
        sample_trials(desc, pool[pool["object_id"] != "c0"])


def test_random_scorer_gets_a_third_top1():
    desc, pool = _frames(n_objects=20, per_object=150)
    trials = sample_trials(desc, pool, seed=0)
    rng = np.random.default_rng(0)
    picks = rng.integers(0, 3, len(trials))
    assert abs(np.mean(picks == trials["target_index"].to_numpy()) - 1 / 3) < 0.02


def test_27_2_real_probe_trials_are_every_pair_of_other_real_objects():
    from itertools import combinations

    from evaluation.protocol import real_probe_trials
    pool = pd.DataFrame({"object_id": [f"r{i}" for i in range(5)], "class": "car"})
    desc = pd.DataFrame([{"response_id": f"d-{o}-{j}", "object_id": o, "class": "car"}
                         for o in list(pool["object_id"]) + ["proxy9"] for j in range(2)])
    trials = real_probe_trials(desc, pool, seed=0)
    assert len(trials) == 5 * 2 * 6                       # C(4, 2) = 6 distractor pairs each
    assert "proxy9" not in set(trials["object_id"])      # not a real object: no probe trial
    for rid, g in trials.groupby("response_id"):
        oid = g["object_id"].iloc[0]
        pairs = {tuple(sorted(c for c in cands if c != oid)) for cands in g["candidates"]}
        assert pairs == set(combinations(sorted(set(pool["object_id"]) - {oid}), 2))
        for cands, t in zip(g["candidates"], g["target_index"]):
            assert cands[t] == oid and len(set(cands)) == 3
    assert set(trials["target_index"]) == {0, 1, 2}
    again = real_probe_trials(desc.iloc[::-1], pool, seed=0)
    key = lambda f: sorted(zip(f["response_id"], map(tuple, f["candidates"])))  # noqa: E731
    assert key(again) == key(trials)                      # independent of row order
    capped = real_probe_trials(desc, pool, seed=0, max_pairs=4)
    assert capped.groupby("response_id").size().eq(4).all()
    assert real_probe_trials(desc, pool.iloc[:2], seed=0).empty   # fewer than three objects
