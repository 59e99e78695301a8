"""Annotate: which object comes next, what a valid response is, and storing it once."""
from __future__ import annotations

import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone

from app.services.common import TOKEN_RE, new_token
from dataset.core import accounts
from dataset.core.accounts import Principal
from dataset.core.schema import get_class
from dataset.core.store import Store

TARGET_RATINGS = 10      # responses per object before others go first (the AMT data has ~10)
MIN_CHARS = 20
MIN_WORDS = 4
MAX_CHARS = 1000
DESCRIPTION_GUIDE = (
    "Describe this object's shape and its parts so that someone could pick it out from other "
    "objects of its kind: its overall form, proportions, and parts such as arms, cushions, "
    "wheels, wings or engines. Not just its name (\"a couch\" is not enough). "
    f"At least {MIN_WORDS} words and {MIN_CHARS} characters.")


@dataclass
class Assignment:
    """One object shown to one person in one form instance; lives in their session only."""
    object_id: str
    class_name: str
    token: str
    shown_at: float  # time.time() when the form was shown (server clock)


@dataclass
class SubmitResult:
    stored: bool
    duplicate: bool = False
    errors: dict[str, str] = field(default_factory=dict)
    response_id: str | None = None
    seconds: float | None = None


NEXT_OBJECT_SQL = """
WITH counts AS (
    SELECT object_id, count(*) AS n FROM sentences
    WHERE annotator_id NOT IN (SELECT annotator_id FROM bans) GROUP BY object_id
), mine AS (
    SELECT object_id FROM sentences WHERE annotator_id = $who
    UNION SELECT object_id FROM ratings WHERE annotator_id = $who
)
SELECT o.object_id, o.class, coalesce(c.n, 0) AS n
FROM objects o
JOIN renders r ON r.object_id = o.object_id AND r.kind = 'shaded'
              AND r.mesh_checksum = o.mesh_checksum
LEFT JOIN counts c ON c.object_id = o.object_id
WHERE o.status = 'accepted' AND o.object_id NOT IN (SELECT object_id FROM mine) {cls}
ORDER BY coalesce(c.n, 0) >= $target,
         CASE WHEN coalesce(c.n, 0) < $target THEN coalesce(c.n, 0) ELSE 0 END,
         md5($who || chr(31) || o.object_id)
LIMIT 1
"""


def next_object(store: Store, annotator_id: str, class_name: str | None = None,
                target: int = TARGET_RATINGS) -> Assignment | None:
    """The next object this person has not rated, or None when there is none.

    Objects with fewer than `target` responses come first, fewest first; the rest after them.
    Ties are broken by a hash of (person, object), so people working at the same time start on
    different objects. Only accepted objects with a shaded turntable are shown, and banned
    annotators' responses do not count toward `target`.
    """
    params = {"who": annotator_id, "target": target}
    cls = ""
    if class_name:
        get_class(class_name)
        cls, params["cls"] = "AND o.class = $cls", class_name
    with store.read() as con:
        row = con.execute(NEXT_OBJECT_SQL.format(cls=cls), params).fetchone()
    if row is None:
        return None
    return Assignment(row[0], row[1], new_token("app"), time.time())


def clean_description(text: str | None) -> str:
    """Blanks collapsed, control characters dropped: one line of text as stored."""
    text = "".join(ch if ch.isprintable() else " " for ch in (text or ""))
    return " ".join(text.split())


def validate_annotation(class_name: str, answers: Mapping[str, str | None],
                        text: str | None) -> tuple[dict[str, int], str, dict[str, str]]:
    """(values 1-5 by attribute, cleaned description, errors by field) for one form.

    A field's error names its question and what is expected; every field is checked, so the
    person sees all problems at once. Answers must be exactly the schema's labels.
    """
    cls = get_class(class_name)
    values, errors = {}, {}
    unknown = sorted(set(answers) - set(cls.attribute_names))
    if unknown:
        errors["form"] = f"unknown questions {unknown} for a {class_name}"
    for a in cls.attributes:
        given = answers.get(a.name)
        if given is None or given == "":
            errors[a.name] = f"{a.question}: choose one of the five answers"
        elif given not in a.labels:
            errors[a.name] = f"{a.question}: {given!r} is not one of {list(a.labels)}"
        else:
            values[a.name] = a.labels.index(given) + 1
    desc = clean_description(text)
    words = re.findall(r"[^\W\d_]+", desc)
    if not desc:
        errors["description"] = "description: required — " + DESCRIPTION_GUIDE
    elif len(desc) > MAX_CHARS:
        errors["description"] = f"description: at most {MAX_CHARS} characters (got {len(desc)})"
    elif len(desc) < MIN_CHARS or len(words) < MIN_WORDS:
        errors["description"] = (f"description: too short ({len(words)} words, {len(desc)} "
                                 f"characters); " + DESCRIPTION_GUIDE)
    return values, desc, errors


