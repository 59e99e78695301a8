"""Curator decisions and listings shared by the CLI and the app."""
from __future__ import annotations

from datetime import datetime, timezone
from typing import TYPE_CHECKING

from dataset.core.store import Store

if TYPE_CHECKING:
    import pandas as pd

LIST_SQL = """
SELECT o.object_id, o.class, o.status, c.check_name, round(c.score, 4) AS score,
       c.threshold, c.reason
FROM curation_checks c JOIN objects o USING (object_id)
WHERE c.flagged {cls}
ORDER BY o.class, o.object_id, c.check_name
"""


def flagged_checks(store: Store, class_name: str | None = None) -> "pd.DataFrame":
    cls = "AND o.class = ?" if class_name else ""
    return store.df(LIST_SQL.format(cls=cls), [class_name] if class_name else [])


def decide(store: Store, object_ids: list[str], status: str, curator: str,
           reason: str = "") -> int:
    """Record a curator's accept/reject; returns how many objects changed."""
    with store.write() as con:
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role) VALUES (?, 'curator')",
                    [curator])
        return decide_in(con, object_ids, status, curator, reason)


def decide_in(con, object_ids: list[str], status: str, curator: str, reason: str = "") -> int:
    """`decide` inside the caller's transaction (the app checks the curator's sign-in in it).

    Every decision is appended to `curation_decisions` (who, when, from which status), so the
    log keeps the whole history while `objects.status` holds the latest.
    """
    if status not in ("accepted", "rejected", "pending"):
        raise ValueError(f"status must be accepted, rejected or pending, got {status!r}")
    if status == "rejected" and not reason.strip():
        raise ValueError("a rejection needs a reason (e.g. 'broken mesh', 'not a couch')")
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    rows = con.execute("SELECT role FROM annotators WHERE annotator_id = ?", [curator]).fetchall()
    role = rows[0][0] if rows else None  # fetchall: DuckDB refuses register() mid-result
    if role != "curator":
        raise PermissionError(f"{curator!r} is registered as {role}, not a curator")
    # The ids as a temporary table from one list parameter: no pandas (40.2: `curate` is light)
    ids = list(dict.fromkeys(str(o) for o in object_ids))
    con.execute("CREATE OR REPLACE TEMP TABLE decided_ids AS "
                "SELECT unnest(?::VARCHAR[]) AS object_id", [ids])
    missing = con.execute("SELECT object_id FROM decided_ids WHERE object_id NOT IN "
                          "(SELECT object_id FROM objects) ORDER BY 1 LIMIT 5").fetchall()
    if missing:
        raise KeyError(f"unknown object ids: {[m[0] for m in missing]}")
    text = reason.strip() or f"{status} by curator"
    con.execute("INSERT INTO curation_decisions SELECT o.object_id, ?, o.status, ?, ?, ? "
                "FROM objects o JOIN decided_ids USING (object_id)", [status, text, curator, now])
    con.execute("UPDATE objects SET status = ?, status_reason = ?, status_by = ?, status_at = ? "
                "WHERE object_id IN (SELECT object_id FROM decided_ids)",
                [status, text, curator, now])
    con.execute("DROP TABLE decided_ids")
    return len(ids)
