"""Blobs that nothing references any more, listed and (on request) deleted: `python -m dataset gc`.

Re-rendering or re-voxelizing replaces a live row's blob; the old blob stays on disk because a
snapshot may still point at it (snapshots reference blobs instead of copying them). At the
paper's scale one re-render orphans about 9 GB. This module finds the blobs that no live table
and no snapshot references:

* **Live tables**: every column named ``blob`` of the store's database, found from DuckDB's own
  catalog rather than listed by hand, so a table that gains blobs later is covered.
* **Snapshots**: every Parquet file with a ``blob`` column in every snapshot folder, published
  or still being written (``.tmp-*``), links followed as the catalog follows them. While a
  snapshot is being created (its writer still runs) ``--delete`` is refused: it has read the
  live tables but may not have written its own yet.
* **Runs** read their data through snapshots and keep models in their own folders, never in
  blobs: a run's data is kept by keeping its snapshot.

A blob younger than ``min_age`` seconds is never deleted, whatever references it: jobs write
their blobs first and commit the rows pointing at them afterwards (``Store.put_blob``, which
also refreshes the time of a blob that was already there), so a brand-new blob without a row
may belong to a job still running (git's ``gc --prune`` keeps young objects for the same
reason). The scan and the deletion run inside one write transaction,
under the store's writer lock, so no import, job or snapshot publishes rows while it runs.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from dataset.core.errors import Refused
from dataset.core.store import Store

DIGEST = re.compile(r"^[0-9a-f]{64}$")
MIN_AGE_S = 3600.0   # default: a job that started its blobs an hour ago has committed its rows


class GcRefused(Refused):
    """gc will not decide (a bad setting, no store, a snapshot being written): nothing deleted."""


@dataclass
class Collection:
    """What one ``collect`` found: orphans as (digest, bytes), and what it kept or removed."""
    referenced: int = 0              # distinct digests that some table or snapshot references
    orphans: list[tuple[str, int]] = field(default_factory=list)   # unreferenced, old enough
    young: int = 0                   # unreferenced but younger than min_age: kept
    deleted: int = 0
    deleted_bytes: int = 0

    @property
    def orphan_bytes(self) -> int:
        return sum(n for _, n in self.orphans)


def _live_blob_columns(con) -> list[str]:
    """``table`` names of the store's own tables that have a ``blob`` column."""
    rows = con.execute("SELECT table_name FROM duckdb_columns() WHERE database_name = "
                       "current_database() AND schema_name = 'main' AND column_name = 'blob' "
                       "AND NOT internal ORDER BY 1").fetchall()
    return [r[0] for r in rows]


def _snapshot_parquet(store: Store) -> Iterator[Path]:
    """Every Parquet file directly inside a snapshot folder, published or staging, with links
    followed as the catalog follows them (``catalog.scan_versions``: a version folder that is a
    link is a version, and its blobs are referenced). A table that is not a regular file once
    followed (a FIFO, a dangling link) cannot be read safely, so gc refuses rather than guess."""
    root = store.snapshots_dir
    if not root.is_dir():
        return
    for folder in sorted(root.iterdir()):
        if not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.parquet")):
            if not path.is_file():
                raise GcRefused(f"{path}: {_kind(path)}, not a Parquet file; gc cannot tell "
                                f"which blobs this snapshot references, so it deletes nothing")
            yield path


def _kind(path: Path) -> str:
    from dataset.core.safefile import kind_of
    try:
        return kind_of(path.stat().st_mode)
    except OSError:
        return "a dangling link" if path.is_symlink() else "unreadable"


def _writers(store: Store) -> list[str]:
    """Snapshot folders being written by a process that still runs (``.tmp-<version>-<pid>``):
    such a snapshot has read the live tables and may not have written its tables yet."""
    from dataset.core.store import pid_alive
    root = store.snapshots_dir
    busy = []
    for tmp in sorted(root.glob(".tmp-*")) if root.is_dir() else []:
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and pid_alive(int(pid)):
            busy.append(f"{tmp.name} (process {pid})")
    return busy


def referenced_blobs(store: Store, con) -> set[str]:
    """Digests referenced by the live tables (through ``con``) and by every snapshot folder."""
    refs: set[str] = set()
    for table in _live_blob_columns(con):
        refs.update(r[0] for r in con.execute(f'SELECT DISTINCT blob FROM "{table}"').fetchall())
    for path in _snapshot_parquet(store):
        names = [r[0] for r in con.execute("DESCRIBE SELECT * FROM read_parquet(?)",
                                           [str(path)]).fetchall()]
        if "blob" in names:
            refs.update(r[0] for r in con.execute("SELECT DISTINCT blob FROM read_parquet(?)",
                                                  [str(path)]).fetchall())
    refs.discard(None)
    return refs


def stored_blobs(store: Store) -> Iterator[tuple[str, os.stat_result]]:
    """(digest, stat) of every blob file, streamed folder by folder; anything else in the
    blobs folder (``.corrupt`` files moved aside, temporary files, links) is not a blob."""
    root = store.blobs_dir
    if not root.is_dir():
        return
    with os.scandir(root) as shards:
        for shard in sorted(shards, key=lambda e: e.name):
            if not shard.is_dir(follow_symlinks=False):
                continue
            with os.scandir(shard.path) as entries:
                for e in entries:
                    if DIGEST.match(e.name) and e.name[:2] == shard.name \
                            and e.is_file(follow_symlinks=False):
                        yield e.name, e.stat(follow_symlinks=False)


def collect(store: Store, delete: bool = False, min_age: float = MIN_AGE_S,
            now: float | None = None, log: Callable[[str], None] | None = None) -> Collection:
    """Find (and with ``delete`` remove) the blobs no live table or snapshot references and
    that are at least ``min_age`` seconds old, under the store's writer lock."""
    if not (min_age >= 0 and min_age < float("inf")):
        raise GcRefused(f"--min-age must be a finite number of seconds >= 0, got {min_age!r}")
    if not store.db_path.is_file():   # a mistyped --store is not a new, empty store to scan
        raise GcRefused(f"{store.root} is not a store (no {store.db_path.name}); nothing to collect")
    out = Collection()
    with store.write() as con:   # the writer lock: nothing commits rows while we look
        busy = _writers(store)
        if delete and busy:
            raise GcRefused(f"a snapshot is being created ({', '.join(busy)}): it may reference "
                            f"blobs it has not written down yet; run gc --delete when it is done")
        refs = referenced_blobs(store, con)
        out.referenced = len(refs)
        now = time.time() if now is None else now
        for digest, st in stored_blobs(store):
            if digest in refs:
                continue
            if now - st.st_mtime < min_age:
                out.young += 1
                continue
            out.orphans.append((digest, st.st_size))
            if delete:
                try:
                    os.unlink(store.blob_path(digest))
                except FileNotFoundError:
                    continue
                out.deleted += 1
                out.deleted_bytes += st.st_size
                if log and out.deleted % 10000 == 0:
                    log(f"gc: {out.deleted} blobs deleted so far")
    return out
