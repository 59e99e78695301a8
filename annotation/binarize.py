"""Binarized attribute labels: 1 if an object's mean rating is above 3, 0 if below.

Ties (mean exactly 3) follow a recorded rule: `random` (the paper's) draws the label from a hash
of (seed, object, attribute), so it does not depend on row order or on which other objects exist;
`drop` leaves the pair out.
"""
from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd

TIE_RULES = ("random", "drop")


def _coin(seed: int, object_id: str, attribute: str) -> int:
    return hashlib.sha256(f"{seed}\x1f{object_id}\x1f{attribute}".encode()).digest()[0] & 1


def binarize(stats: pd.DataFrame, tie_rule: str = "random", seed: int = 0) -> pd.DataFrame:
    """(object_id, attribute, mean) rows → (object_id, attribute, label, tie)."""
    if tie_rule not in TIE_RULES:
        raise ValueError(f"tie rule must be one of {TIE_RULES}, got {tie_rule!r}")
    out = stats[["object_id", "attribute", "mean"]].copy()
    out["tie"] = np.isclose(out["mean"].to_numpy(), 3.0, rtol=0, atol=1e-12)
    labels = (out["mean"].to_numpy() > 3).astype(np.int8)
    ties = out["tie"].to_numpy()
    if tie_rule == "random":
        labels[ties] = [_coin(seed, o, a) for o, a in
                        zip(out["object_id"].to_numpy()[ties], out["attribute"].to_numpy()[ties])]
    out["label"] = labels
    if tie_rule == "drop":
        out = out[~out["tie"]]
    return out[["object_id", "attribute", "label", "tie"]].reset_index(drop=True)
