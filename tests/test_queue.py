"""annotation.queue: the annotation queue's policies (pure; arrays in, indices out)."""
from __future__ import annotations

import numpy as np
import pytest

from annotation.queue import (POLICIES, attribute_entropy, choose, hash_order,
                              least_annotated_order)

IDS = [f"obj-{i:03d}" for i in range(40)]


# ------------------------------------------------------------------------------- random

def test_random_is_stable_per_worker_and_differs_between_workers():
    a = choose("random", IDS, 40, worker="w1")
    assert sorted(a.tolist()) == list(range(40))  # a permutation
    assert np.array_equal(a, choose("random", IDS, 40, worker="w1"))  # a rerun: the same
    assert not np.array_equal(a, choose("random", IDS, 40, worker="w2"))
    assert not np.array_equal(a, choose("random", IDS, 40, worker="w1", seed=1))
    assert np.array_equal(choose("random", IDS, 5, worker="w1"), a[:5])
    assert len(choose("random", IDS, 0)) == 0


def test_random_order_does_not_depend_on_which_other_objects_exist():
    full = [IDS[i] for i in hash_order(IDS, 0, "w")]
    some = IDS[::3]
    sub = [some[i] for i in hash_order(some, 0, "w")]
    assert sub == [o for o in full if o in set(some)]


@pytest.mark.parametrize("policy", POLICIES)
def test_exclusion_is_honoured_as_a_mask_or_as_indices(policy):
    rng = np.random.default_rng(0)
    counts, u = rng.integers(0, 12, 40), rng.uniform(0, 1, 40)
    X = rng.normal(size=(40, 3))
    kw = dict(counts=counts, uncertainty=u, features=X, worker="w")
    ex = np.zeros(40, dtype=bool)
    ex[::2] = True
    by_mask = choose(policy, IDS, 40, exclude=ex, **kw)
    by_index = choose(policy, IDS, 40, exclude=np.flatnonzero(ex), **kw)
    assert sorted(by_mask.tolist()) == list(range(1, 40, 2))
    assert np.array_equal(by_mask, by_index)
    assert len(choose(policy, IDS, 40, exclude=np.ones(40, bool), **kw)) == 0
    assert np.array_equal(choose(policy, IDS, 40, exclude=[], **kw), choose(policy, IDS, 40, **kw))


# ------------------------------------------------------------------------ least-annotated

def test_least_annotated_fewest_first_full_ones_last_ties_hashed():
    ids = IDS[:8]
    counts = np.array([3, 0, 12, 1, 0, 10, 3, 9])
    got = choose("least-annotated", ids, 8, counts=counts, target=10, worker="w")
    assert counts[got].tolist() == [0, 0, 1, 3, 3, 9, 12, 10] or \
        counts[got].tolist() == [0, 0, 1, 3, 3, 9, 10, 12]
    assert set(got[-2:].tolist()) == {2, 5}  # at or over the target: after every open one
    rank = {o: k for k, o in enumerate(hash_order(ids, 0, "w").tolist())}
    assert rank[got[0]] < rank[got[1]] and rank[got[3]] < rank[got[4]]  # ties: the hash order
    assert rank[got[6]] < rank[got[7]]  # the full ones are not ordered by count, by the hash
    # another worker breaks the ties differently, never the counts
    other = choose("least-annotated", ids, 8, counts=counts, target=10, worker="w-other")
    assert sorted(counts[other][:5].tolist()) == counts[other][:5].tolist()
    assert np.array_equal(least_annotated_order(ids, counts, 10, 0, "w"), got)


def test_least_annotated_without_counts_is_the_random_order():
    assert np.array_equal(choose("least-annotated", IDS, 10, worker="w"),
                          choose("random", IDS, 10, worker="w"))


# -------------------------------------------------------------------------------- active

def test_attribute_entropy_in_bits():
    h = attribute_entropy(np.array([[0.5] * 6, [0.0] * 3 + [1.0] * 3, [0.5, 0.5, 0, 0, 1, 1]]))
    np.testing.assert_allclose(h, [1.0, 0.0, 1 / 3], atol=1e-9)
    assert attribute_entropy(np.array([[0.9]]))[0] == pytest.approx(0.4689955935892812)
    with pytest.raises(ValueError, match="must be \\(objects, attributes\\)"):
        attribute_entropy(np.array([0.5, 0.5]))


