"""Annotate: which object comes next, what a valid response is, and storing it once.

Every write here goes to the live store (`dataset.core.live`, SQLite in WAL mode beside
store.duckdb) and never waits for store.duckdb's writer: drafts, submissions, skips. The
mover (`dataset.core.mover`) takes answers on into store.duckdb, right away when the file is
free, else from a background thread as soon as it is; `snapshot create` runs it first. What
the queue and the checks need of store.duckdb comes from `liveview` (issue 38).
"""
from __future__ import annotations

import json
import logging
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone

from app.services import liveview, queueing
from app.services.common import TOKEN_RE, new_token
from app.services.queueing import QueueConfigError  # noqa: F401  (the pages catch it from here)
from dataset.core import accounts
from dataset.core import mover
from dataset.core.accounts import Principal
from dataset.core.live import LiveStoreError, StoreBusy, live_store, without_waiting
from dataset.core.schema import get_class
from dataset.core.store import Store

log = logging.getLogger("app.annotation")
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
    UNION SELECT object_id FROM annotation_skips WHERE annotator_id = $who
)
SELECT o.object_id, o.class, coalesce(c.n, 0) AS n,
       o.object_id IN (SELECT object_id FROM mine) AS mine,
       o.object_id IN (SELECT object_id FROM gold_items) AS gold
FROM objects o
JOIN renders r ON r.object_id = o.object_id AND r.kind = 'shaded'
              AND r.mesh_checksum = o.mesh_checksum
