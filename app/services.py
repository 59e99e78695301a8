"""Everything the app does, as plain functions: the pages only lay out widgets and call these.

Every rule the app enforces lives here (who may do what, what a valid submission is, which
object comes next, what a ban excludes), so the tests check each without a browser. Nothing here
imports Streamlit.

Concurrency: Streamlit serves every session from a thread of one process; `app.appstore.AppStore`
serialises their store access and shares one briefly held connection (see there); across
processes (a snapshot or an import from the command line) the store's wait-and-retry on the
file lock applies. Each submission is one transaction keyed by a token issued when its form was
shown, so a double submit stores one response.
"""
from __future__ import annotations

import re
import secrets
import time
from collections.abc import Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from app.appstore import AppStore
from dataset.core import accounts
from dataset.core.accounts import Principal, SignInError, require_curator
from dataset.core.schema import get_class
from dataset.core.store import Store

# ------------------------------------------------------------------------------------- store

def open_store(root: str | Path | None = None) -> AppStore:
    store = AppStore(root)
    store.ensure_schema()
    return store


def new_token(prefix: str) -> str:
    """An unguessable id for one form instance; it becomes the stored row's key."""
    return f"{prefix}-{secrets.token_hex(12)}"


TOKEN_RE = re.compile(r"^(app|trial)-[0-9a-f]{24}$")

# ----------------------------------------------------------------------------------- sign-in


def sign_in_annotator(store: Store, worker_id: str) -> Principal:
    return accounts.sign_in_annotator(store, worker_id)


def sign_in_curator(store: Store, name: str, password: str) -> Principal:
    return accounts.sign_in_curator(store, name, password)


def check_curator(store: Store, principal: Principal | None) -> None:
    """PermissionError unless `principal` is a curator now (pages call it before anything)."""
    with store.read() as con:
        require_curator(con, principal)


# ---------------------------------------------------------------------------------- annotate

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


# ------------------------------------------------------------------------------ images, mesh


def turntable(store: Store, object_id: str) -> np.ndarray | None:
    """The shaded turntable (K, H, W) uint8 of the object's current mesh, or None."""
    with store.read() as con:
        row = con.execute("SELECT r.blob FROM renders r JOIN objects o USING (object_id) "
                          "WHERE r.object_id = ? AND r.kind = 'shaded' "
                          "AND r.mesh_checksum = o.mesh_checksum", [object_id]).fetchall()
    if not row:
        return None
    return _turntable_blob(store, row[0][0])


def _turntable_blob(store: Store, digest: str) -> np.ndarray:
    from dataset.core.codec import load_npz
    return load_npz(store.get_blob(digest, verify=True))["images"]


def gif_bytes(images: np.ndarray, ms_per_frame: int = 180, width: int | None = None) -> bytes:
    """An endlessly looping GIF of the turntable: the 360° view without any plugin."""
    import io

    from PIL import Image
    frames = [Image.fromarray(np.asarray(im, dtype=np.uint8)) for im in images]
    if width:
        frames = [f.resize((width, round(f.height * width / f.width))) for f in frames]
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], loop=0,
                   duration=ms_per_frame)
    return buf.getvalue()


MAX_VIEW_FACES = 5000


@lru_cache(maxsize=64)
def _decimated(store: Store, checksum: str, max_faces: int) -> tuple[np.ndarray, np.ndarray]:
    from dataset.core.codec import unpack_mesh
    with store.read() as con:
        row = con.execute("SELECT blob FROM meshes WHERE checksum = ?", [checksum]).fetchall()
    if not row:
        raise KeyError(f"mesh {checksum} is not in the store")
    v, f = unpack_mesh(store.get_blob(row[0][0], verify=True))
    return decimate(v, f, max_faces)