def submit_annotation(store: Store, principal: Principal | None, assignment: Assignment | None,
                      answers: Mapping[str, str | None], text: str | None,
                      now: float | None = None) -> SubmitResult:
    """Validate and store one response (six ratings, the sentence, time on task) atomically.

    The assignment's token is the response id: submitting the same form twice stores it once
    and the second call reports `duplicate`. A person rates an object once, a banned worker
    cannot submit, and an object rejected meanwhile is no longer taken.
    """
    if principal is None:
        return SubmitResult(False, errors={"form": "sign in with your worker id first"})
    if assignment is None or not TOKEN_RE.match(str(assignment.token)) \
            or not str(assignment.token).startswith("app-"):
        return SubmitResult(False, errors={"form": "this form is no longer valid; reload the page"})
    values, desc, errors = validate_annotation(assignment.class_name, answers, text)
    if errors:
        return SubmitResult(False, errors=errors)
    now = time.time() if now is None else now
    seconds = max(0.0, now - assignment.shown_at)
    submitted = datetime.fromtimestamp(now, timezone.utc).replace(tzinfo=None)
    shown = datetime.fromtimestamp(assignment.shown_at, timezone.utc).replace(tzinfo=None)
    who, oid, rid = principal.annotator_id, assignment.object_id, assignment.token
    with store.write() as con:
        done = con.execute("SELECT annotator_id FROM sentences WHERE response_id = ?",
                           [rid]).fetchall()
        if done:
            if done[0][0] != who:
                return SubmitResult(False, errors={"form": "this form belongs to someone else"})
            return SubmitResult(False, duplicate=True, response_id=rid)
        if accounts.is_banned(con, who):
            return SubmitResult(False, errors={"form": f"worker {who} can no longer submit work"})
        row = con.execute("SELECT class, status FROM objects WHERE object_id = ?", [oid]).fetchall()
        if not row or row[0][1] != "accepted" or row[0][0] != assignment.class_name:
            return SubmitResult(False, errors={"form": f"object {oid} is no longer being "
                                                       f"annotated; take the next one"})
        again = con.execute("SELECT 1 FROM sentences WHERE annotator_id = ? AND object_id = ? "
                            "UNION ALL SELECT 1 FROM ratings WHERE annotator_id = ? AND "
                            "object_id = ? LIMIT 1", [who, oid, who, oid]).fetchall()
        if again:
            return SubmitResult(False, errors={"form": f"you have already rated object {oid}"})
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role, note) VALUES "
                    "(?, 'annotator', 'signed in with a worker id')", [who])
        con.execute("INSERT INTO sentences VALUES (?, ?, ?, ?, ?, 'app')",
                    [rid, oid, who, desc, submitted])
        con.executemany("INSERT INTO ratings VALUES (?, ?, ?, ?, ?, ?, 'app')",
                        [[rid, oid, who, attr, v, submitted] for attr, v in values.items()])
        con.execute("INSERT INTO response_times VALUES (?, ?, ?, ?, ?, ?)",
                    [rid, who, oid, shown, submitted, seconds])
    return SubmitResult(True, response_id=rid, seconds=seconds)


def annotation_progress(store: Store, annotator_id: str) -> dict:
    with store.read() as con:
        mine = con.execute("SELECT count(*) FROM sentences WHERE annotator_id = ?",
                           [annotator_id]).fetchone()[0]
    return {"submitted": int(mine)}