LEFT JOIN counts c ON c.object_id = o.object_id
WHERE o.status = 'accepted' {cls}
ORDER BY o.object_id
"""

# every object a worker was served and finished (rated or skipped), and the gold ones among them
SERVED_SQL = """
WITH mine AS (
    SELECT object_id FROM sentences WHERE annotator_id = $who
    UNION SELECT object_id FROM ratings WHERE annotator_id = $who
    UNION SELECT object_id FROM annotation_skips WHERE annotator_id = $who
)
SELECT count(*), count(*) FILTER (WHERE object_id IN (SELECT object_id FROM gold_items)) FROM mine
"""


def next_object(store: Store, annotator_id: str, class_name: str | None = None,
                target: int = TARGET_RATINGS, settings=None) -> Assignment | None:
    """The next object this person has not rated, or None when there is none.

    Only accepted objects with a shaded turntable are candidates, never one the person rated,
    skipped or reported broken, and banned annotators' responses do not count toward `target`.
    Among them the queue's policy chooses (`app.services.queueing`: `$GBEO_QUEUE_POLICY`,
    default least-annotated: objects with fewer than `target` responses first, fewest first,
    ties by a hash of (person, object) so people working at the same time start on different
    objects), and gold objects come in at the gold rate (`$GBEO_GOLD_RATE`). With
    `$GBEO_QUEUE_REDUNDANCY=on`, an object whose labels are settled (`annotation.redundancy`)
    counts as having `target` responses, so people are asked about unsettled ones first. Nothing in the
    assignment says whether the object is gold, and which objects are gold is drawn from a server
    secret (`queueing.gold_key`). `settings`: a `queueing.QueueSettings`
    (default: from the environment; a bad value raises `queueing.QueueConfigError`).

    Never waits for store.duckdb (issue 38): its tables come from `liveview.current` (read
    again when they changed and the file is free), the answers not yet moved into it from the
    live store, so a snapshot or an import in progress does not hold the next object up.
    """
    settings = queueing.queue_settings() if settings is None else settings
    if class_name:
        get_class(class_name)
    view = liveview.current(store, redundancy=settings.redundancy, target=target)
    rated, skipped = liveview.live_done(store, annotator_id)
    mine_all = view.done.get(annotator_id, set()) | rated | skipped
    counts = dict(view.counts)
    for _, who, oid in liveview.arrivals(store, view):
        if who not in view.bans:
            counts[oid] = counts.get(oid, 0) + 1
    c = view.candidates
    if class_name:
        c = c[c["class"] == class_name]
    candidates = c.reset_index(drop=True).assign(
        n=[counts.get(o, 0) for o in c["object_id"]],
        mine=[o in mine_all for o in c["object_id"]])
    if settings.redundancy and view.settled:  # settled objects go behind the others, as full ones do
        open_ = (candidates["n"] > 0) & (candidates["n"] < target)
        candidates.loc[open_ & candidates["object_id"].isin(view.settled), "n"] = target
    served, gold_served = len(mine_all), len(mine_all & view.gold)
    row = queueing.pick(store, candidates, annotator_id, target, served, gold_served, settings)
    if row is None:
        return None
    return Assignment(str(candidates["object_id"].iloc[row]), str(candidates["class"].iloc[row]),
                      new_token("app"), time.time())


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

    Stored means committed to the live store (one SQLite transaction, fsynced); the mover then
    copies it into store.duckdb. The ban and the object's status are checked against the
    latest reading of store.duckdb (`liveview`): while another process holds that file, a ban
    or a rejection made in that spell is seen when it ends (a snapshot leaves banned workers
    and rejected objects out whatever was stored).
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
    who, oid, rid = principal.annotator_id, assignment.object_id, assignment.token
    view = liveview.current(store)
    with live_store(store.root).write() as con:
        done = con.execute("SELECT annotator_id FROM responses WHERE response_id = ?",
                           [rid]).fetchall()
        if done:
            if done[0][0] != who:
                return SubmitResult(False, errors={"form": "this form belongs to someone else"})
            return SubmitResult(False, duplicate=True, response_id=rid)
        if who in view.bans:
            return SubmitResult(False, errors={"form": f"worker {who} can no longer submit work"})
        row = view.objects.get(oid)
        if row is None or row[1] != "accepted" or row[0] != assignment.class_name:
            return SubmitResult(False, errors={"form": "this object is no longer being "
                                                       "annotated; take the next one"})
        if oid in view.done.get(who, ()) or con.execute(
                "SELECT 1 FROM responses WHERE annotator_id = ? AND object_id = ?",
                [who, oid]).fetchone():
            return SubmitResult(False, errors={"form": "you have already rated this object; "
                                                       "take the next one"})
        con.execute("INSERT INTO responses (response_id, annotator_id, object_id, class, text, "
                    "ratings, shown_at, submitted_at, seconds) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [rid, who, oid, assignment.class_name, desc, json.dumps(values),
                     float(assignment.shown_at), float(now), seconds])
        con.execute("DELETE FROM drafts WHERE annotator_id = ? AND token = ?", [who, rid])
    _move_soon(store)
    return SubmitResult(True, response_id=rid, seconds=seconds)


def flush(store: Store) -> int:
    """Move every answer submitted so far into store.duckdb, waiting for the file if it must;
    the number of responses moved. For whoever reads store.duckdb's tables and needs the
    latest answers there (`snapshot create` does the same itself)."""
    return mover.move(store).responses


def _move_soon(store: Store) -> None:
    """Answers into store.duckdb now if nothing has to wait for it, else in the background."""
    try:
        mover.try_now(store)
    except LiveStoreError:
        raise
    except Exception:  # noqa: BLE001  (store.duckdb unhappy: the answer is safe in the live store)
        log.exception("moving answers into store.duckdb failed; retried in the background")
        mover.kick(store)


def annotation_progress(store: Store, annotator_id: str) -> dict:
    """Responses this worker ever submitted (store.duckdb's and those not yet moved into it)."""
    view = liveview.current(store)
    extra = sum(1 for _, who, _ in liveview.arrivals(store, view) if who == annotator_id)
    return {"submitted": int(view.by_annotator.get(annotator_id, 0)) + extra}


# ------------------------------------------------------------ the form across reloads, skips

def _utc(ts: float) -> datetime:
    return datetime.fromtimestamp(ts, timezone.utc).replace(tzinfo=None)


def save_draft(store: Store, principal: Principal, assignment: Assignment,
               answers: Mapping[str, str | None], text: str | None) -> bool:
    """Keep the form as filled so far (one open form per worker): a reload shows it again.

    Only the schema's labels are kept, and the text is cut to the form's limit, so a draft
    never holds what the form itself could not have held. A form already submitted (or an
    object this worker already rated) is not saved, and False is returned: a stale second tab
    still showing it would otherwise replace the worker's one draft row, the form another tab
    moved on to, and that tab would reload empty.
    """
    cls = get_class(assignment.class_name)
    kept = {a.name: answers[a.name] for a in cls.attributes if answers.get(a.name) in a.labels}
    who, oid = principal.annotator_id, assignment.object_id
    if oid in liveview.current(store, refresh=False).done.get(who, ()):
        return False   # rated before the live store (an import, an older app): store.duckdb's
    with live_store(store.root).write() as con:   # SQLite only: no store-wide lock (issue 38)
        if con.execute("SELECT 1 FROM responses WHERE response_id = ? OR (annotator_id = ? AND "
                       "object_id = ?) LIMIT 1", [assignment.token, who, oid]).fetchall():
            return False
        con.execute("INSERT OR REPLACE INTO drafts VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    [who, oid, assignment.token, assignment.class_name,
                     float(assignment.shown_at), json.dumps(kept), str(text or "")[:MAX_CHARS],
                     time.time()])
    return True


