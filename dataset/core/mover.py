"""The mover: answers from the live store (`dataset.core.live`) into store.duckdb, in batches.

One writer at a time (an exclusive ``flock`` on ``STORE/live-mover.lock``), so two movers never
interleave. Each batch is:

1. read the rows whose ``moved_rev`` is behind their ``rev`` (oldest first);
2. in ONE store.duckdb transaction: delete whatever those response ids already hold in
   ``sentences``, ``ratings`` and ``response_times`` and insert them afresh (skips: insert or
   replace; a broken report also recounts its ``curation_checks`` row);
3. mark them moved in the live store (``moved_rev = rev`` as read, so an edit made meanwhile is
   moved by the next batch).

A crash before 2 commits leaves store.duckdb unchanged; a crash between 2 and 3 leaves rows
marked unmoved that store.duckdb already holds, and the next batch replaces them with the same
rows: nothing is lost and nothing is duplicated, whenever the process dies.

Who runs it: ``python -m dataset move-live``; ``snapshot create`` first (under the store's
writer lock, so a snapshot holds every answer submitted before it started); and the app after
each write, without waiting (`move` with ``wait=False`` gives up at once when the store is busy,
and `kick` retries in a background thread until the live store is drained).
"""
from __future__ import annotations

import fcntl
import json
import os
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

from dataset.core.live import LiveStoreError, StoreBusy, live_store, without_waiting

LOCK_FILE = "live-mover.lock"
BATCH = 500
APP_MOVER_ENV = "GBEO_APP_MOVER"   # "off": the app leaves moving to `move-live` (cron, tests)
FAULT_ENV = "GBEO_MOVER_FAULT"   # tests: "in-duckdb:SECONDS" or "between:SECONDS" sleeps there
BROKEN_CHECK = "reported_broken"


@dataclass
class MoveResult:
    responses: int = 0
    skips: int = 0
    batches: int = 0
    busy: bool = False      # gave up because the store (or another mover) was busy

    def __str__(self) -> str:
        more = " (store busy: the rest is moved later)" if self.busy else ""
        return f"moved {self.responses} responses and {self.skips} skips in {self.batches} " \
               f"batches{more}"


def _utc(ts: float) -> datetime:
    return datetime.fromtimestamp(ts, timezone.utc).replace(tzinfo=None)


@contextmanager
def _mover_lock(root: Path, wait: bool) -> Iterator[bool]:
    """Whether this process is now the one mover (False only when not waiting and taken)."""
    path = Path(root) / LOCK_FILE
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o600)
    except OSError as exc:
        raise LiveStoreError(path, f"cannot be opened as the mover's lock file "
                             f"({exc.strerror}: a link or not a plain file?)",
                             "remove it; it holds nothing and is made again") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            yield False
            return
        yield True
    finally:
        os.close(fd)   # releases the lock


def _fault(where: str) -> None:
    """Tests: sleep at ``where`` (``$GBEO_MOVER_FAULT=where:SECONDS``), having touched the file
    ``$GBEO_MOVER_FAULT_MARK`` names, so a test can kill the mover there."""
    spec = os.environ.get(FAULT_ENV, "")
    if spec.startswith(where + ":"):
        mark = os.environ.get(FAULT_ENV + "_MARK")
        if mark:
            Path(mark).touch()
        time.sleep(float(spec.split(":", 1)[1]))


def _move_batch(store, con, responses: list, skips: list) -> None:
    """Step 2 of a batch on an open store.duckdb transaction ``con``."""
    import pandas as pd
    who = sorted({r[1] for r in responses} | {s[1] for s in skips})
    for w in who:
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role, note) VALUES "
                    "(?, 'annotator', 'signed in with a worker id')", [w])
    if responses:
        ids = pd.DataFrame({"response_id": [r[0] for r in responses]})
        con.register("moving_ids", ids)
        for table in ("ratings", "sentences", "response_times"):
            con.execute(f"DELETE FROM {table} WHERE response_id IN "
                        f"(SELECT response_id FROM moving_ids)")
        sentences = pd.DataFrame(
            [(r[0], r[2], r[1], r[4], _utc(r[7]), "app") for r in responses],
            columns=["response_id", "object_id", "annotator_id", "text", "submitted_at", "batch"])
        ratings = pd.DataFrame(
            [(r[0], r[2], r[1], attr, int(v), _utc(r[7]), "app") for r in responses
             for attr, v in json.loads(r[5]).items()],
            columns=["response_id", "object_id", "annotator_id", "attribute", "value",
                     "submitted_at", "batch"])
        times = pd.DataFrame(
            [(r[0], r[1], r[2], _utc(r[6]), _utc(r[7]), float(r[8])) for r in responses],
            columns=["response_id", "annotator_id", "object_id", "shown_at", "submitted_at",
                     "seconds"])
        for table, df in (("sentences", sentences), ("ratings", ratings),
                          ("response_times", times)):
            con.register("moving_rows", df)
            con.execute(f"INSERT INTO {table} BY NAME SELECT * FROM moving_rows")
            con.unregister("moving_rows")
        con.unregister("moving_ids")
    broken = set()
    for _, w, oid, kind, note, at, _rev in skips:
        con.execute("INSERT OR REPLACE INTO annotation_skips VALUES (?, ?, ?, ?, ?)",
                    [w, oid, kind, note, _utc(at)])
        if kind == "broken":
            broken.add(oid)
    for oid in sorted(broken):
        checksum = con.execute("SELECT mesh_checksum FROM objects WHERE object_id = ?",
                               [oid]).fetchone()
        n, notes = con.execute(
            "SELECT count(*), string_agg(DISTINCT note, '; ') FILTER (WHERE note <> '') FROM "
            "annotation_skips WHERE object_id = ? AND kind = 'broken' AND annotator_id NOT IN "
            "(SELECT annotator_id FROM bans)", [oid]).fetchone()
        reason = f"reported broken by {n} annotator{'s' if n != 1 else ''}" + \
            (f": {notes}" if notes else "")
        con.execute("INSERT OR REPLACE INTO curation_checks (object_id, mesh_checksum, "
                    "check_name, score, threshold, flagged, reason, computed_at) VALUES "
                    "(?, ?, ?, ?, 1, true, ?, ?)",
                    [oid, (checksum[0] if checksum else "") or "", BROKEN_CHECK, float(n),
                     reason[:500], _utc(time.time())])
    _fault("in-duckdb")


