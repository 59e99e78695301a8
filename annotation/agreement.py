"""Inter-annotator agreement and per-object rating statistics.

Worker ids are unknown in the public data, so Krippendorff's alpha treats each object as a unit
and its ratings as the values of anonymous coders: alpha only compares values within a unit, so
which coder gave which value does not matter.
"""
from __future__ import annotations

import krippendorff
import numpy as np
import pandas as pd

from dataset.schema import get_class
from dataset.store import Store

RATINGS_SQL = """
SELECT r.object_id, o.class, r.response_id, r.attribute, r.value
FROM ratings r JOIN objects o USING (object_id)
{where}
"""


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


def agreement_table(ratings: pd.DataFrame) -> pd.DataFrame:
    """Per class and attribute: alpha (ordinal, interval), mean, std, share of means == 3, balance."""
    stats = object_stats(ratings)
    rows = []
    for cls, by_cls in ratings.groupby("class", sort=True):
        order = get_class(cls).attribute_names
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
    return pd.DataFrame(rows)


def _alpha(m: np.ndarray, level: str) -> float:
    if np.unique(m[~np.isnan(m)]).size < 2:
        return float("nan")
    return float(krippendorff.alpha(reliability_data=m, level_of_measurement=level))


def load_ratings(store: Store, class_name: str | None = None) -> pd.DataFrame:
    where = "WHERE o.class = ?" if class_name else ""
    return store.df(RATINGS_SQL.format(where=where), [class_name] if class_name else [])


def compute_and_store(store: Store, class_name: str | None = None) -> pd.DataFrame:
    """Recompute agreement for one class (or all) and replace those rows in the store."""
    if class_name:
        get_class(class_name)
    ratings = load_ratings(store, class_name)
    table = agreement_table(ratings)
    stats = object_stats(ratings)
    classes = sorted(ratings["class"].unique()) if class_name is None else [class_name]
    with store.write() as con:
        con.register("new_agreement", table)
        con.register("new_stats", stats)
        for cls in classes:
            con.execute("DELETE FROM agreement WHERE class = ?", [cls])
            con.execute("DELETE FROM object_stats WHERE class = ?", [cls])
        if len(table):
            con.execute("INSERT INTO agreement BY NAME SELECT * FROM new_agreement")
        if len(stats):
            con.execute("INSERT INTO object_stats BY NAME SELECT * FROM new_stats")
    return table
