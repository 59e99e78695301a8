"""Simulated crowd workers who rate synthetic objects and describe them.

Demo data must disagree the way the real crowd does, or aggregation, binarization and the
agreement reports would be tested on something too clean. Disagreement has two sources here:
how ambiguous a question is for everyone (PERCEPTION_NOISE, per class and attribute) and who
is answering (a WorkerPool of people with their own offsets, noise, midpoint habit and
carelessness). Every object gets its own random stream (object_rng), so objects can be
simulated in any order or in parallel and still come out the same.
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import krippendorff
import numpy as np

from dataset.core.schema import class_names, get_class
from dataset.synthetic.descriptions import (
    TYPO_RATE, Mention, careless_description, describe_with_mentions,
)

# Spread (sd on the 1..5 scale) of an average worker's reading of a true score. Calibrated so
# that, with the default pool and sample_true_scores, Krippendorff's ordinal alpha lands near
# the real AMT value per attribute (held within about 0.37..0.75 where the real one lies
# outside, so every attribute stays learnable and 200-object samples stay inside 0.3..0.8).
# The count questions are the least ambiguous, as in the real data, where a worker's rating
# sits within about 0.5 of the object's mean.
# couch straight_bent: the generated couches, like real ones, are mostly straight, and that
# narrow spread lowers alpha; 1.00 puts it near the real 0.37 for both the generators' scores
# and TRUE_SCORE_PRIOR.
PERCEPTION_NOISE: dict[str, dict[str, float]] = {
    "couch": {"straight_bent": 1.00, "seats": 0.37, "arms": 0.72, "plush_understuffed": 0.88,
              "short_long": 0.74, "simple_ornate": 0.85},
    "car": {"long_short": 0.78, "curvy_boxy": 0.79, "fast_slow": 0.69, "emergency": 0.81,
            "luxury_economy": 0.96, "seats": 0.42},
    "airplane": {"rounded_angular": 0.98, "commercial_military": 0.64, "propeller_jet": 0.54,
                 "historical_modern": 0.81, "engines": 0.33, "seats": 0.39},
}

# Where objects' true scores fall: weights of the five scale points, the rough shape of the
# real per-object mean ratings (e.g. most couches have arms, most cars are not emergency
# vehicles, airplanes are mostly commercial or clearly military).
TRUE_SCORE_PRIOR: dict[str, dict[str, tuple[float, ...]]] = {
    "couch": {"straight_bent": (0.31, 0.38, 0.15, 0.12, 0.04),
              "seats": (0.05, 0.30, 0.40, 0.16, 0.09),
              "arms": (0.12, 0.02, 0.05, 0.17, 0.64),
              "plush_understuffed": (0.03, 0.27, 0.45, 0.21, 0.04),
              "short_long": (0.04, 0.24, 0.31, 0.30, 0.11),
              "simple_ornate": (0.06, 0.43, 0.37, 0.13, 0.01)},
    "car": {"long_short": (0.06, 0.28, 0.40, 0.23, 0.03),
            "curvy_boxy": (0.03, 0.37, 0.28, 0.21, 0.11),
            "fast_slow": (0.14, 0.34, 0.36, 0.15, 0.01),
            "emergency": (0.04, 0.04, 0.03, 0.22, 0.67),
            "luxury_economy": (0.06, 0.30, 0.38, 0.24, 0.02),
            "seats": (0.02, 0.30, 0.50, 0.15, 0.03)},
    "airplane": {"rounded_angular": (0.08, 0.52, 0.11, 0.19, 0.10),
                 "commercial_military": (0.47, 0.11, 0.08, 0.17, 0.17),
                 "propeller_jet": (0.09, 0.03, 0.03, 0.13, 0.72),
                 "historical_modern": (0.02, 0.05, 0.08, 0.29, 0.56),
                 "engines": (0.01, 0.17, 0.58, 0.09, 0.15),
                 "seats": (0.01, 0.15, 0.22, 0.05, 0.57)},
}

# Pool make-up (see WorkerPool). A worker answers 3 for an unclear object (perceived within
# MIDPOINT_WINDOW of 3) with probability midpoint_rate.
MIDPOINT_WINDOW = 0.75
# Extreme responding: on a two-pole question a worker with extremity e picks the pole itself
# from 1.5 + e down (4.5 - e up), so the "slightly" answers are rarer than rounding would give,
# as in the real data, where the pole answers dominate the scale's ends.
_EXTREMITY_MAX, _EXTREMITY_BETA = 0.6, (1.5, 2.0)
_POSITION_BIAS_SD = 0.15    # a shift on every question (leaning toward one side of the form)
# A personal reading of one question ("long" to me means ...); counting leaves less room.
_ATTRIBUTE_BIAS_SD = {"bipolar": 0.30, "count": 0.15}
_NOISE_SIGMA = 0.35         # lognormal spread of personal noise around the question's own
_MIDPOINT_SHARE, _MIDPOINT_RATE = 0.15, (0.3, 0.7)
_SPAMMER_SHARE, _SPAM_RATE = 0.05, (0.4, 0.9)
_ACTIVITY_SIGMA = 0.6       # skewed: some workers do many more HITs than others


@dataclass(frozen=True)
class Worker:
    """One simulated crowd worker's habits, fixed across all the objects they rate."""

    worker_id: str
    bias: float = 0.0
    attribute_bias: Mapping[str, float] = field(default_factory=dict)
    noise: float = 1.0
    midpoint_rate: float = 0.0
    extremity: float = 0.0
    careless_rate: float = 0.0
    typo_rate: float = TYPO_RATE
    activity: float = 1.0


