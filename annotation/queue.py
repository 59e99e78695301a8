"""Which objects to ask people about next: the annotation queue's policies.

Three policies, each a pure function of what the caller knows about the candidate objects
(arrays in, indices out), so the app's queue and the simulation study
(``evaluation.studies.annotation_queue``) choose with the same code:

* ``random``: a fixed pseudo-random order from a hash of (seed, worker, object), so two people
  working at once start on different objects and a rerun serves the same order;
* ``least-annotated``: objects with fewer than ``target`` responses first, fewest first, ties
  in the ``random`` order (the app's behaviour before policies existed);
* ``active``: objects the current model is least sure of, spread over the shape space. The
  uncertainty is the mean binary entropy of the model's six object-side attribute
  probabilities (``attribute_entropy``); the diversity term is each candidate's distance in BEO
  space to the nearest object already annotated or already chosen in this batch (greedy
  farthest-point, as in core-set selection), scaled to [0, 1]. The score is
  ``(1 - diversity) · entropy + diversity · distance``; ``diversity = 0`` is pure uncertainty
  sampling, which on a batch picks many near-identical objects.

No policy ever returns an object in ``exclude`` (the worker's own, skipped or reported ones),
and ``active`` falls back to ``least-annotated`` order for candidates without a model score
(NaN uncertainty: objects the model has not seen), after the scored ones.
"""
from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np

POLICIES = ("random", "least-annotated", "active")
DEFAULT_DIVERSITY = 0.5


def hash_order(object_ids: Sequence[str], seed: int | str = 0, worker: str = "") -> np.ndarray:
    """A permutation of ``range(len(object_ids))`` from sha256(seed, worker, object id): stable
    across runs and across which other objects exist."""
    keys = [hashlib.sha256(f"{seed}\x1f{worker}\x1f{o}".encode()).digest()[:8] for o in object_ids]
    return np.array(sorted(range(len(keys)), key=keys.__getitem__), dtype=np.int64)


def attribute_entropy(probabilities: np.ndarray) -> np.ndarray:
    """Mean binary entropy in bits (0 = sure, 1 = a coin) over each row's attribute probabilities."""
    p = np.clip(np.asarray(probabilities, dtype=np.float64), 1e-12, 1 - 1e-12)
    if p.ndim != 2:
        raise ValueError(f"probabilities must be (objects, attributes), got shape {p.shape}")
    h = -(p * np.log2(p) + (1 - p) * np.log2(1 - p))
    return h.mean(axis=1)


def _available(n: int, exclude: np.ndarray | None) -> np.ndarray:
    ok = np.ones(n, dtype=bool)
    if exclude is not None:
        ex = np.asarray(exclude)
        if ex.dtype == bool:
            if ex.shape != (n,):
                raise ValueError(f"exclude mask has shape {ex.shape}, expected ({n},)")
            ok &= ~ex
        elif ex.size:
            if not np.issubdtype(ex.dtype, np.integer):
                raise ValueError(f"exclude must be a bool mask or integer indices, got {ex.dtype}")
            bad = ex[(ex < 0) | (ex >= n)]
            if bad.size:
                raise ValueError(f"exclude index {int(bad[0])} is outside 0..{n - 1}")
            ok[ex.astype(np.int64)] = False
    return ok


def least_annotated_order(object_ids: Sequence[str], counts: np.ndarray, target: int,
                          seed: int | str = 0, worker: str = "") -> np.ndarray:
    """Indices: under ``target`` responses first, fewest first, then the rest; ties hashed."""
    counts = np.asarray(counts, dtype=np.int64)
    rank = np.empty(len(object_ids), dtype=np.int64)
    rank[hash_order(object_ids, seed, worker)] = np.arange(len(object_ids))
    full = counts >= target
    return np.lexsort((rank, np.where(full, 0, counts), full))


