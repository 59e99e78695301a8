"""Audit (curators): agreement, rating distributions, annotator quality, bans."""
from __future__ import annotations

import pandas as pd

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
        bans = store.df("SELECT annotator_id, banned_by, banned_at, reason AS ban_reason FROM bans")
        quality = quality.merge(bans, on="annotator_id", how="left")
        quality["banned"] = quality["banned_at"].notna()
    return {"agreement": agreement, "distributions": dist, "annotators": quality}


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