@dataclass(frozen=True)
class Annotation:
    """One worker's ratings (1..5 per attribute) and description of one object."""

    worker_id: str
    ratings: dict[str, int]
    description: str
    mentions: tuple[Mention, ...] = ()
    careless: bool = False


class WorkerPool:
    """A fixed population of workers that objects draw their annotators from.

    Drawing from one pool (rather than fresh workers per object) means the same people rate
    many objects, so worker effects show up as they do on AMT.
    """

    def __init__(self, n_workers: int = 300, seed: int = 0,
                 workers: Sequence[Worker] | None = None) -> None:
        if workers is None:
            workers = _make_workers(n_workers, seed)
        if not workers:
            raise ValueError("a WorkerPool needs at least one worker")
        self.seed = seed
        self.workers: tuple[Worker, ...] = tuple(workers)
        w = np.array([max(x.activity, 0.0) for x in self.workers], dtype=float)
        self._p = w / w.sum() if w.sum() > 0 else np.full(len(w), 1 / len(w))

    @classmethod
    def from_workers(cls, workers: Sequence[Worker]) -> WorkerPool:
        return cls(workers=workers)

    def __len__(self) -> int:
        return len(self.workers)

    def draw(self, n: int, rng: np.random.Generator) -> list[Worker]:
        """n distinct workers, the busier ones more likely (one HIT per worker per object)."""
        if n > len(self.workers):
            raise ValueError(f"asked for {n} annotators from a pool of {len(self.workers)}")
        idx = rng.choice(len(self.workers), size=n, replace=False, p=self._p)
        return [self.workers[int(i)] for i in idx]


def object_rng(seed: int, key: int | str) -> np.random.Generator:
    """The random stream for one object: by index, or by object id (stable across runs)."""
    if isinstance(key, str):
        key = int.from_bytes(hashlib.blake2b(key.encode(), digest_size=8).digest(), "little")
    return np.random.default_rng([seed, key])


def simulate_annotations(class_name: str, true_scores: Mapping[str, float], pool: WorkerPool,
                         n: int = 10,
                         rng: np.random.Generator | int | Sequence[int] | None = None,
                         ) -> list[Annotation]:
    """n annotations of one object whose true attribute scores (1..5 scale) are given.

    Scores outside 1..5 are allowed (a very long couch); ratings are clipped to the scale.
    """
    if rng is None:
        raise ValueError("pass rng, e.g. object_rng(seed, object_index), so objects are "
                         "independent and reproducible")
    rng = np.random.default_rng(rng)
    names = get_class(class_name).attribute_names
    missing = set(names) - set(true_scores)
    if missing:
        raise KeyError(f"true_scores for {class_name!r} lack {sorted(missing)}")
    truth = np.array([float(true_scores[a]) for a in names])
    if not np.all(np.isfinite(truth)):
        raise ValueError(f"true_scores must be finite, got {dict(true_scores)}")
    sd = np.array([PERCEPTION_NOISE[class_name][a] for a in names])
    bipolar = np.array([a.kind == "bipolar" for a in get_class(class_name).attributes])
    out = []
    for w in pool.draw(n, rng):
        if rng.random() < w.careless_rate:
            out.append(_careless(class_name, names, w, rng))
            continue
        shift = w.bias + np.array([w.attribute_bias.get(a, 0.0) for a in names])
        perceived = truth + shift + sd * w.noise * rng.standard_normal(len(names))
        ratings = np.clip(np.floor(perceived + 0.5), 1, 5).astype(int)
        ratings[bipolar & (perceived < 1.5 + w.extremity)] = 1
        ratings[bipolar & (perceived >= 4.5 - w.extremity)] = 5
        unclear = np.abs(perceived - 3) < MIDPOINT_WINDOW
        ratings[unclear & (rng.random(len(names)) < w.midpoint_rate)] = 3
        text, mentions = describe_with_mentions(
            class_name, dict(zip(names, perceived)), rng, typo_rate=w.typo_rate)
        out.append(Annotation(w.worker_id, {a: int(r) for a, r in zip(names, ratings)},
                              text, mentions))
    return out