def move(store, batch: int = BATCH, wait: bool = True, max_batches: int | None = None
         ) -> MoveResult:
    """Move every live row pending when the call began into store.duckdb (see the module
    doc; rows arriving meanwhile wait for the next call, so a busy app cannot keep it going).

    ``wait=False``: give up at once (``busy``) when another mover runs or store.duckdb is held
    by another process, for callers that must not wait (the app). ``wait=True`` waits as every
    store writer does (the store's lock timeout).
    """
    if batch < 1:
        raise ValueError(f"batch must be at least 1, got {batch}")
    live = live_store(store.root)
    if not live.path.exists():
        return MoveResult()
    out = MoveResult()
    with _mover_lock(store.root, wait) as mine:
        if not mine:
            out.busy = True
            return out
        with live.read() as lc:   # the cut-off: what had arrived when this call began
            last_r = lc.execute("SELECT coalesce(max(seq), 0) FROM responses").fetchone()[0]
            last_s = lc.execute("SELECT coalesce(max(seq), 0) FROM skips").fetchone()[0]
        while max_batches is None or out.batches < max_batches:
            with live.read() as lc:
                responses = lc.execute(
                    "SELECT response_id, annotator_id, object_id, class, text, ratings, "
                    "shown_at, submitted_at, seconds, rev FROM responses WHERE moved_rev <> rev "
                    "AND seq <= ? ORDER BY seq LIMIT ?", [last_r, batch]).fetchall()
                skips = lc.execute(
                    "SELECT seq, annotator_id, object_id, kind, note, skipped_at, rev FROM skips "
                    "WHERE moved_rev <> rev AND seq <= ? ORDER BY seq LIMIT ?",
                    [last_s, batch]).fetchall()
            if not responses and not skips:
                break
            try:
                if wait:
                    ctx = store.write()
                else:
                    ctx = without_waiting(store, write=True)
                with ctx as con:
                    _move_batch(store, con, responses, skips)
            except StoreBusy:
                out.busy = True
                break
            _fault("between")
            with live.write() as lc:
                lc.executemany("UPDATE responses SET moved_rev = ? WHERE response_id = ? AND "
                               "rev = ?", [(r[9], r[0], r[9]) for r in responses])
                lc.executemany("UPDATE skips SET moved_rev = ? WHERE seq = ? AND rev = ?",
                               [(s[6], s[0], s[6]) for s in skips])
            out.responses += len(responses)
            out.skips += len(skips)
            out.batches += 1
    return out


# ------------------------------------------------------------------ in the app, off the request

_KICKED: dict[str, threading.Thread] = {}
_KICK_GUARD = threading.Lock()
RETRY_S = 0.2


def _drain(store) -> None:
    key = str(Path(store.root).resolve())
    try:
        while True:
            try:
                result = move(store, wait=False)
            except Exception:  # noqa: BLE001  (a broken live file: the request path reports it)
                return
            if not result.busy and live_store(store.root).pending() == (0, 0):
                return
            time.sleep(RETRY_S)
    finally:
        with _KICK_GUARD:
            if _KICKED.get(key) is threading.current_thread():
                del _KICKED[key]


def kick(store) -> None:
    """Move pending rows soon, in a background thread of this process (one per store); returns
    at once. The thread retries every `RETRY_S` while store.duckdb is busy and ends once the
    live store is drained."""
    if os.environ.get(APP_MOVER_ENV, "").strip().lower() == "off":
        return
    key = str(Path(store.root).resolve())
    with _KICK_GUARD:
        t = _KICKED.get(key)
        if t is not None and t.is_alive():
            return
        t = threading.Thread(target=_drain, args=(store,), daemon=True, name=f"live-mover {key}")
        _KICKED[key] = t
        t.start()


def settle(store, timeout: float = 30.0) -> bool:
    """Wait for this process's background mover of ``store`` to finish (before a process
    exits or a store folder is removed); whether it did within ``timeout`` seconds."""
    with _KICK_GUARD:
        t = _KICKED.get(str(Path(store.root).resolve()))
    if t is not None:
        t.join(timeout)
        return not t.is_alive()
    return True


def try_now(store) -> MoveResult:
    """Move what is pending now if nothing has to wait for it; else leave it to `kick`.
    Nothing with ``$GBEO_APP_MOVER=off`` (a deployment that runs ``move-live`` itself)."""
    if os.environ.get(APP_MOVER_ENV, "").strip().lower() == "off":
        return MoveResult()
    result = move(store, wait=False, max_batches=1)
    if result.busy or result.batches == 1:
        kick(store)
    return result
