"""Audit (curators): agreement, rating distributions, annotator quality and gold accuracy, bans."""
from __future__ import annotations

import pandas as pd

from annotation.gold import FLAG_BELOW, MIN_GOLD_RATINGS
from app.services.curation import gold_items
from app.services.signin import check_curator
from dataset.core import accounts
from dataset.core.accounts import Principal
from dataset.core.store import Store


def live_ratings(store: Store, class_name: str | None = None,
                 include_banned: bool = False) -> pd.DataFrame:
    where = ["o.class = ?"] if class_name else []
    if not include_banned:
        where.append("r.annotator_id NOT IN (SELECT annotator_id FROM bans)")
    sql = ("SELECT r.response_id, r.object_id, o.class, r.annotator_id, r.attribute, r.value "
           "FROM ratings r JOIN objects o USING (object_id) "
           + ("WHERE " + " AND ".join(where) if where else ""))
    return store.df(sql, [class_name] if class_name else [])


def audit(store: Store, principal: Principal | None, class_name: str | None = None,
          include_banned: bool = False) -> dict[str, pd.DataFrame]:
    """The tables of the Audit page (curators only): agreement, distributions, annotators."""
    from annotation.agreement import agreement_table
    from annotation.quality import annotator_quality
    from dataset.core.schema import attribute_order
    check_curator(store, principal)
    ratings = live_ratings(store, class_name, include_banned)
    times = store.df("SELECT response_id, seconds FROM response_times")
    agreement = agreement_table(ratings, attribute_order()) if len(ratings) else pd.DataFrame()
    dist = (ratings.groupby(["class", "attribute", "value"]).size().rename("count").reset_index()
            if len(ratings) else pd.DataFrame(columns=["class", "attribute", "value", "count"]))
    quality = annotator_quality(ratings, times) if len(ratings) else pd.DataFrame()
    if len(quality):
        quality = with_gold_accuracy(quality, ratings, gold_items(store, class_name))
        bans = store.df("SELECT annotator_id, banned_by, banned_at, reason AS ban_reason FROM bans")
        quality = quality.merge(bans, on="annotator_id", how="left")
        quality["banned"] = quality["banned_at"].notna()
    return {"agreement": agreement, "distributions": dist, "annotators": quality}


LEVELS = (1, 2, 3, 4, 5)   # the rating scale: every question has five answers


