"""What the Annotate page needs to know of store.duckdb, read without waiting for it (issue 38).

The queue, a submission's checks and a draft's checks need store.duckdb's answers to: which
objects are open (accepted, with a shaded turntable, gold or not), how many responses each has,
what each worker has done, who is banned. While a ``snapshot create`` or an import holds the
file, the app cannot read it at all (DuckDB: one read-write process excludes every other), so
this module keeps the last reading (`View`) and adds what the live store
(`dataset.core.live`) holds beyond it:

* the view is read again only when store.duckdb changed (its file and WAL's size and mtime, a
  ``stat`` each request) and only if that needs no wait (`dataset.core.live.without_waiting`);
  while the file is busy the previous reading stands, at most as old as the busy spell;
* the live overlay: responses that arrived after the view was read (``seq`` beyond the view's),
  plus those that were in the live store then but not yet in store.duckdb, so none is counted
  twice or missed, whenever the mover ran.

The first request of a process reads store.duckdb once, waiting if it must (there is nothing
to fall back on).
"""
from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from dataset.core.live import StoreBusy, live_store, without_waiting

CANDIDATES_SQL = """
SELECT o.object_id, o.class, o.object_id IN (SELECT object_id FROM gold_items) AS gold,
       r.blob AS shaded
FROM objects o
JOIN renders r ON r.object_id = o.object_id AND r.kind = 'shaded'
              AND r.mesh_checksum = o.mesh_checksum
WHERE o.status = 'accepted'
ORDER BY o.object_id
"""
DONE_SQL = """
SELECT annotator_id, object_id FROM sentences
UNION SELECT annotator_id, object_id FROM ratings
UNION SELECT annotator_id, object_id FROM annotation_skips
"""


@dataclass
class View:
    """One reading of store.duckdb (see the module doc)."""
    signature: tuple
    read_at: float                                   # time.time() of the reading
    candidates: pd.DataFrame                         # object_id, class, gold, shaded (blob)
    objects: dict[str, tuple[str, str, str]]         # object_id -> (class, status, checksum)
    counts: dict[str, int]                           # responses by object (banned left out)
    by_annotator: dict[str, int]                     # responses by annotator
    done: dict[str, set[str]]                        # objects each worker rated or skipped
    bans: set[str]
    gold: set[str]
    live_seq: int                                    # the live store's last seq at the reading
    pending: list[tuple[str, str, str]]              # (response, who, object) live, not in duckdb
    settled: set[str] | None = None                  # redundancy: settled objects (when asked)
    skipped: dict[str, set[str]] = field(default_factory=dict)
    shaded: dict[str, str] = field(default_factory=dict)     # object_id -> turntable blob
    mesh_blobs: dict[str, str] = field(default_factory=dict)  # object_id -> current mesh blob


_VIEWS: dict[str, View] = {}
_GUARD = threading.Lock()


def _signature(store) -> tuple:
    out = []
    for p in (store.db_path, Path(str(store.db_path) + ".wal")):
        try:
            s = os.stat(p)
            out.append((s.st_size, s.st_mtime_ns, s.st_ino))
        except FileNotFoundError:
            out.append(None)
    return tuple(out)


