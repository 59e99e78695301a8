"""Blobs that nothing references any more, listed and (on request) deleted: `python -m dataset gc`.

Re-rendering or re-voxelizing replaces a live row's blob; the old blob stays on disk because a
snapshot may still point at it (snapshots reference blobs instead of copying them). At the
paper's scale one re-render orphans about 9 GB. This module finds the blobs that no live table
and no snapshot references:

* **Live tables**: every column named ``blob`` of the store's database, found from DuckDB's own
  catalog rather than listed by hand, so a table that gains blobs later is covered.
* **Snapshots**: every Parquet file with a ``blob`` column in every snapshot folder, published
  or still being written (``.tmp-*``), so a snapshot in the making keeps its blobs.
* **Runs** read their data through snapshots and keep models in their own folders, never in
  blobs: a run's data is kept by keeping its snapshot.

A blob younger than ``min_age`` seconds is never deleted, whatever references it: jobs write
their blobs first and commit the rows pointing at them afterwards (``Store.put_blob``), so a
brand-new blob without a row may belong to a job still running (git's ``gc --prune`` keeps
young objects for the same reason). The scan and the deletion run inside one write transaction,
under the store's writer lock, so no import, job or snapshot publishes rows while it runs.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

from dataset.core.store import Store

DIGEST = re.compile(r"^[0-9a-f]{64}$")
MIN_AGE_S = 3600.0   # default: a job that started its blobs an hour ago has committed its rows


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
    """Every regular Parquet file directly inside a snapshot folder (published or staging)."""
    root = store.snapshots_dir
    if not root.is_dir():
        return
    for folder in sorted(root.iterdir()):
        if folder.is_symlink() or not folder.is_dir():
            continue
        for path in sorted(folder.glob("*.parquet")):
            if path.is_file() and not path.is_symlink():
                yield path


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
        raise ValueError(f"min_age must be a finite number of seconds >= 0, got {min_age!r}")
    out = Collection()
    with store.write() as con:   # the writer lock: nothing commits rows while we look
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