def test_active_prefers_high_entropy():
    u = np.array([0.2, 0.9, 0.5, 0.7, 0.1])
    got = choose("active", IDS[:5], 5, counts=np.zeros(5), uncertainty=u, diversity=0.0)
    assert got.tolist() == [1, 3, 2, 0, 4]
    # the same without features at the default diversity: nothing to spread over
    assert np.array_equal(choose("active", IDS[:5], 5, uncertainty=u), got)
    # objects at the target are not asked about again first, however unsure the model is
    counts = np.array([0, 10, 0, 0, 0])
    got = choose("active", IDS[:5], 5, counts=counts, target=10, uncertainty=u, diversity=0)
    assert got.tolist() == [3, 2, 0, 4, 1]


def _two_clusters():
    """Ten objects: 0-5 close together and unsure (0.90-0.95), 6-9 far away and less unsure."""
    rng = np.random.default_rng(3)
    X = np.vstack([rng.normal(0, 0.05, (6, 4)), rng.normal(0, 0.05, (4, 4)) + 10.0])
    u = np.r_[np.linspace(0.95, 0.90, 6), np.linspace(0.70, 0.60, 4)]
    return X, u


def test_active_spreads_a_batch_over_the_feature_space():
    X, u = _two_clusters()
    ids = IDS[:10]
    pure = choose("active", ids, 4, uncertainty=u, features=X, diversity=0.0)
    assert pure.tolist() == [0, 1, 2, 3]  # uncertainty sampling: four near-identical objects
    spread = choose("active", ids, 4, uncertainty=u, features=X, diversity=0.5)
    assert spread[0] == 0 and len(set(spread.tolist()) & set(range(6, 10))) >= 1
    assert spread[1] in range(6, 10)  # the second pick covers the other cluster at once
    # an annotated object in the far cluster already covers it: the batch stays in the near one
    covered = choose("active", ids, 3, uncertainty=u, features=X, diversity=0.5,
                     annotated=np.array([9]), exclude=np.array([9]))
    assert set(covered.tolist()) <= set(range(6))
    with_mask = choose("active", ids, 3, uncertainty=u, features=X, diversity=0.5,
                       annotated=np.arange(10) == 9, exclude=np.arange(10) == 9)
    assert np.array_equal(covered, with_mask)


def test_active_puts_unscored_objects_after_scored_ones_in_least_annotated_order():
    ids = IDS[:8]
    u = np.array([np.nan, 0.3, np.nan, 0.8, np.nan, np.nan, 0.5, np.nan])
    counts = np.array([0, 2, 5, 1, 1, 0, 3, 2])
    got = choose("active", ids, 8, counts=counts, uncertainty=u, diversity=0, worker="w")
    assert got[:3].tolist() == [3, 6, 1]
    unscored = [i for i in least_annotated_order(ids, counts, 10, 0, "w") if np.isnan(u[i])]
    assert got[3:].tolist() == unscored
    X = np.arange(16, dtype=float).reshape(8, 2)
    got = choose("active", ids, 8, counts=counts, uncertainty=u, features=X, worker="w")
    assert sorted(got[:3].tolist()) == [1, 3, 6] and got[3:].tolist() == unscored
    # no score at all: exactly least-annotated
    none = choose("active", ids, 8, counts=counts, uncertainty=np.full(8, np.nan), features=X,
                  worker="w")
    assert np.array_equal(none, least_annotated_order(ids, counts, 10, 0, "w"))
    assert np.array_equal(choose("active", ids, 8, counts=counts, worker="w"), none)


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("kwargs, match", [
    ({"policy": "smart"}, "queue policy must be one of"),
    ({"policy": "Random"}, "queue policy must be one of"),
    ({"diversity": 1.5}, "diversity must be within 0..1"),
    ({"diversity": -0.1}, "diversity must be within 0..1"),
    ({"diversity": float("nan")}, "diversity must be within 0..1"),
    ({"k": -1}, "k must be >= 0"),
    ({"counts": np.zeros(3)}, "counts has shape"),
    ({"exclude": np.zeros(3, dtype=bool)}, "exclude mask has shape"),
    ({"uncertainty": np.ones(5), "features": np.zeros((4, 2))}, "features has 4 rows"),
])
def test_bad_arguments_are_refused(kwargs, match):
    args = {"policy": "active", "object_ids": IDS[:5], "k": 2, **kwargs}
    with pytest.raises(ValueError, match=match):
        choose(args.pop("policy"), args.pop("object_ids"), args.pop("k"), **args)


@pytest.mark.parametrize("bad", [[-1], [5]])
def test_exclude_indices_out_of_range_are_refused(bad):
    with pytest.raises(ValueError, match="exclude"):
        choose("random", IDS[:5], 5, exclude=np.array(bad))


@pytest.mark.parametrize("length", [3, 7])
def test_uncertainty_of_the_wrong_length_is_refused(length):
    with pytest.raises(ValueError, match="uncertainty has shape"):
        choose("active", IDS[:5], 2, uncertainty=np.linspace(0, 1, length))