def decimate(vertices: np.ndarray, faces: np.ndarray,
             max_faces: int = MAX_VIEW_FACES) -> tuple[np.ndarray, np.ndarray]:
    """At most `max_faces` triangles for the browser, by Open3D's vertex clustering.

    Clustering rather than edge collapse because ShapeNet meshes are triangle soups: clustering
    merges nearby vertices whether or not the pieces are connected. The cell size grows until
    the face budget is met.
    """
    v, f = np.asarray(vertices, float), np.asarray(faces, np.int64)
    if len(f) <= max_faces:
        return v, f
    import open3d as o3d
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    extent = float(np.ptp(v, axis=0).max()) or 1.0
    cell = extent / 64
    while True:
        out = mesh.simplify_vertex_clustering(voxel_size=cell)
        if len(out.triangles) <= max_faces:
            return np.asarray(out.vertices), np.asarray(out.triangles, np.int64)
        cell *= 1.4


def view_mesh(store: Store, object_id: str,
              max_faces: int = MAX_VIEW_FACES) -> tuple[np.ndarray, np.ndarray] | None:
    """The object's stored mesh decimated for an interactive view, or None without a mesh."""
    with store.read() as con:
        row = con.execute("SELECT mesh_checksum FROM objects WHERE object_id = ?",
                          [object_id]).fetchall()
    if not row or row[0][0] is None:
        return None
    return _decimated(store, row[0][0], max_faces)


def mesh_figure(vertices: np.ndarray, faces: np.ndarray, height: int = 360):
    """A plotly Mesh3d the person can turn with the mouse (canonical frame: +Z up, front +X)."""
    import plotly.graph_objects as go
    x, y, z = vertices.T
    i, j, k = faces.T
    fig = go.Figure(go.Mesh3d(x=x, y=y, z=z, i=i, j=j, k=k, color="#9aa7b8", flatshading=True,
                              lighting={"ambient": 0.45, "diffuse": 0.8, "specular": 0.1},
                              lightposition={"x": 2, "y": 1, "z": 3}, hoverinfo="skip"))
    fig.update_layout(height=height, margin=dict(l=0, r=0, t=0, b=0),
                      scene=dict(aspectmode="data", xaxis_visible=False, yaxis_visible=False,
                                 zaxis_visible=False,
                                 camera=dict(eye=dict(x=1.9, y=1.1, z=0.8), up=dict(x=0, y=0, z=1))))
    return fig


# ----------------------------------------------------------------------------------- curate

FLAG_FILTERS = ("any", "flagged", "not flagged")
STATUSES = ("pending", "accepted", "rejected")


def check_names(store: Store) -> list[str]:
    with store.read() as con:
        return [r[0] for r in con.execute(
            "SELECT DISTINCT check_name FROM curation_checks ORDER BY 1").fetchall()]