def open_draft(store: Store, annotator_id: str) -> tuple[Assignment, dict[str, str], str] | None:
    """The worker's open form (assignment, answers, text) if it can still be submitted: its
    object still accepted and of its class, neither submitted nor skipped meanwhile."""
    with live_store(store.root).read() as con:
        row = con.execute(
            "SELECT d.object_id, d.class, d.token, d.shown_at, d.answers, d.text FROM drafts d "
            "WHERE d.annotator_id = ? AND d.token NOT IN (SELECT response_id FROM responses) "
            "AND d.object_id NOT IN (SELECT object_id FROM skips WHERE annotator_id = ?)",
            [annotator_id, annotator_id]).fetchone()
    if row is None or not TOKEN_RE.match(row[2]):
        return None
    view = liveview.current(store)
    obj = view.objects.get(row[0])
    if obj is None or obj[1] != "accepted" or obj[0] != row[1] \
            or row[0] in view.skipped.get(annotator_id, ()):
        return None
    return Assignment(row[0], row[1], row[2], float(row[3])), json.loads(row[4]), row[5]


def new_assignment(store: Store, principal: Principal) -> Assignment | None:
    """The next object, recorded at once as the worker's open form (so a reload keeps it)."""
    a = next_object(store, principal.annotator_id)
    if a is not None:
        save_draft(store, principal, a, {}, "")
    return a


SKIP_KINDS = ("skip", "broken")
BROKEN_CHECK = "reported_broken"


def skip_object(store: Store, principal: Principal | None, assignment: Assignment | None,
                kind: str = "skip", note: str = "") -> None:
    """Leave this object out of the worker's queue; `broken` also flags it for curators.

    A broken report is a `curation_checks` row (`reported_broken`, flagged, its score the number
    of workers who reported it), so the object appears in Curate's flagged list until a curator
    decides. The object is not withdrawn by one report: a curator decides.
    """
    if principal is None:
        raise PermissionError("sign in with your worker id first")
    if kind not in SKIP_KINDS:
        raise ValueError(f"kind must be one of {SKIP_KINDS}, got {kind!r}")
    if assignment is None or not TOKEN_RE.match(str(assignment.token)):
        raise ValueError("this form is no longer valid; reload the page")
    note = clean_description(note)[:200]
    who, oid = principal.annotator_id, assignment.object_id
    view = liveview.current(store)
    if who in view.bans:
        raise PermissionError(f"worker {who} can no longer submit work")
    if oid not in view.objects:
        raise KeyError(f"unknown object {oid!r}")
    with live_store(store.root).write() as con:   # moved into annotation_skips (and, for a
        con.execute(                               # broken report, curation_checks) by the mover
            "INSERT INTO skips (annotator_id, object_id, kind, note, skipped_at) VALUES "
            "(?, ?, ?, ?, ?) ON CONFLICT (annotator_id, object_id) DO UPDATE SET kind = "
            "excluded.kind, note = excluded.note, skipped_at = excluded.skipped_at, rev = rev + 1",
            [who, oid, kind, note, time.time()])
        con.execute("DELETE FROM drafts WHERE annotator_id = ?", [who])
    _move_soon(store)


