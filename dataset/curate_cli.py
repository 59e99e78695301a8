"""Curator decisions and listings shared by the CLI and the app."""
from __future__ import annotations

from datetime import datetime, timezone

import pandas as pd

from dataset.store import Store

LIST_SQL = """
SELECT o.object_id, o.class, o.status, c.check_name, round(c.score, 4) AS score,
       c.threshold, c.reason
FROM curation_checks c JOIN objects o USING (object_id)
WHERE c.flagged {cls}
ORDER BY o.class, o.object_id, c.check_name
"""


def flagged_checks(store: Store, class_name: str | None = None) -> pd.DataFrame:
    cls = "AND o.class = ?" if class_name else ""
    return store.df(LIST_SQL.format(cls=cls), [class_name] if class_name else [])


def decide(store: Store, object_ids: list[str], status: str, curator: str,
           reason: str = "") -> int:
    """Record a curator's accept/reject; returns how many objects changed."""
    if status not in ("accepted", "rejected", "pending"):
        raise ValueError(f"status must be accepted, rejected or pending, got {status!r}")
    if status == "rejected" and not reason.strip():
        raise ValueError("a rejection needs a reason (e.g. 'broken mesh', 'not a couch')")
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    with store.write() as con:
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role) VALUES (?, 'curator')",
                    [curator])
        role = con.execute("SELECT role FROM annotators WHERE annotator_id = ?",
                           [curator]).fetchone()[0]
        if role != "curator":
            raise PermissionError(f"{curator!r} is registered as {role}, not a curator")
        missing = [o for o in object_ids if con.execute(
            "SELECT 1 FROM objects WHERE object_id = ?", [o]).fetchone() is None]
        if missing:
            raise KeyError(f"unknown object ids: {missing[:5]}")
        for oid in object_ids:
            con.execute("UPDATE objects SET status = ?, status_reason = ?, status_by = ?, "
                        "status_at = ? WHERE object_id = ?",
                        [status, reason or f"{status} by curator", curator, now, oid])
    return len(object_ids)