def sample_true_scores(class_name: str, n: int, rng: np.random.Generator) -> list[dict[str, float]]:
    """Plausible true scores for n objects, from TRUE_SCORE_PRIOR: a scale point plus jitter.

    Stands in for the shape generators' scores when calibrating or testing the crowd.
    """
    names = get_class(class_name).attribute_names
    cols = {}
    for a in names:
        p = np.asarray(TRUE_SCORE_PRIOR[class_name][a], dtype=float)
        point = rng.choice(5, size=n, p=p / p.sum()) + 1
        cols[a] = np.clip(point + rng.uniform(-0.5, 0.5, size=n), 1.0, 5.0)
    return [{a: float(cols[a][i]) for a in names} for i in range(n)]


def simulated_agreement(class_name: str, true_scores_list: Sequence[Mapping[str, float]],
                        pool: WorkerPool, seed: int, n: int = 10) -> dict[str, float]:
    """Krippendorff's ordinal alpha per attribute, the way it is computed on the real data.

    Objects are the units and the k-th annotation of each object is coder k (AMT released no
    worker ids, so the real alpha is computed that way too).
    """
    names = get_class(class_name).attribute_names
    data = np.full((len(names), n, len(true_scores_list)), np.nan)
    for i, ts in enumerate(true_scores_list):
        for k, ann in enumerate(simulate_annotations(class_name, ts, pool, n,
                                                     object_rng(seed, i))):
            data[:, k, i] = [ann.ratings[a] for a in names]
    return {a: float(krippendorff.alpha(reliability_data=data[j],
                                        level_of_measurement="ordinal",
                                        value_domain=[1, 2, 3, 4, 5]))
            for j, a in enumerate(names)}


def _careless(class_name: str, names: list[str], w: Worker,
              rng: np.random.Generator) -> Annotation:
    """A spammer's HIT: straight-lined or random ratings and a throwaway description."""
    if rng.random() < 0.5:
        ratings = np.full(len(names), int(rng.integers(1, 6)))
    else:
        ratings = rng.integers(1, 6, size=len(names))
    return Annotation(w.worker_id, {a: int(r) for a, r in zip(names, ratings)},
                      careless_description(class_name, rng), (), careless=True)


def _make_workers(n_workers: int, seed: int) -> list[Worker]:
    if n_workers < 1:
        raise ValueError(f"n_workers must be positive, got {n_workers}")
    rng = np.random.default_rng([seed, 0x574B])  # apart from object streams of the same seed
    kinds = {a.name: a.kind for c in class_names() for a in get_class(c).attributes}
    # a fixed head count of spammers, so pools of one size agree about equally well
    spammers = set(rng.choice(n_workers, size=round(_SPAMMER_SHARE * n_workers), replace=False))
    workers = []
    for i in range(n_workers):
        spammer = i in spammers
        midpoint = rng.random() < _MIDPOINT_SHARE
        workers.append(Worker(
            worker_id=f"sim-w{i:04d}",
            bias=float(rng.normal(0, _POSITION_BIAS_SD)),
            attribute_bias={a: float(rng.normal(0, _ATTRIBUTE_BIAS_SD[k]))
                            for a, k in sorted(kinds.items())},
            noise=float(rng.lognormal(0, _NOISE_SIGMA)),
            midpoint_rate=float(rng.uniform(*_MIDPOINT_RATE)) if midpoint else 0.0,
            extremity=float(_EXTREMITY_MAX * rng.beta(*_EXTREMITY_BETA)),
            careless_rate=float(rng.uniform(*_SPAM_RATE)) if spammer else 0.0,
            typo_rate=float(min(rng.gamma(2.0, TYPO_RATE / 2), 0.5)),
            activity=float(rng.lognormal(0, _ACTIVITY_SIGMA)),
        ))
    return workers