def session_progress(store: Store, annotator_id: str, since) -> int:
    """Responses this worker submitted since `since` (their session's start, UTC)."""
    ts = since.replace(tzinfo=timezone.utc).timestamp() if isinstance(since, datetime) \
        else float(since)
    with live_store(store.root).read() as con:
        return int(con.execute("SELECT count(*) FROM responses WHERE annotator_id = ? AND "
                               "submitted_at >= ?", [annotator_id, ts]).fetchone()[0])


def _labels(class_name: str, values: Mapping[str, int]) -> dict[str, str]:
    cls = get_class(class_name)
    return {a.name: a.labels[values[a.name] - 1] for a in cls.attributes if a.name in values}


def last_response(store: Store, annotator_id: str) -> dict | None:
    """The worker's latest app response (object, class, answers as labels, text), or None.

    From the live store; a worker with none there (their answers predate it) is looked up in
    store.duckdb if that needs no wait (else None: no "change your last answer" for now)."""
    with live_store(store.root).read() as con:
        row = con.execute("SELECT response_id, object_id, class, text, ratings FROM responses "
                          "WHERE annotator_id = ? ORDER BY submitted_at DESC, response_id DESC "
                          "LIMIT 1", [annotator_id]).fetchone()
    if row is not None:
        return {"response_id": row[0], "object_id": row[1], "class_name": row[2],
                "answers": _labels(row[2], json.loads(row[4])), "text": row[3], "live": True}
    try:
        with without_waiting(store) as con:
            row = con.execute("SELECT s.response_id, s.object_id, o.class, s.text FROM sentences "
                              "s JOIN objects o USING (object_id) WHERE s.annotator_id = ? AND "
                              "s.batch = 'app' ORDER BY s.submitted_at DESC, s.response_id LIMIT "
                              "1", [annotator_id]).fetchone()
            if row is None:
                return None
            values = dict(con.execute("SELECT attribute, value FROM ratings WHERE response_id = "
                                      "?", [row[0]]).fetchall())
    except StoreBusy:
        return None
    return {"response_id": row[0], "object_id": row[1], "class_name": row[2],
            "answers": _labels(row[2], values), "text": row[3], "live": False}


