"""Agreement statistics in the live store: read the ratings, compute them with `annotation`,
write the `agreement` and `object_stats` tables back.

The statistics themselves are pure functions in `annotation.agreement`; this module is the
store-facing step above them, used by `python -m annotation agreement` and `build-demo`.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from annotation.agreement import agreement_table, object_stats
from dataset.core.schema import attribute_order, get_class
from dataset.core.store import Store

if TYPE_CHECKING:
    import pandas as pd

RATINGS_SQL = """
SELECT r.object_id, o.class, r.response_id, r.attribute, r.value
FROM ratings r JOIN objects o USING (object_id)
{where}
"""


def load_ratings(store: Store, class_name: str | None = None) -> "pd.DataFrame":
    where = "WHERE o.class = ?" if class_name else ""
    return store.df(RATINGS_SQL.format(where=where), [class_name] if class_name else [])


def compute_and_store(store: Store, class_name: str | None = None) -> "pd.DataFrame":
    """Recompute agreement for one class (or all) and replace those rows in the store."""
    if class_name:
        get_class(class_name)
    ratings = load_ratings(store, class_name)
    table = agreement_table(ratings, attribute_order())
    stats = object_stats(ratings)
    classes = sorted(ratings["class"].unique()) if class_name is None else [class_name]
    with store.write() as con:
        con.register("new_agreement", table)
        con.register("new_stats", stats)
        for cls in classes:
            con.execute("DELETE FROM agreement WHERE class = ?", [cls])
            con.execute("DELETE FROM object_stats WHERE class = ?", [cls])
        if len(table):
            # the store's table keeps the numbers; why an alpha is NaN is in the returned table
            con.execute("INSERT INTO agreement BY NAME SELECT * EXCLUDE (alpha_note) "
                        "FROM new_agreement")
        if len(stats):
            con.execute("INSERT INTO object_stats BY NAME SELECT * FROM new_stats")
    return table


def not_computable(table: "pd.DataFrame") -> list[dict]:
    """The (class, attribute) pairs of an agreement table whose alpha is NaN, with the reason:
    what a snapshot's manifest records under ``agreement.not_computable``."""
    rows = table[table["alpha_note"].notna()] if "alpha_note" in table.columns else table.iloc[:0]
    return [{"class": str(r["class"]), "attribute": str(r["attribute"]),
             "reason": str(r["alpha_note"])} for _, r in rows.iterrows()]


def not_computable_summary(items: list[dict]) -> str:
    """The lines ``snapshot create`` prints when some alpha could not be computed: one per class
    and reason, naming the attributes (empty when every alpha is a number)."""
    groups: dict[tuple[str, str], list[str]] = {}
    for item in items:
        groups.setdefault((item["class"], item["reason"]), []).append(item["attribute"])
    return "\n".join(f"agreement (Krippendorff's alpha) for {cls} ({', '.join(attrs)}): {reason}; "
                     f"stored as NaN, the reason in the manifest's 'agreement'"
                     for (cls, reason), attrs in groups.items())
