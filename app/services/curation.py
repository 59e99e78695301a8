"""Curate (curators): the filtered queue of objects, decisions and their log, snapshots, and
the gold items (known answers the annotation queue mixes in and Audit scores workers on)."""
from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timezone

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


# ------------------------------------------------------------------------------ gold items

GOLD_TOLERANCE = 1.0  # the form's default: "slightly" and "very" one step apart count as right


class GoldError(ValueError):
    """A gold item refused before anything was written; ``field`` names the form field."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


def gold_items(store: Store, class_name: str | None = None,
               object_id: str | None = None) -> pd.DataFrame:
    """The stored gold items (object_id, class, attribute, value, tolerance, curator,
    created_at): the one reader of the table, for the Curate page, the queue and Audit."""
    given = [(c, v) for c, v in (("o.class = ?", class_name), ("g.object_id = ?", object_id)) if v]
    return store.df("SELECT g.object_id, o.class, g.attribute, g.value, g.tolerance, g.curator, "
                    "g.created_at FROM gold_items g JOIN objects o USING (object_id) "
                    + ("WHERE " + " AND ".join(c for c, _ in given) if given else "")
                    + " ORDER BY o.class, g.object_id, g.attribute", [v for _, v in given])


def gold_prefill(store: Store, object_id: str) -> dict[str, dict]:
    """Per attribute of the object's class, what the gold form starts from: the stored gold
    answer and tolerance if there is one, else the object's mean rating (banned workers left
    out) rounded to the scale, else nothing. {attribute: {value, tolerance, gold, mean}}."""
    from dataset.core.schema import get_class
    with store.read() as con:
        row = con.execute("SELECT class FROM objects WHERE object_id = ?",
                          [str(object_id)]).fetchone()
        if row is None:
            raise GoldError("object_id", f"object_id: unknown object {object_id!r}")
        means = dict(con.execute(
            "SELECT attribute, avg(value) FROM ratings WHERE object_id = ? AND annotator_id NOT "
            "IN (SELECT annotator_id FROM bans) GROUP BY 1", [object_id]).fetchall())
        gold = {a: (v, t) for a, v, t in con.execute(
            "SELECT attribute, value, tolerance FROM gold_items WHERE object_id = ?",
            [object_id]).fetchall()}
    out = {}
    for a in get_class(row[0]).attribute_names:
        mean = means.get(a)
        value, tol = gold.get(a, (None if mean is None else float(min(5, max(1, round(mean)))),
                                  GOLD_TOLERANCE))
        out[a] = {"value": value, "tolerance": float(tol), "gold": a in gold,
                  "mean": None if mean is None else float(mean)}
    return out


def mark_gold(store: Store, principal: Principal | None, object_id: str,
              items: "dict[str, tuple[float, float]]", replace: bool = False) -> int:
    """A curator marks some of an object's questions as gold: {attribute: (known answer on the
    1..5 scale, tolerance 0..2)}; an attribute already gold gets the new answer, and with
    ``replace`` the object's other gold items are removed (the form shows the whole set).

    Checked before anything is written (annotation.gold.check_gold), all items in one
    transaction: the curator, the object (it must exist), every attribute (one of its class's
    questions) and value; one bad item refuses them all with a GoldError naming its field.
    Returns how many items were stored.
    """
    from annotation.gold import check_gold
    from dataset.core.schema import get_class
    if not isinstance(object_id, str) or not object_id.strip():
        raise GoldError("object_id", "object_id: choose an object")
    if not isinstance(items, dict) or not items:
        raise GoldError("attribute", "attribute: mark at least one question as gold")
    rows = []
    for attr, pair in items.items():
        if not isinstance(pair, (tuple, list)) or len(pair) != 2:
            raise GoldError(f"{attr}", f"{attr}: expected (known answer, tolerance), got {pair!r}")
        rows.append((object_id, attr, *pair))
    frame = pd.DataFrame(rows, columns=["object_id", "attribute", "value", "tolerance"])
    try:
        gold = check_gold(frame)
    except ValueError as exc:  # "gold row N: what": name the question instead of the row
        msg = str(exc)
        head, _, what = msg.partition(": ")
        pos = int(head.rsplit(" ", 1)[1]) if head.startswith("gold row ") else None
        attr = (str(frame["attribute"].iloc[pos]).strip() if pos is not None else "") or "attribute"
        raise GoldError(attr, f"{attr}: {what or msg}") from None
    now = datetime.now(timezone.utc).replace(tzinfo=None)
    with store.write() as con:
        require_curator(con, principal)
        row = con.execute("SELECT class FROM objects WHERE object_id = ?", [object_id]).fetchone()
        if row is None:
            raise GoldError("object_id", f"object_id: unknown object {object_id!r}")
        names = get_class(row[0]).attribute_names
        for attr in gold["attribute"]:
            if attr not in names:
                raise GoldError(str(attr), f"{attr}: not a question about a {row[0]}; expected "
                                           f"one of {names}")
        if replace:
            con.execute(f"DELETE FROM gold_items WHERE object_id = ? AND attribute NOT IN "
                        f"({', '.join('?' * len(gold))})", [object_id, *gold["attribute"]])
        con.executemany("INSERT OR REPLACE INTO gold_items VALUES (?, ?, ?, ?, ?, ?)",
                        [[r.object_id, r.attribute, r.value, r.tolerance,
                          principal.annotator_id, now] for r in gold.itertuples()])
    return len(gold)


def remove_gold(store: Store, principal: Principal | None, object_id: str,
                attributes: Sequence[str] | None = None) -> int:
    """A curator removes gold items of one object (the given attributes, or all of them).
    KeyError when there is none to remove; the ratings given to them stay."""
    with store.write() as con:
        require_curator(con, principal)
        have = {a for (a,) in con.execute("SELECT attribute FROM gold_items WHERE object_id = ?",
                                          [str(object_id)]).fetchall()}
        gone = have if attributes is None else set(attributes)
        missing = sorted(gone - have) if attributes is not None else []
        if not have or missing:
            raise KeyError(f"object {object_id!r} has no gold item for "
                           f"{missing or 'any attribute'}")
        con.executemany("DELETE FROM gold_items WHERE object_id = ? AND attribute = ?",
                        [[object_id, a] for a in sorted(gone)])
    return len(gone)