def distribution_panels(dist: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """Per class with ratings, its own attributes' counts at each of the five levels (0 where
    none), in the schema's order, the question as each panel's title.

    One chart faceted by every attribute of every class drew 18 columns, each class's row empty
    in the other classes' 12, clipped at the page's right edge; per class, six panels of five
    bars fit the width."""
    from dataset.core.schema import class_names, get_class
    panels = []
    for name in class_names():
        got = dist[dist["class"] == name]
        if got.empty:
            continue
        cls = get_class(name)
        full = pd.MultiIndex.from_product([[a.name for a in cls.attributes], LEVELS],
                                          names=["attribute", "value"]).to_frame(index=False)
        counts = got.groupby(["attribute", "value"])["count"].sum().reset_index()
        full = full.merge(counts, on=["attribute", "value"], how="left").fillna({"count": 0})
        full["count"] = full["count"].astype(int)
        full["question"] = full["attribute"].map({a.name: a.question for a in cls.attributes})
        labels = {a.name: a.labels for a in cls.attributes}
        full["answer"] = [labels[a][v - 1] for a, v in zip(full["attribute"], full["value"])]
        panels.append((name, full))
    return panels


GOLD_COLUMNS = ["gold_ratings", "gold_accuracy", "gold_mae", "gold_flagged"]
GOLD_FLAG_BELOW, GOLD_MIN_RATINGS = FLAG_BELOW, MIN_GOLD_RATINGS  # annotation.gold's flag rule


def with_gold_accuracy(quality: pd.DataFrame, ratings: pd.DataFrame,
                       gold: pd.DataFrame) -> pd.DataFrame:
    """The annotator table with each worker's gold accuracy (annotation.gold.gold_accuracy)
    placed beside their agreement (after loo_mae): gold_ratings (their ratings of gold
    questions), gold_accuracy (share within tolerance), gold_mae, gold_flagged (low accuracy
    over enough gold ratings). A flag for a curator to look at; nothing is banned by it. A
    worker who rated no gold question has 0 gold ratings and NaN accuracy (unknown, not bad)."""
    from annotation.gold import gold_accuracy
    acc = gold_accuracy(ratings, gold) if len(gold) else pd.DataFrame(
        columns=["worker_id", "gold_ratings", "gold_accuracy", "gold_mae", "flagged"])
    acc = acc.rename(columns={"worker_id": "annotator_id", "flagged": "gold_flagged"})
    out = quality.merge(acc[["annotator_id", *GOLD_COLUMNS]], on="annotator_id", how="left")
    out["gold_ratings"] = out["gold_ratings"].fillna(0).astype(int)
    out["gold_accuracy"] = out["gold_accuracy"].astype(float)
    out["gold_mae"] = out["gold_mae"].astype(float)
    out["gold_flagged"] = out["gold_flagged"].astype("boolean").fillna(False).astype(bool)
    cols = [c for c in out.columns if c not in GOLD_COLUMNS]
    at = cols.index("loo_mae") + 1 if "loo_mae" in cols else len(cols)
    return out[cols[:at] + GOLD_COLUMNS + cols[at:]]


def gold_summary(annotators: pd.DataFrame, limit: int = 50) -> pd.DataFrame:
    """The Audit page's gold table: the annotators with gold ratings, lowest accuracy first,
    accuracy beside agreement, as display text (at most ``limit`` rows)."""
    cols = ["annotator_id", "gold_ratings", "gold_accuracy", "gold_mae", "gold_flagged",
            "loo_r", "loo_mae", "responses", "banned"]
    if annotators.empty or "gold_ratings" not in annotators:
        return pd.DataFrame(columns=cols)
    g = annotators[annotators["gold_ratings"] > 0].sort_values(
        ["gold_accuracy", "annotator_id"]).head(limit)
    out = g[[c for c in cols if c in g.columns]].copy()
    out["gold_accuracy"] = out["gold_accuracy"].map(lambda x: f"{x:.0%}")
    for c in ("gold_mae", "loo_r", "loo_mae"):
        if c in out:
            out[c] = out[c].map(lambda x: "" if pd.isna(x) else f"{x:.2f}")
    out["gold_flagged"] = out["gold_flagged"].map({True: "flagged", False: ""})
    return out.reset_index(drop=True)


def ban(store: Store, principal: Principal | None, annotator_id: str, reason: str) -> None:
    accounts.ban(store, principal, annotator_id, reason)


MAX_SENTENCES = 500


def sentences(store: Store, principal: Principal | None, class_name: str | None = None,
              annotator: str | None = None, contains: str = "",
              limit: int = MAX_SENTENCES) -> pd.DataFrame:
    """Descriptions for review (curators only), newest first: who wrote what about which object.

    At most `limit` rows (the page shows a bounded table, not the whole store); `contains`
    matches case-insensitively as plain text (no pattern syntax). The text column is made
    spreadsheet-safe, since the table's download button writes a CSV.
    """
    from dataset.core.text import spreadsheet_safe
    check_curator(store, principal)
    given = [(cond, value) for cond, value in [
        ("o.class = ?", class_name), ("s.annotator_id = ?", annotator),
        ("strpos(lower(s.text), lower(?)) > 0", contains.strip()[:200])] if value]
    where, params = [c for c, _ in given], [v for _, v in given]
    df = store.df("SELECT s.submitted_at, s.object_id, o.class, s.annotator_id, s.text, "
                  "s.annotator_id IN (SELECT annotator_id FROM bans) AS banned, s.batch "
                  "FROM sentences s JOIN objects o USING (object_id) "
                  + ("WHERE " + " AND ".join(where) if where else "")
                  + f" ORDER BY s.submitted_at DESC, s.response_id LIMIT {max(1, min(int(limit), MAX_SENTENCES))}",
                  params)
    df["text"] = df["text"].map(spreadsheet_safe)
    return df
