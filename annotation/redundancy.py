"""Adaptive redundancy: stop asking for ratings of an object once its binarized labels are settled.

Each response rates all of an object's attributes, so an object leaves the queue once every
attribute is settled. After ``k >= min_ratings`` responses, an attribute is settled when its
mean ``m`` of the ``k`` ratings is at least ``z`` standard errors from the label boundary 3:

    |m - 3| >= z * max(sd, sd_floor) / sqrt(k)

(``sd`` the sample standard deviation of the k ratings; the floor keeps three identical ratings
from looking certain). The label is then ``m > 3``; a mean of exactly 3 is never settled. An
object that never settles gets every response it has (the AMT pool's ~10), as without the rule.

Pure: arrays in, arrays out. Which (z, min_ratings, sd_floor) reach a label agreement is
chosen on training data by ``evaluation.studies.adaptive_redundancy``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOUNDARY = 3.0


@dataclass(frozen=True)
class StoppingRule:
    """The defaults are the setting that kept ≥ 98.8 % of the labels on the train split of
    every class of the real AMT ratings (study ``adaptive-redundancy``, 5 response orders),
    saving 21-27 % of the responses there; the study's per-class choices save more."""
    z: float = 1.0
    min_ratings: int = 3
    sd_floor: float = 0.5

    def __post_init__(self):
        if not (np.isfinite(self.z) and self.z >= 0):
            raise ValueError(f"z must be a finite number >= 0, got {self.z}")
        if not 1 <= self.min_ratings <= 100:
            raise ValueError(f"min_ratings must be within 1..100, got {self.min_ratings}")
        if not (np.isfinite(self.sd_floor) and self.sd_floor >= 0):
            raise ValueError(f"sd_floor must be a finite number >= 0, got {self.sd_floor}")


def ratings_cube(object_index: np.ndarray, order: np.ndarray, attribute_index: np.ndarray,
                 values: np.ndarray, n_objects: int, n_attributes: int) -> np.ndarray:
    """(objects, responses, attributes) ratings, NaN-padded, responses in ``order`` per object
    (0, 1, 2, ... the order they were asked in)."""
    n_resp = int(order.max()) + 1 if len(order) else 0
    cube = np.full((n_objects, n_resp, n_attributes), np.nan)
    cube[object_index, order, attribute_index] = values
    return cube


def _settled_steps(cube: np.ndarray, rule: StoppingRule):
    """(have, running means, (objects, responses) bool: every attribute settled after k)."""
    have = ~np.isnan(cube)
    k = np.cumsum(have, axis=1)                                  # ratings so far per attribute
    s1 = np.cumsum(np.nan_to_num(cube), axis=1)
    s2 = np.cumsum(np.nan_to_num(cube) ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = s1 / k
        var = (s2 - k * m ** 2) / np.maximum(k - 1, 1)
        sd = np.sqrt(np.maximum(var, 0.0))
        se = np.maximum(sd, rule.sd_floor) / np.sqrt(k)
        settled = (np.abs(m - BOUNDARY) >= rule.z * se) & (m != BOUNDARY) & (k >= rule.min_ratings)
    return have, m, settled.all(axis=2) & have.any(axis=2)


def is_settled(cube: np.ndarray, rule: StoppingRule) -> np.ndarray:
    """Per object: whether the rule would have stopped asking by now (at some response so far).

    For a live queue, where responses arrive in any order and concurrent workers may add some
    after the stop point: once settled, an object stays settled."""
    cube = np.asarray(cube, dtype=np.float64)
    if cube.shape[1] == 0:
        return np.zeros(len(cube), dtype=bool)
    return _settled_steps(cube, rule)[2].any(axis=1)


def stop_points(cube: np.ndarray, rule: StoppingRule) -> tuple[np.ndarray, np.ndarray]:
    """(responses asked per object, labels at the stop (objects, attributes) as 0/1).

    A label is NaN where the mean at the stop is exactly 3 (only possible when the object never
    settled and gave all its responses): a tie, for the caller's tie rule (``annotation.binarize``).

    ``cube`` is (objects, responses, attributes) with NaN where an object has fewer responses
    (they are at the end). An object with no responses asks 0 and gets label NaN.
    """
    cube = np.asarray(cube, dtype=np.float64)
    n_obj, n_resp, n_attr = cube.shape
    have, m, all_settled = _settled_steps(cube, rule)
    n_have = have.any(axis=2).sum(axis=1)                         # responses each object has
    first = np.where(all_settled.any(axis=1), all_settled.argmax(axis=1) + 1, n_have)
    asked = np.minimum(first, n_have)
    idx = np.clip(asked - 1, 0, max(n_resp - 1, 0))
    labels = np.full((n_obj, n_attr), np.nan)
    ok = asked > 0
    if n_resp:
        mean_at = m[np.arange(n_obj), idx]
        lab = np.where(mean_at > BOUNDARY, 1.0, 0.0)
        lab[mean_at == BOUNDARY] = np.nan                         # a tie: the caller's tie rule
        labels[ok] = lab[ok]
    return asked, labels
