"""Curate (curators): the filtered queue of objects, decisions and their log, snapshots."""
from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from app.services.signin import check_curator
from dataset.core.accounts import Principal, require_curator
from dataset.core.store import Store

FLAG_FILTERS = ("any", "flagged", "not flagged")
STATUSES = ("pending", "accepted", "rejected")


def check_names(store: Store) -> list[str]:
    with store.read() as con:
        return [r[0] for r in con.execute(
            "SELECT DISTINCT check_name FROM curation_checks ORDER BY 1").fetchall()]


# a flagged check newer than the object's last curator decision (none: every flag is open)
OPEN_FLAG = ("k.flagged AND k.computed_at > coalesce((SELECT max(d.decided_at) FROM "
             "curation_decisions d WHERE d.object_id = k.object_id), TIMESTAMP '1970-01-01')")


def curation_queue(store: Store, classes: Sequence[str] = (), statuses: Sequence[str] = (),
                   check: str | None = None, flag: str = "any", min_score: float | None = None,
                   max_score: float | None = None) -> pd.DataFrame:
    """Objects matching the curator's filter, with their flagged checks and status.

    `flag` applies to `check` when one is given, else to any check; the score bounds apply to
    `check`'s score (they need a check). "flagged" means a flag no curator has answered yet: a
    flag raised (or re-raised, e.g. by an annotator's broken report) after the object's last
    decision, so a decided object leaves the list and the queue empties as the curator works.
    """
    if flag not in FLAG_FILTERS:
        raise ValueError(f"flag filter must be one of {FLAG_FILTERS}, got {flag!r}")
    bad = sorted(set(statuses) - set(STATUSES))
    if bad:
        raise ValueError(f"unknown statuses {bad}; expected some of {STATUSES}")
    if (min_score is not None or max_score is not None) and not check:
        raise ValueError("a score range needs a check to take the score from")
    where, params = [], []
    if classes:
        where.append(f"o.class IN ({', '.join('?' * len(classes))})")
        params += list(classes)
    if statuses:
        where.append(f"o.status IN ({', '.join('?' * len(statuses))})")
        params += list(statuses)
    if check:
        sub = "SELECT 1 FROM curation_checks k WHERE k.object_id = o.object_id AND k.check_name = ?"
        params.append(check)
        if flag != "any":
            sub += f" AND {'' if flag == 'flagged' else 'NOT '}({OPEN_FLAG})"
        if min_score is not None:
            sub += " AND k.score >= ?"
            params.append(float(min_score))
        if max_score is not None:
            sub += " AND k.score <= ?"
            params.append(float(max_score))
        where.append(f"EXISTS ({sub})")
    elif flag != "any":
        op = "" if flag == "flagged" else "NOT "
        where.append(f"{op}EXISTS (SELECT 1 FROM curation_checks k WHERE k.object_id = o.object_id "
                     f"AND {OPEN_FLAG})")
    sql = f"""
        SELECT o.object_id, o.class, o.status,
               coalesce(string_agg(c.check_name, ', ' ORDER BY c.check_name)
                        FILTER (WHERE c.flagged), '') AS flagged_checks,
               {'max(c.score) FILTER (WHERE c.check_name = ?)' if check else 'NULL'} AS score,
               o.status_reason, o.status_by, o.status_at
        FROM objects o LEFT JOIN curation_checks c USING (object_id)
        {'WHERE ' + ' AND '.join(where) if where else ''}
        GROUP BY ALL ORDER BY o.class, o.object_id"""
    if check:
        params = [check] + params
    return store.df(sql, params)


def object_checks(store: Store, object_id: str) -> pd.DataFrame:
    return store.df("SELECT check_name, flagged, score, threshold, reason FROM curation_checks "
                    "WHERE object_id = ? ORDER BY flagged DESC, check_name", [object_id])


def decide(store: Store, principal: Principal | None, object_ids: Sequence[str], status: str,
           reason: str = "") -> int:
    """A curator's accept/reject of some objects, logged; refused to anyone else."""
    from dataset.curation.decisions import decide_in
    if not object_ids:
        raise ValueError("no objects selected")
    with store.write() as con:
        require_curator(con, principal)
        return decide_in(con, list(object_ids), status, principal.annotator_id, reason)


def decision_log(store: Store, object_id: str | None = None, limit: int = 200) -> pd.DataFrame:
    where = "WHERE object_id = ?" if object_id else ""
    return store.df(f"SELECT decided_at, object_id, previous_status, status, reason, curator "
                    f"FROM curation_decisions {where} ORDER BY decided_at DESC LIMIT {int(limit)}",
                    [object_id] if object_id else [])


def create_snapshot(store: Store, principal: Principal | None, version: str, note: str = "",
                    tie_rule: str = "random") -> dict:
    """`dataset.snapshot.create` for a curator: rejected objects and banned workers left out."""
    from dataset import snapshot
    check_curator(store, principal)
    note = note.strip() or f"created in the app by {principal.annotator_id}"
    return snapshot.create(store, version.strip(), note=note, tie_rule=tie_rule)


def snapshot_versions(store: Store) -> list[str]:
    from dataset.core.catalog import list_versions
    return [m["version"] for m in list_versions(store)]
