"""Inter-annotator agreement and per-object rating statistics.

Worker ids are unknown in the public data, so Krippendorff's alpha treats each object as a unit
and its ratings as the values of anonymous coders: alpha only compares values within a unit, so
which coder gave which value does not matter.

Pure: rating frames in, statistics frames out. Reading ratings from the store and writing the
results back is `dataset.snapshot.agreement`'s job, so this package never depends on the store.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import krippendorff
import numpy as np
import pandas as pd


def reliability_matrix(values: pd.DataFrame) -> np.ndarray:
    """Coders × units matrix (NaN where a unit has fewer ratings) from (object_id, value) rows."""
    values = values.sort_values(["object_id"], kind="stable")
    slot = values.groupby("object_id").cumcount().to_numpy()
    units, unit_idx = np.unique(values["object_id"].to_numpy(), return_inverse=True)
    m = np.full((slot.max() + 1, len(units)), np.nan)
    m[slot, unit_idx] = values["value"].to_numpy(dtype=float)
    return m


def object_stats(ratings: pd.DataFrame) -> pd.DataFrame:
    """Per object and attribute: count, mean and (sample) std of the ratings."""
    g = ratings.groupby(["object_id", "class", "attribute"])["value"]
    out = g.agg(n="count", mean="mean", std="std").reset_index()
    return out


# The agreement table's columns, also when there is nothing to agree on: an empty table must
# still be a table (Parquet cannot store a frame without columns, and the SQL console reads it).
# ``alpha_note`` says why alpha is NaN where it is (None where alpha is a number): a NaN alone
# reads as a bug, and one rating per object is a normal early state of a store, not an error.
AGREEMENT_COLUMNS = ("class", "attribute", "n_objects", "n_ratings", "alpha_ordinal",
                     "alpha_interval", "mean", "std", "share_mean_3", "share_label_1",
                     "alpha_note")
NO_PAIRS = ("not computable: no object has two or more ratings, and Krippendorff's alpha "
            "compares ratings of the same object; collect more responses per object")
NO_VARIATION = ("not computable: the objects rated more than once all got one and the same "
                "value, so there is no disagreement to compare against")


def agreement_table(ratings: pd.DataFrame,
                    attributes: Mapping[str, Sequence[str]] | None = None) -> pd.DataFrame:
    """Per class and attribute: alpha (ordinal, interval), mean, std, share of means == 3, balance.

    ``ratings`` has columns object_id, class, attribute, value. ``attributes`` gives each
    class's attribute order (the schema's); without it attributes come sorted by name.
    """
    stats = object_stats(ratings)
    rows = []
    for cls, by_cls in ratings.groupby("class", sort=True):
        order = (attributes[cls] if attributes is not None
                 else sorted(by_cls["attribute"].unique()))
        for attr in order:
            vals = by_cls[by_cls["attribute"] == attr]
            if vals.empty:
                continue
            m = reliability_matrix(vals[["object_id", "value"]])
            note = alpha_problem(m)
            means = stats[(stats["class"] == cls) & (stats["attribute"] == attr)]["mean"]
            decided = means[means != 3]
            rows.append({
                "class": cls, "attribute": attr,
                "n_objects": int(vals["object_id"].nunique()), "n_ratings": int(len(vals)),
                "alpha_ordinal": _alpha(m, "ordinal", note),
                "alpha_interval": _alpha(m, "interval", note),
                "mean": float(vals["value"].mean()), "std": float(vals["value"].std()),
                "share_mean_3": float((means == 3).mean()),
                "share_label_1": float((decided > 3).mean()) if len(decided) else float("nan"),
                "alpha_note": note,
            })
    return pd.DataFrame(rows, columns=list(AGREEMENT_COLUMNS))


def alpha_problem(m: np.ndarray) -> str | None:
    """Why Krippendorff's alpha cannot be computed from the coders × units matrix ``m``, or None.

    Alpha needs a unit (object) with at least two values: with one rating per object the
    ``krippendorff`` package raises ("at least one unit with values assigned by at least two
    coders"), which failed whole snapshots of an early store. Where the pairable values do not
    vary the expected disagreement is 0 and alpha is 0/0.
    """
    pairable = np.sum(~np.isnan(m), axis=0) >= 2
    if not pairable.any():
        return NO_PAIRS
    values = m[:, pairable]
    if np.unique(values[~np.isnan(values)]).size < 2:
        return NO_VARIATION
    return None


def _alpha(m: np.ndarray, level: str, note: str | None) -> float:
    if note is not None:
        return float("nan")
    return float(krippendorff.alpha(reliability_data=m, level_of_measurement=level))