def choose(policy: str, object_ids: Sequence[str], k: int = 1, *,
           counts: np.ndarray | None = None, target: int = 10,
           uncertainty: np.ndarray | None = None, features: np.ndarray | None = None,
           annotated: np.ndarray | None = None, exclude: np.ndarray | None = None,
           diversity: float = DEFAULT_DIVERSITY, seed: int | str = 0,
           worker: str = "") -> np.ndarray:
    """Up to ``k`` indices into ``object_ids``, best first, by ``policy``.

    ``counts``: responses per object so far (``least-annotated``; ``active`` among the objects
    under ``target``). ``uncertainty``: per object, higher = less sure (``attribute_entropy``),
    NaN where unknown. ``features``: per object BEO coefficients for the diversity term, with
    ``annotated`` (bool mask or indices) the objects that already cover their part of the space.
    ``exclude``: bool mask or indices never to return.
    """
    if policy not in POLICIES:
        raise ValueError(f"queue policy must be one of {POLICIES}, got {policy!r}")
    if not 0.0 <= diversity <= 1.0:
        raise ValueError(f"diversity must be within 0..1, got {diversity}")
    n = len(object_ids)
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    counts = np.zeros(n, dtype=np.int64) if counts is None else np.asarray(counts, dtype=np.int64)
    if counts.shape != (n,):
        raise ValueError(f"counts has shape {counts.shape}, expected ({n},)")
    ok = _available(n, exclude)
    if policy == "random":
        order = hash_order(object_ids, seed, worker)
        return order[ok[order]][:k]
    order = least_annotated_order(object_ids, counts, target, seed, worker)
    order = order[ok[order]]
    if policy == "least-annotated" or uncertainty is None:
        return order[:k]
    u = np.asarray(uncertainty, dtype=np.float64)
    if u.shape != (n,):
        raise ValueError(f"uncertainty has shape {u.shape}, expected ({n},)")
    return _active(order, counts < target, u, features, annotated, k, diversity)


def _active(order: np.ndarray, open_: np.ndarray, u: np.ndarray, features, annotated, k: int,
            diversity: float) -> np.ndarray:
    n = len(u)
    scored = order[np.isfinite(u[order]) & open_[order]]
    rest = order[~np.isin(order, scored)]
    if not len(scored) or k == 0:
        return np.concatenate([scored, rest])[:k]
    ent = u[scored]
    span = ent.max() - ent.min()
    ent = (ent - ent.min()) / span if span > 0 else np.zeros_like(ent)
    if features is None or diversity == 0:
        return np.concatenate([scored[np.argsort(-ent, kind="stable")], rest])[:k]
    X = np.asarray(features, dtype=np.float64)
    if X.shape[0] != n:
        raise ValueError(f"features has {X.shape[0]} rows, expected {n}")
    ref = np.zeros(n, dtype=bool) if annotated is None else ~_available(n, annotated)
    cand = X[scored]
    if ref.any():
        d = _min_distances(cand, X[ref])
    else:
        d = np.full(len(scored), np.inf)
    picked: list[int] = []
    alive = np.ones(len(scored), dtype=bool)
    for _ in range(min(k, len(scored))):
        finite = np.isfinite(d)
        scale = d[finite & alive].max() if (finite & alive).any() else 0.0
        dist = np.where(finite, d / scale if scale > 0 else 0.0, 1.0)
        score = np.where(alive, (1 - diversity) * ent + diversity * dist, -np.inf)
        j = int(np.argmax(score))
        picked.append(j)
        alive[j] = False
        d = np.minimum(d, np.linalg.norm(cand - cand[j], axis=1))
    out = scored[np.array(picked, dtype=np.int64)]
    return np.concatenate([out, rest])[:k]


def _min_distances(a: np.ndarray, b: np.ndarray, block: int = 2048) -> np.ndarray:
    """For each row of ``a``, the Euclidean distance to its nearest row of ``b``."""
    out = np.empty(len(a))
    bb = (b * b).sum(axis=1)
    for i in range(0, len(a), block):
        x = a[i:i + block]
        d2 = (x * x).sum(axis=1)[:, None] + bb[None, :] - 2.0 * x @ b.T
        out[i:i + block] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out