def edit_last_response(store: Store, principal: Principal | None, response_id: str,
                       answers: Mapping[str, str | None], text: str | None) -> SubmitResult:
    """Change the worker's latest response (ratings and sentence) in one transaction.

    Only the latest, only one's own, only while not banned; the same validation as a new
    response. Snapshots already made keep the old answer (they are frozen copies). A live
    response's edit raises its ``rev``, so the mover replaces what store.duckdb holds of it.
    """
    if principal is None:
        return SubmitResult(False, errors={"form": "sign in with your worker id first"})
    who = principal.annotator_id
    last = last_response(store, who)
    if last is None or last["response_id"] != response_id:
        return SubmitResult(False, errors={"form": "only your latest answer can be changed"})
    values, desc, errors = validate_annotation(last["class_name"], answers, text)
    if errors:
        return SubmitResult(False, errors=errors)
    if who in liveview.current(store).bans:
        return SubmitResult(False, errors={"form": f"worker {who} can no longer submit work"})
    if last["live"]:
        with live_store(store.root).write() as con:
            con.execute("UPDATE responses SET text = ?, ratings = ?, rev = rev + 1 WHERE "
                        "response_id = ? AND annotator_id = ?",
                        [desc, json.dumps(values), response_id, who])
        _move_soon(store)
        return SubmitResult(True, response_id=response_id)
    with store.write() as con:   # an answer from before the live store: store.duckdb's own
        if accounts.is_banned(con, who):
            return SubmitResult(False, errors={"form": f"worker {who} can no longer submit work"})
        con.execute("UPDATE sentences SET text = ? WHERE response_id = ? AND annotator_id = ?",
                    [desc, response_id, who])
        con.executemany("UPDATE ratings SET value = ? WHERE response_id = ? AND attribute = ?",
                        [[v, response_id, attr] for attr, v in values.items()])
    return SubmitResult(True, response_id=response_id)


# ----------------------------------------------------------------- per-class instructions

CLASS_GUIDES = {
    "couch": ("Judge the couch as furniture: its seat, back and arms. *Straight* is one straight "
              "run of seats; *bent* is an L or a curve. *Plush* has thick, soft cushions; "
              "*under-stuffed* is thin or hard. *Ornate* has carving, tufting or decoration.",
              "e.g. a long, low couch with thin square arms and three seat cushions on short legs"),
    "car": ("Judge the car's body as you would on a street. *Long* is a limousine or a long "
            "wagon; *short* a small city car. *Boxy* has flat sides and square corners; *curvy* "
            "flowing lines. *Emergency* means police, ambulance or fire. *Luxury* is a high-end "
            "make or shape; *economy* a plain, cheap one.",
            "e.g. a low two-door sports car with a long hood, a sloping roof and big wheels"),
    "airplane": ("Judge the aircraft's shape. *Rounded* has smooth curved surfaces; *angular* flat "
                 "faces and sharp edges (like a stealth jet). *Military* includes fighters, bombers "
                 "and transports in grey. Count *engines* you can see; *seats* means crew and "
                 "passengers it looks built for.",
                 "e.g. a twin-engine propeller plane with straight high wings and a tall tail fin"),
}


def class_guide(class_name: str) -> tuple[str, str]:
    """(instructions, description placeholder) for the class's form; the generic text else."""
    get_class(class_name)
    return CLASS_GUIDES.get(class_name, (DESCRIPTION_GUIDE, f"e.g. a {class_name} with ..."))


def pole_examples(store: Store, class_name: str) -> dict[str, tuple[str | None, str | None]]:
    """Per attribute, the accepted object rated lowest and the one rated highest on average
    (at least 3 ratings, banned workers left out): real examples of each scale's two ends.

    Never a gold object: an example shows the crowd's answer, so a gold object among them would
    hand every worker its known answer and mark it as one they will meet."""
    get_class(class_name)
    rows = store.df(
        "WITH m AS (SELECT r.attribute, r.object_id, avg(r.value) AS v FROM ratings r JOIN objects "
        "o USING (object_id) JOIN renders x ON x.object_id = o.object_id AND x.kind = 'shaded' "
        "AND x.mesh_checksum = o.mesh_checksum WHERE o.class = ? AND o.status = 'accepted' AND "
        "r.annotator_id NOT IN (SELECT annotator_id FROM bans) AND o.object_id NOT IN (SELECT "
        "object_id FROM gold_items) GROUP BY ALL HAVING count(*) >= 3) "
        "SELECT attribute, arg_min(object_id, v) AS low, arg_max(object_id, v) AS high FROM m "
        "GROUP BY attribute", [class_name])
    got = {r.attribute: (r.low, r.high) for r in rows.itertuples()}
    return {a.name: got.get(a.name, (None, None)) for a in get_class(class_name).attributes}
