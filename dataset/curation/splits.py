"""Train/dev/test assignment for objects that arrived without one.

Assignments are stable: an object, once assigned, keeps its split. New objects of a class fill the
class's 70/15/15 targets (for its new total) in the order of a seeded hash of their ids, so the
result is deterministic and stratified by class, and never reshuffles what training already saw.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd

from dataset.core.store import Store

SPLITS = ("train", "dev", "test")
DEFAULT_FRACTIONS = (0.70, 0.15, 0.15)


def _rank_key(seed: int, object_id: str) -> str:
    return hashlib.sha256(f"{seed}\x1f{object_id}".encode()).hexdigest()


def _targets(n: int, fractions: tuple[float, ...]) -> np.ndarray:
    raw = np.asarray(fractions) * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    return counts


def assign(new: pd.DataFrame, existing: pd.DataFrame, seed: int = 0,
           fractions: tuple[float, ...] = DEFAULT_FRACTIONS) -> pd.DataFrame:
    """new: (object_id, class) without splits; existing: (object_id, class, split) → new splits."""
    out = []
    for cls, group in new.groupby("class", sort=True):
        have = existing[existing["class"] == cls]["split"].value_counts()
        targets = _targets(len(group) + int(have.sum()), fractions)
        deficit = [max(0, int(t) - int(have.get(s, 0))) for s, t in zip(SPLITS, targets)]
        ids = sorted(group["object_id"], key=lambda o: _rank_key(seed, o))
        labels = [s for s, d in zip(SPLITS, deficit) for _ in range(d)]
        labels += ["train"] * (len(ids) - len(labels))  # rounding leftovers
        out += list(zip(ids, labels[: len(ids)]))
    return pd.DataFrame(out, columns=["object_id", "split"])


def assign_missing(store: Store, seed: int = 0) -> int:
    """Give every object without a split one; returns how many were assigned."""
    with store.write() as con:
        new = con.execute("SELECT object_id, class FROM objects "
                          "WHERE object_id NOT IN (SELECT object_id FROM splits)").df()
        if new.empty:
            return 0
        existing = con.execute("SELECT s.object_id, o.class, s.split FROM splits s "
                               "JOIN objects o USING (object_id)").df()
        assigned = assign(new, existing, seed)
        con.register("assigned", assigned)
        con.execute("INSERT INTO splits SELECT object_id, split, 'hash' FROM assigned")
    return len(assigned)