def curation_queue(store: Store, classes: Sequence[str] = (), statuses: Sequence[str] = (),
                   check: str | None = None, flag: str = "any", min_score: float | None = None,
                   max_score: float | None = None) -> pd.DataFrame:
    """Objects matching the curator's filter, with their flagged checks and status.

    `flag` applies to `check` when one is given, else to any check; the score bounds apply to
    `check`'s score (they need a check).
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
            sub += f" AND k.flagged = {'true' if flag == 'flagged' else 'false'}"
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
                     f"AND k.flagged)")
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


# ------------------------------------------------------------------------------------- audit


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


# --------------------------------------------------------------------------- human baseline

BASELINE_SPLITS = ("test", "dev", "train", "all")


@dataclass
class Trial:
    """One retrieval trial shown to one participant; the target stays on the server."""
    token: str
    snapshot: str
    split: str
    seed: int
    class_name: str
    response_id: str
    text: str
    candidates: list[str]
    target_index: int
    shown_at: float


@dataclass
class TrialResult:
    stored: bool
    duplicate: bool = False
    correct: bool | None = None
    error: str | None = None


@lru_cache(maxsize=8)
def _snapshot(store_root: str, version: str):
    """A verified snapshot, loaded once per process (snapshots never change)."""
    from dataset import snapshot
    return snapshot.load(version, Store(store_root))


def load_snapshot(store: Store, version: str):
    return _snapshot(str(store.root), version)


def baseline_trials(store: Store, version: str, class_name: str, split: str = "test",
                    seed: int = 0) -> pd.DataFrame:
    """The protocol's trials for one class of a snapshot: the models' trials on the same split.

    Descriptions and distractors come from `split` (the paper's is `test`; `all` pools every
    split, for stores too small to have three test objects of a class).
    """
    from evaluation.protocol import sample_trials
    if split not in BASELINE_SPLITS:
        raise ValueError(f"split must be one of {BASELINE_SPLITS}, got {split!r}")
    get_class(class_name)
    snap = load_snapshot(store, version)
    objects = snap.table("objects")[["object_id", "class"]]
    objects = objects[objects["class"] == class_name]
    if split != "all":
        splits = snap.table("splits")
        objects = objects[objects["object_id"].isin(splits.loc[splits["split"] == split,
                                                                "object_id"])]
    desc = snap.table("sentences").merge(objects, on="object_id")
    if objects["object_id"].nunique() < 3:
        raise ValueError(f"snapshot {version} has {objects['object_id'].nunique()} {class_name} "
                         f"objects in split {split!r}; a trial needs 3")
    return sample_trials(desc[["response_id", "object_id", "class", "annotator_id", "text"]],
                         objects, seed=seed)


def next_trial(store: Store, principal: Principal | None, version: str, class_name: str,
               split: str = "test", seed: int = 0) -> Trial | None:
    """A description this participant neither wrote nor answered yet, or None when done."""
    if principal is None:
        raise PermissionError("sign in first")
    trials = baseline_trials(store, version, class_name, split, seed)
    who = principal.annotator_id
    answered = set(store.df("SELECT response_id FROM human_trials WHERE participant_id = ? AND "
                            "snapshot = ?", [who, version])["response_id"])
    todo = trials[(trials["annotator_id"] != who) & ~trials["response_id"].isin(answered)]
    if todo.empty:
        return None
    import hashlib
    order = todo["response_id"].map(lambda r: hashlib.sha256(f"{who}\x1f{r}".encode()).hexdigest())
    t = todo.loc[order.sort_values().index[0]]
    return Trial(new_token("trial"), version, split, seed, class_name, t["response_id"],
                 t["text"], list(t["candidates"]), int(t["target_index"]), time.time())


def candidate_turntables(store: Store, trial: Trial) -> list[np.ndarray | None]:
    """The three candidates' turntables, read from the snapshot's verified render blobs."""
    from dataset.core.codec import load_npz
    snap = load_snapshot(store, trial.snapshot)
    r = snap.table("renders")
    r = r[r["kind"] == "shaded"].set_index("object_id")["blob"]
    return [load_npz(snap.blob(r[o]))["images"] if o in r.index else None
            for o in trial.candidates]


def submit_trial(store: Store, principal: Principal | None, trial: Trial | None,
                 chosen_index: int | None, now: float | None = None) -> TrialResult:
    """Store one answer; the trial's token makes a double submit store one row."""
    if principal is None:
        return TrialResult(False, error="sign in first")
    if trial is None or not TOKEN_RE.match(str(trial.token)) or not trial.token.startswith("trial-"):
        return TrialResult(False, error="this trial is no longer valid; reload the page")
    if chosen_index is None or not isinstance(chosen_index, (int, np.integer)) \
            or not 0 <= int(chosen_index) < len(trial.candidates):
        return TrialResult(False, error=f"pick one of the {len(trial.candidates)} objects")
    chosen = int(chosen_index)
    now = time.time() if now is None else now
    shown = datetime.fromtimestamp(trial.shown_at, timezone.utc).replace(tzinfo=None)
    answered = datetime.fromtimestamp(now, timezone.utc).replace(tzinfo=None)
    correct = chosen == trial.target_index
    who = principal.annotator_id
    with store.write() as con:
        if con.execute("SELECT 1 FROM human_trials WHERE trial_id = ?", [trial.token]).fetchall():
            return TrialResult(False, duplicate=True)
        if con.execute("SELECT 1 FROM human_trials WHERE participant_id = ? AND snapshot = ? AND "
                       "response_id = ?", [who, trial.snapshot, trial.response_id]).fetchall():
            return TrialResult(False, error="you have already answered this description")
        con.execute("INSERT INTO human_trials VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    [trial.token, who, trial.snapshot, trial.split, trial.seed, trial.class_name,
                     trial.response_id, list(trial.candidates), trial.target_index,
                     trial.candidates[trial.target_index], chosen, trial.candidates[chosen],
                     correct, shown, answered])
    return TrialResult(True, correct=correct)