def _read(store, con, signature: tuple, redundancy: bool, target: int) -> View:
    live = live_store(store.root)
    with live.read() as lc:
        seq = lc.execute("SELECT coalesce(max(seq), 0) FROM responses").fetchone()[0]
        unmoved = lc.execute("SELECT response_id, annotator_id, object_id FROM responses WHERE "
                             "moved_rev = 0 AND seq <= ?", [seq]).fetchall()
    if unmoved:
        ids = pd.DataFrame({"response_id": [u[0] for u in unmoved]})
        con.register("live_unmoved", ids)
        there = {r[0] for r in con.execute("SELECT response_id FROM sentences WHERE response_id "
                                           "IN (SELECT response_id FROM live_unmoved)").fetchall()}
        con.unregister("live_unmoved")
    else:
        there = set()
    bans = {r[0] for r in con.execute("SELECT annotator_id FROM bans").fetchall()}
    cand = con.execute(CANDIDATES_SQL).df()
    objects = {r[0]: (r[1], r[2], r[3] or "") for r in con.execute(
        "SELECT object_id, class, status, mesh_checksum FROM objects").fetchall()}
    counts = dict(con.execute("SELECT object_id, count(*) FROM sentences WHERE annotator_id NOT "
                              "IN (SELECT annotator_id FROM bans) GROUP BY 1").fetchall())
    by_annotator = dict(con.execute("SELECT annotator_id, count(*) FROM sentences GROUP BY 1")
                        .fetchall())
    done: dict[str, set[str]] = {}
    for who, oid in con.execute(DONE_SQL).fetchall():
        done.setdefault(who, set()).add(oid)
    skipped: dict[str, set[str]] = {}
    for who, oid in con.execute("SELECT annotator_id, object_id FROM annotation_skips").fetchall():
        skipped.setdefault(who, set()).add(oid)
    # what the page shows of an object (its turntable, its mesh), so that drawing the next
    # object reads no table of store.duckdb either: blobs are files, read without its lock
    shaded = dict(zip(cand["object_id"], cand["shaded"]))
    mesh_blobs = dict(con.execute("SELECT o.object_id, m.blob FROM objects o JOIN meshes m ON "
                                  "m.checksum = o.mesh_checksum").fetchall())
    settled = None
    if redundancy:
        from app.services.queueing import settled_objects
        open_ = [o for o, n in counts.items() if 0 < n]
        settled = set(settled_objects(con, open_)) if open_ else set()
    return View(signature, time.time(), cand, objects, counts, by_annotator, done, bans,
                set(cand.loc[cand["gold"], "object_id"]), int(seq),
                [u for u in unmoved if u[0] not in there], settled, skipped, shaded, mesh_blobs)


def current(store, redundancy: bool = False, refresh: bool = True, target: int = 10) -> View:
    """The latest `View` of ``store``: read again when store.duckdb changed and that needs no
    wait (``refresh``); else the previous one; read once, waiting, when there is none yet."""
    key = str(Path(store.root).resolve())
    with _GUARD:
        view = _VIEWS.get(key)
    if view is not None and (redundancy and view.settled is None):
        refresh = True
    if view is not None and not refresh:
        return view
    sig = _signature(store)
    if view is not None and view.signature == sig and not (redundancy and view.settled is None):
        return view
    try:
        with without_waiting(store) as con:
            new = _read(store, con, sig, redundancy, target)
    except StoreBusy:
        if view is not None:
            return view
        with store.read() as con:
            new = _read(store, con, sig, redundancy, target)
    with _GUARD:
        old = _VIEWS.get(key)
        if old is None or old.read_at <= new.read_at:
            _VIEWS[key] = new
    return new


def forget(store) -> None:
    """Drop the kept view (tests; a store replaced on disk)."""
    with _GUARD:
        _VIEWS.pop(str(Path(store.root).resolve()), None)


def arrivals(store, view: View) -> list[tuple[str, str, str]]:
    """(response, who, object) of the live responses ``view`` does not count yet."""
    with live_store(store.root).read() as lc:
        rows = lc.execute("SELECT response_id, annotator_id, object_id FROM responses WHERE "
                          "seq > ?", [view.live_seq]).fetchall()
    return list(view.pending) + rows


def live_done(store, annotator_id: str) -> tuple[set[str], set[str]]:
    """(objects rated, objects skipped) by one worker in the live store."""
    with live_store(store.root).read() as lc:
        rated = {r[0] for r in lc.execute("SELECT object_id FROM responses WHERE annotator_id = ?",
                                          [annotator_id])}
        skipped = {r[0] for r in lc.execute("SELECT object_id FROM skips WHERE annotator_id = ?",
                                            [annotator_id])}
    return rated, skipped
