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
AGREEMENT_COLUMNS = ("class", "attribute", "n_objects", "n_ratings", "alpha_ordinal",
                     "alpha_interval", "mean", "std", "share_mean_3", "share_label_1")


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
            means = stats[(stats["class"] == cls) & (stats["attribute"] == attr)]["mean"]
            decided = means[means != 3]
            rows.append({
                "class": cls, "attribute": attr,
                "n_objects": int(vals["object_id"].nunique()), "n_ratings": int(len(vals)),
                "alpha_ordinal": _alpha(m, "ordinal"), "alpha_interval": _alpha(m, "interval"),
                "mean": float(vals["value"].mean()), "std": float(vals["value"].std()),
                "share_mean_3": float((means == 3).mean()),
                "share_label_1": float((decided > 3).mean()) if len(decided) else float("nan"),
            })
    return pd.DataFrame(rows, columns=list(AGREEMENT_COLUMNS))


def _alpha(m: np.ndarray, level: str) -> float:
    if np.unique(m[~np.isnan(m)]).size < 2:
        return float("nan")
    return float(krippendorff.alpha(reliability_data=m, level_of_measurement=level))