def baseline_table(store: Store, version: str | None = None, split: str | None = None) -> pd.DataFrame:
    """Human accuracy ± s.e. per class beside the best model's top-1 (Table II's layout)."""
    from evaluation.human import accuracy_by_class, side_by_side
    where, params = [], []
    if version:
        where.append("snapshot = ?")
        params.append(version)
    if split:
        where.append("split = ?")
        params.append(split)
    trials = store.df("SELECT class, correct FROM human_trials "
                      + ("WHERE " + " AND ".join(where) if where else ""), params)
    return side_by_side(accuracy_by_class(trials), results_table(store, "metrics"),
                        results_table(store, "runs"))


# ----------------------------------------------------------------------------------- results


def results_table(store: Store, name: str) -> pd.DataFrame | None:
    """`results.<name>` (Parquet under STORE/tables/results/<name>/), or None if unpublished."""
    from dataset.snapshot.sql import run_sql
    if not re.fullmatch(r"[a-z_][a-z0-9_]*", name):
        raise ValueError(f"invalid result table name {name!r}")
    folder = store.root / "tables" / "results" / name
    if not folder.is_dir() or not any(folder.glob("*.parquet")):
        return None
    with _released(store):
        return run_sql(store, f"SELECT * FROM results.{name}")


@contextmanager
def _released(store: Store):
    """Code that opens the store file itself runs without the app's lingering connection."""
    if isinstance(store, AppStore):
        with store.released():
            yield
    else:
        yield


HIDDEN_TABLES = ("curator_credentials",)


def run_query(store: Store, sql: str, max_rows: int = 1000) -> tuple[pd.DataFrame, int]:
    """The SQL box: `dataset.snapshot.sql.run_sql`'s guard (read-only, no files outside the store).

    The credentials table is refused on top of that: even salted hashes are not for display.
    Returns the first `max_rows` rows and the total row count.
    """
    import duckdb

    from dataset.snapshot.sql import WriteRefused, run_sql
    try:
        tables = {t.lower().rsplit(".", 1)[-1] for t in duckdb.get_table_names(sql)}
    except duckdb.Error:
        tables = set()  # run_sql reports the parse error itself
    if tables & set(HIDDEN_TABLES) or any(h in sql.lower() for h in HIDDEN_TABLES):
        raise WriteRefused("refused: curator credentials are not readable from the app")
    with _released(store):
        try:
            df = run_sql(store, sql)
        except duckdb.PermissionException as exc:  # DuckDB's sandbox: files outside the store
            raise WriteRefused(f"refused: this console reads only the store's tables ({exc})") \
                from None
    return df.head(max_rows), len(df)


def run_reports(store: Store) -> dict[str, Path]:
    """run_id → report.md for every run that published a report."""
    root = store.root / "reports" / "runs"
    if not root.is_dir():
        return {}
    return {p.parent.name: p for p in sorted(root.glob("*/report.md"))}


IMAGE_RE = re.compile(r"!\[([^\]]*)\]\(([^)\s]+)\)")


def report_parts(report: Path) -> list[tuple[str, str | Path]]:
    """The report as ("markdown", text) and ("image", path) parts, in order.

    Streamlit's Markdown cannot load a relative image, so each `![..](x.png)` becomes an image
    part; only files inside the report's own folder are shown (no `../` escapes).
    """
    text = report.read_text(encoding="utf-8", errors="replace")
    base = report.parent.resolve()
    parts: list[tuple[str, str | Path]] = []
    pos = 0
    for m in IMAGE_RE.finditer(text):
        parts.append(("markdown", text[pos:m.start()]))
        target = (base / m.group(2)).resolve()
        if target.is_relative_to(base) and target.is_file() and \
                target.suffix.lower() in (".png", ".jpg", ".jpeg", ".gif", ".svg"):
            parts.append(("image", target))
        else:
            parts.append(("markdown", f"*(image {m.group(2)!r} not available)*"))
        pos = m.end()
    parts.append(("markdown", text[pos:]))
    return [(k, v) for k, v in parts if k == "image" or str(v).strip()]


