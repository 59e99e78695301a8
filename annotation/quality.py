"""Per-annotator quality statistics for auditing crowd work. Pure: frames in, frames out.

Three signals a curator can act on:

* **agreement with the others**: each of an annotator's ratings is compared with the mean of the
  *other* annotators' ratings of the same object and attribute (leave-one-out, so a person is
  never compared with themselves); the Pearson correlation and the mean absolute difference over
  all such pairs summarise it. A careless or adversarial worker has a low correlation.
* **straight-lining**: a response whose six ratings are all the same value (e.g. "3" everywhere,
  the classic way to click through a form); reported as the share of a worker's responses.
* **too fast**: time on task below what reading six questions and writing a description takes;
  reported as the median and the share of responses under the limit.

None of this decides anything by itself: the flags are for a person to look at before a ban.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

TOO_FAST_SECONDS = 10.0   # six questions read and a sentence written faster than this is skimming
STRAIGHT_SHARE = 0.5      # flag a worker when half their responses are one value everywhere
MIN_LOO_PAIRS = 3         # a correlation over fewer pairs means nothing


def straight_lined(ratings: pd.DataFrame) -> pd.DataFrame:
    """Per response: annotator_id, n (ratings), straight (all values equal, at least two)."""
    g = ratings.groupby(["response_id", "annotator_id"])["value"]
    out = g.agg(n="count", distinct="nunique").reset_index()
    out["straight"] = (out["n"] >= 2) & (out["distinct"] == 1)
    return out.drop(columns="distinct")


def leave_one_out(ratings: pd.DataFrame) -> pd.DataFrame:
    """Each annotator's ratings beside the mean of the others' on the same object and attribute.

    Returns one row per (annotator_id, object_id, attribute) with ``value`` (that annotator's mean
    there, normally their single rating) and ``others`` (the mean of everyone else's ratings),
    only where at least one other annotator rated it.
    """
    key = ["object_id", "attribute"]
    own = (ratings.groupby(["annotator_id", *key])["value"]
           .agg(own_sum="sum", own_n="count").reset_index())
    total = ratings.groupby(key)["value"].agg(total_sum="sum", total_n="count").reset_index()
    m = own.merge(total, on=key)
    m = m[m["total_n"] > m["own_n"]].copy()
    m["value"] = m["own_sum"] / m["own_n"]
    m["others"] = (m["total_sum"] - m["own_sum"]) / (m["total_n"] - m["own_n"])
    return m[["annotator_id", *key, "value", "others"]].reset_index(drop=True)


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < MIN_LOO_PAIRS or np.std(x) == 0 or np.std(y) == 0:
        return float("nan")
    return float(np.corrcoef(x, y)[0, 1])


def annotator_quality(ratings: pd.DataFrame, times: pd.DataFrame | None = None, *,
                      too_fast_seconds: float = TOO_FAST_SECONDS,
                      straight_share: float = STRAIGHT_SHARE) -> pd.DataFrame:
    """One row per annotator: how much they did, how fast, how they agree, and flags.

    ``ratings`` has response_id, object_id, annotator_id, attribute, value; ``times`` (optional)
    has response_id and seconds (time on task; the public data has none, so NaN there).
    Columns: annotator_id, responses, median_seconds, too_fast_share, loo_pairs, loo_r, loo_mae,
    straight_share, too_fast (median below ``too_fast_seconds``), straight_lining (share of
    straight-lined responses at least ``straight_share``).
    """
    resp = straight_lined(ratings)
    out = resp.groupby("annotator_id").agg(responses=("response_id", "nunique"),
                                           straight_share=("straight", "mean"))
    if times is not None and len(times):
        t = resp[["response_id", "annotator_id"]].merge(times[["response_id", "seconds"]],
                                                        on="response_id")
        t["fast"] = t["seconds"] < too_fast_seconds
        speed = t.groupby("annotator_id").agg(median_seconds=("seconds", "median"),
                                              too_fast_share=("fast", "mean"))
        out = out.join(speed)
    else:
        out["median_seconds"] = np.nan
        out["too_fast_share"] = np.nan
    loo = leave_one_out(ratings)
    rows = {a: (len(g), _pearson(g["value"].to_numpy(float), g["others"].to_numpy(float)),
                float(np.mean(np.abs(g["value"] - g["others"]))))
            for a, g in loo.groupby("annotator_id")}
    out["loo_pairs"] = [rows.get(a, (0,))[0] for a in out.index]
    out["loo_r"] = [rows.get(a, (0, np.nan))[1] for a in out.index]
    out["loo_mae"] = [rows.get(a, (0, np.nan, np.nan))[2] for a in out.index]
    out["too_fast"] = out["median_seconds"] < too_fast_seconds  # NaN (no times) compares False
    out["straight_lining"] = out["straight_share"] >= straight_share
    cols = ["responses", "median_seconds", "too_fast_share", "loo_pairs", "loo_r", "loo_mae",
            "straight_share", "too_fast", "straight_lining"]
    return out[cols].reset_index().sort_values("annotator_id", ignore_index=True)
