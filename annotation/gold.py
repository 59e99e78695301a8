"""Gold items: known-answer objects, and each worker's accuracy on them.

A curator marks an (object, attribute) as gold with its known answer on the 1..5 scale and a
tolerance: a rating within ``tolerance`` points of the answer counts as correct (tolerance 0
asks for the exact point; 1 suits "slightly" vs "very" questions where careful people differ by
one step). A worker's gold accuracy is the share of their ratings of gold pairs that are correct.
It is a flag for a person to look at beside agreement (annotation.quality), never a ban by itself:
a low score over two gold ratings means little, so a worker is flagged only after
``min_ratings`` gold ratings.

Pure: frames in, frames out. Where the gold table is stored and how the queue mixes gold objects
in belongs to the store and the app.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

GOLD_COLUMNS = ("object_id", "attribute", "value", "tolerance")
SCALE = (1, 5)
MAX_TOLERANCE = 2.0      # wider than two points the "known answer" would accept most of the scale
MIN_GOLD_RATINGS = 5     # fewer gold ratings: report the accuracy, do not flag
FLAG_BELOW = 0.6         # flag a worker whose gold accuracy is below this


def check_gold(gold: pd.DataFrame) -> pd.DataFrame:
    """The gold table validated: known answers on the scale, tolerances 0..MAX_TOLERANCE, one row a pair.

    Raises ValueError naming the first bad row (0-based position) and what was expected.
    Returns the four columns with value and tolerance as floats.
    """
    missing = [c for c in GOLD_COLUMNS if c not in gold.columns]
    if missing:
        raise ValueError(f"gold table lacks column(s) {missing}; expected {list(GOLD_COLUMNS)}")
    out = gold[list(GOLD_COLUMNS)].copy()
    for c in ("object_id", "attribute"):
        bad = out[c].isna().to_numpy() | (out[c].astype(str).str.strip() == "").to_numpy()
        if bad.any():
            raise ValueError(f"gold row {int(np.flatnonzero(bad)[0])}: {c} is empty")
    for c, lo, hi in (("value", *SCALE), ("tolerance", 0.0, MAX_TOLERANCE)):
        # True is an int to Python and 1.0 to pandas: a checkbox's value passed by mistake
        flag = out[c].map(lambda x: isinstance(x, (bool, np.bool_))).to_numpy(dtype=bool)
        if flag.any():
            row = int(np.flatnonzero(flag)[0])
            raise ValueError(f"gold row {row}: {c} {bool(gold[c].iloc[row])} is a yes/no, not a "
                             f"number; expected a number within {lo:g}..{hi:g}")
        v = pd.to_numeric(out[c], errors="coerce").to_numpy(dtype=float)
        bad = ~np.isfinite(v) | (v < lo) | (v > hi)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            raise ValueError(f"gold row {row}: {c} {str(gold[c].iloc[row])} is not within {lo:g}..{hi:g}")
        out[c] = v
    # ratings are whole points: the answer ± tolerance must reach one, or no rating is correct
    value, tol = out["value"].to_numpy(), out["tolerance"].to_numpy()
    unreachable = np.ceil(value - tol - 1e-9) > np.floor(value + tol + 1e-9)
    if unreachable.any():
        row = int(np.flatnonzero(unreachable)[0])
        gap = abs(value[row] - np.rint(value[row]))
        raise ValueError(f"gold row {row}: value {value[row]:g} with tolerance {tol[row]:g} "
                         f"matches no rating (ratings are whole points {SCALE[0]}..{SCALE[1]}); "
                         f"give a whole-point answer or a tolerance of at least {gap:g}")
    dup = out.duplicated(["object_id", "attribute"], keep="first").to_numpy()
    if dup.any():
        row = int(np.flatnonzero(dup)[0])
        raise ValueError(f"gold row {row}: ({out['object_id'].iloc[row]}, {out['attribute'].iloc[row]}) "
                         f"is gold twice; keep one known answer per object and attribute")
    return out.reset_index(drop=True)


def gold_accuracy(ratings: pd.DataFrame, gold: pd.DataFrame, *, worker: str = "annotator_id",
                  min_ratings: int = MIN_GOLD_RATINGS, flag_below: float = FLAG_BELOW) -> pd.DataFrame:
    """One row per worker who rated a gold pair: how many, how many correct, accuracy, flag.

    ``ratings`` has object_id, ``worker``, attribute, value. Columns: worker_id, gold_ratings,
    gold_correct, gold_accuracy, gold_mae (mean |rating - answer|), flagged (accuracy below
    ``flag_below`` over at least ``min_ratings`` gold ratings). Workers with no gold rating are
    absent (the caller's join leaves them NaN: unknown, not bad).
    """
    gold = check_gold(gold)
    missing = [c for c in ("object_id", worker, "attribute", "value") if c not in ratings.columns]
    if missing:
        raise ValueError(f"ratings lack column(s) {missing}")
    m = ratings[["object_id", worker, "attribute", "value"]].merge(
        gold, on=["object_id", "attribute"], suffixes=("", "_gold"))
    err = np.abs(m["value"].to_numpy(dtype=float) - m["value_gold"].to_numpy(dtype=float))
    m = m.assign(err=err, correct=err <= m["tolerance"].to_numpy() + 1e-9)
    cols = ["worker_id", "gold_ratings", "gold_correct", "gold_accuracy", "gold_mae", "flagged"]
    if m.empty:
        return pd.DataFrame(columns=cols)
    out = m.groupby(worker).agg(gold_ratings=("correct", "size"), gold_correct=("correct", "sum"),
                                gold_mae=("err", "mean")).reset_index().rename(columns={worker: "worker_id"})
    out["gold_correct"] = out["gold_correct"].astype(int)
    out["gold_accuracy"] = out["gold_correct"] / out["gold_ratings"]
    out["flagged"] = (out["gold_ratings"] >= min_ratings) & (out["gold_accuracy"] < flag_below)
    return out[cols].sort_values("worker_id", ignore_index=True)


MIN_KEY_BYTES = 16  # the schedule's secret: what no worker may be able to guess or search


def gold_due(worker_id: str, served: int, gold_served: int, rate: float, *, key: bytes) -> bool:
    """Whether the next object served to ``worker_id`` should be a gold one, for a gold ``rate``.

    Keeps every worker's gold share at ``rate``: the j-th gold item (0-based) falls at position
    p_j = floor((j + u_j) / rate), one in each stretch of 1/rate objects, so after n objects the
    gold count is off rate · n by less than one item at any point. Each offset u_j in [0, 1) is
    drawn from HMAC-SHA256(``key``, worker, j), so the positions cannot be computed without the
    server's secret (a public seed let anyone predict a new worker's gold from the code alone),
    and one gold item recognised tells nothing about where the next one falls within its
    stretch. ``served`` counts every object already served to the worker, ``gold_served`` the
    gold ones among them.

    A worker behind the schedule (fewer gold items than stretches begun: gold was marked only
    after they started, or ran out and was refilled) is not caught up: catching up served 22
    gold objects in a row to a worker with 200 served, the same run for everyone, which stands
    out as gold. Such a worker gets gold exactly where the schedule puts stretch k's item (p_k,
    k the stretch ``served`` is in or, where two stretches meet on one position, the next), so
    gold never comes more often than ``rate`` and the missed items are forgiven.
    """
    import hmac
    if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
        raise ValueError(f"the gold schedule needs a secret key of at least {MIN_KEY_BYTES} bytes")
    if not 0.0 <= rate <= 1.0 or not np.isfinite(rate):
        raise ValueError(f"gold rate must be within 0..1, got {rate}")
    if served < 0 or not 0 <= gold_served <= served:
        raise ValueError(f"need 0 <= gold_served <= served, got {gold_served} of {served}")
    if rate == 0.0:
        return False

    def offset(j: int) -> float:
        msg = f"gold-schedule\x1f{worker_id}\x1f{j}".encode()
        return int.from_bytes(hmac.new(bytes(key), msg, "sha256").digest()[:8], "big") / 2.0**64

    def stretch_of(n: int) -> int:
        return int(np.floor(rate * n))

    def first(k: int) -> int:        # the first object of stretch k (the same floor as stretch_of)
        n = int(np.ceil(k / rate))
        while n > 0 and stretch_of(n - 1) >= k:
            n -= 1
        while stretch_of(n) < k:
            n += 1
        return n

    stretch = stretch_of(served)
    if gold_served >= stretch:           # on schedule (the only case while gold never lacked)
        return int(np.floor((gold_served + offset(gold_served)) / rate)) <= served
    # behind: one gold item at a secret place among the objects of the stretch ``served`` is in
    lo, hi = first(stretch), first(stretch + 1)
    return served == lo + int(offset(stretch) * (hi - lo))