# ------------------------------------------------------------------------------------ ground

NO_RUN = "no trained run yet: train one with `python -m training.run` and publish its results"


def grounding_runs(store: Store) -> pd.DataFrame | None:
    """Published runs (results.runs), or None when there are none."""
    runs = results_table(store, "runs")
    if runs is None or runs.empty:
        return None
    return runs.sort_values("started", ascending=False) if "started" in runs else runs


def load_grounder(store: Store, run_id: str, class_name: str):
    """`evaluation.ground.Grounder` for a run and class; LookupError(NO_RUN) if unavailable."""
    try:
        from evaluation.ground import Grounder
    except ImportError as exc:
        raise LookupError(f"{NO_RUN} (the grounding query API is not installed: {exc})") from None
    return Grounder.load(store, run_id, class_name)


def run_classes(store: Store, run_id: str) -> list[str]:
    """Classes a run published metrics for, else every schema class."""
    from dataset.core.schema import class_names
    metrics = results_table(store, "metrics")
    if metrics is not None and not metrics.empty:
        have = sorted(metrics.loc[metrics["run_id"] == run_id, "class"].dropna().unique())
        if have:
            return have
    return class_names()


@lru_cache(maxsize=8)
def _grounder(store: Store, run_id: str, class_name: str):
    return load_grounder(store, run_id, class_name)


def cached_grounder(store: Store, run_id: str, class_name: str):
    """One loaded model per (store, run, class) per process: loading costs seconds."""
    with _released(store):
        return _grounder(store, run_id, class_name)


def split_objects(store: Store, version: str, class_name: str, split: str = "test") -> list[str]:
    """A snapshot's objects of one class in one split (the Ground page offers the test split)."""
    snap = load_snapshot(store, version)
    objs = snap.table("objects")
    splits = snap.table("splits")
    inside = set(splits.loc[splits["split"] == split, "object_id"])
    return sorted(o for o in objs.loc[objs["class"] == class_name, "object_id"] if o in inside)


def object_depth(store: Store, version: str, object_id: str, view: int = 0) -> np.ndarray:
    d = load_snapshot(store, version).depth_views(object_id)["depth"]
    return d[int(view) % len(d)]


def read_depth_upload(name: str, data: bytes) -> np.ndarray:
    """A depth image from an uploaded .npy (H, W) float array: background 0, finite, >= 0."""
    import io
    if not name.lower().endswith(".npy"):
        raise ValueError(f"{name}: upload a .npy file holding one (H, W) depth array")
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # numpy raises several types for bad bytes
        raise ValueError(f"{name}: not a .npy array ({type(exc).__name__}: {exc})") from None
    if arr.ndim == 3 and 1 in (arr.shape[0], arr.shape[-1]):
        arr = arr.squeeze()
    if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: expected a numeric (H, W) depth array, got {arr.dtype} "
                         f"{arr.shape}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise ValueError(f"{name}: depth must be finite and non-negative (background 0)")
    return arr


def depth_preview(depth: np.ndarray) -> np.ndarray:
    """A depth image as uint8 for display: near is bright, background black."""
    d = np.asarray(depth, float)
    fg = d > 0
    out = np.zeros(d.shape, np.uint8)
    if fg.any():
        lo, hi = d[fg].min(), d[fg].max()
        out[fg] = np.round(255 - 200 * (d[fg] - lo) / max(hi - lo, 1e-9)).astype(np.uint8)
    return out


__all__ = ["AppStore", "Principal", "SignInError", "open_store"]
