"""The store: one folder holding a DuckDB file of live, mutable tables plus content-addressed blobs.

Live tables (objects, ratings, sentences, ...) change under transactions in `store.duckdb`;
immutable versioned snapshots are Parquet folders under `snapshots/` (see `dataset.snapshot`).
Large arrays (meshes, voxels, depth images) are blobs named by their SHA-256, so a snapshot can
reference them without copying and still verify them.

DuckDB lets only one process hold the file at a time, and the app and a CLI job run at once, so
every access is a short-lived connection that waits and retries while another process holds the
lock, telling the user why it is waiting, instead of crashing.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import duckdb

from dataset.core import credentials
from dataset.core.errors import GroundingError

if TYPE_CHECKING:  # pandas costs ~0.5 s to import; commands that print SQL rows never need it
    import pandas as pd

STORE_ENV = "GBEO_STORE"
DEFAULT_STORE = "store"
DB_FILE = "store.duckdb"
MANIFEST = "manifest.json"  # of each snapshot folder; dataset.core.catalog reads and checks it

SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS objects (
    object_id     VARCHAR PRIMARY KEY,
    class         VARCHAR NOT NULL,
    source        VARCHAR NOT NULL,          -- amt | shapenet | files | procedural | proxy
    source_path   VARCHAR,
    mesh_checksum VARCHAR,
    status        VARCHAR NOT NULL DEFAULT 'pending'
                  CHECK (status IN ('pending', 'accepted', 'rejected')),
    status_reason VARCHAR,
    status_by     VARCHAR,
    status_at     TIMESTAMP,
    created_at    TIMESTAMP NOT NULL DEFAULT current_timestamp,
    params        JSON,                      -- generator parameters (generated objects only)
    true_scores   JSON,                      -- ground-truth 1-5 scores (generated objects only)
    source_file_sha256 VARCHAR               -- bytes of the ingested file, to skip it on rerun
);
CREATE TABLE IF NOT EXISTS annotators (
    annotator_id VARCHAR PRIMARY KEY,
    role         VARCHAR NOT NULL CHECK (role IN ('annotator', 'curator')),
    created_at   TIMESTAMP NOT NULL DEFAULT current_timestamp,
    note         VARCHAR
);
CREATE TABLE IF NOT EXISTS ratings (
    response_id  VARCHAR NOT NULL,           -- one form submission: six ratings + one sentence
    object_id    VARCHAR NOT NULL,
    annotator_id VARCHAR NOT NULL,
    attribute    VARCHAR NOT NULL,
    value        TINYINT NOT NULL CHECK (value BETWEEN 1 AND 5),
    submitted_at TIMESTAMP NOT NULL,
    batch        VARCHAR NOT NULL,
    PRIMARY KEY (response_id, attribute)
);
CREATE TABLE IF NOT EXISTS sentences (
    response_id  VARCHAR PRIMARY KEY,
    object_id    VARCHAR NOT NULL,
    annotator_id VARCHAR NOT NULL,
    text         VARCHAR NOT NULL,
    submitted_at TIMESTAMP NOT NULL,
    batch        VARCHAR NOT NULL
);
CREATE TABLE IF NOT EXISTS splits (
    object_id VARCHAR PRIMARY KEY,
    split     VARCHAR NOT NULL CHECK (split IN ('train', 'dev', 'test')),
    origin    VARCHAR NOT NULL               -- given (by the source) | hash (assigned here)
);
CREATE TABLE IF NOT EXISTS snapshots (
    version    VARCHAR PRIMARY KEY,
    parent     VARCHAR,
    created_at TIMESTAMP NOT NULL,
    manifest   JSON NOT NULL
);
CREATE TABLE IF NOT EXISTS meshes (
    checksum    VARCHAR PRIMARY KEY,
    n_vertices  INTEGER NOT NULL,
    n_faces     INTEGER NOT NULL,
    blob        VARCHAR NOT NULL,
    features    JSON,                        -- source-unit shape features for class outliers
    created_at  TIMESTAMP NOT NULL DEFAULT current_timestamp
);
CREATE TABLE IF NOT EXISTS curation_checks (
    object_id     VARCHAR NOT NULL,
    mesh_checksum VARCHAR NOT NULL,
    check_name    VARCHAR NOT NULL,
    score         DOUBLE,
    threshold     DOUBLE,
    flagged       BOOLEAN NOT NULL,
    reason        VARCHAR NOT NULL,
    computed_at   TIMESTAMP NOT NULL DEFAULT current_timestamp,
    PRIMARY KEY (object_id, check_name)
);
CREATE TABLE IF NOT EXISTS voxels (
    object_id     VARCHAR NOT NULL,
    mesh_checksum VARCHAR NOT NULL,
    resolution    INTEGER NOT NULL,
    blob          VARCHAR NOT NULL,
    occupied      INTEGER NOT NULL,
    method        VARCHAR,                   -- voxelizer version; other versions are recomputed
    PRIMARY KEY (object_id, resolution)
);
ALTER TABLE voxels ADD COLUMN IF NOT EXISTS method VARCHAR;
CREATE TABLE IF NOT EXISTS renders (
    object_id     VARCHAR NOT NULL,
    mesh_checksum VARCHAR NOT NULL,
    kind          VARCHAR NOT NULL,          -- depth | shaded
    config_hash   VARCHAR NOT NULL,
    n_views       INTEGER NOT NULL,
    width         INTEGER NOT NULL,
    height        INTEGER NOT NULL,
    blob          VARCHAR NOT NULL,
    PRIMARY KEY (object_id, kind)
);
CREATE TABLE IF NOT EXISTS views (
    object_id     VARCHAR NOT NULL,
    view_index    INTEGER NOT NULL,
    azimuth       DOUBLE NOT NULL,
    elevation     DOUBLE NOT NULL,
    distance      DOUBLE NOT NULL,
    roll          DOUBLE NOT NULL,
    view_label    VARCHAR NOT NULL,
    PRIMARY KEY (object_id, view_index)
);
CREATE TABLE IF NOT EXISTS agreement (
    class        VARCHAR NOT NULL,
    attribute    VARCHAR NOT NULL,
    n_objects    INTEGER NOT NULL,
    n_ratings    INTEGER NOT NULL,
    alpha_ordinal  DOUBLE,
    alpha_interval DOUBLE,
    mean         DOUBLE,
    std          DOUBLE,
    share_mean_3 DOUBLE,
    share_label_1 DOUBLE,
    computed_at  TIMESTAMP NOT NULL DEFAULT current_timestamp,
    PRIMARY KEY (class, attribute)
);
CREATE TABLE IF NOT EXISTS object_stats (
    object_id VARCHAR NOT NULL,
    class     VARCHAR NOT NULL,
    attribute VARCHAR NOT NULL,
    n         INTEGER NOT NULL,
    mean      DOUBLE NOT NULL,
    std       DOUBLE,
    PRIMARY KEY (object_id, attribute)
);
CREATE TABLE IF NOT EXISTS bans (
    annotator_id VARCHAR PRIMARY KEY,        -- their rows stay; snapshots made later leave them out
    banned_by    VARCHAR NOT NULL,
    banned_at    TIMESTAMP NOT NULL,
    reason       VARCHAR NOT NULL
);
CREATE TABLE IF NOT EXISTS curation_decisions (
    object_id       VARCHAR NOT NULL,        -- every decision, in order; objects.status is the last
    status          VARCHAR NOT NULL,
    previous_status VARCHAR,
    reason          VARCHAR NOT NULL,
    curator         VARCHAR NOT NULL,
    decided_at      TIMESTAMP NOT NULL
);
CREATE TABLE IF NOT EXISTS response_times (
    response_id  VARCHAR PRIMARY KEY,        -- time on task of one app submission
    annotator_id VARCHAR NOT NULL,
    object_id    VARCHAR NOT NULL,
    shown_at     TIMESTAMP NOT NULL,
    submitted_at TIMESTAMP NOT NULL,
    seconds      DOUBLE NOT NULL
);
CREATE TABLE IF NOT EXISTS human_trials (
    trial_id       VARCHAR PRIMARY KEY,      -- token issued when the trial was shown
    participant_id VARCHAR NOT NULL,
    snapshot       VARCHAR NOT NULL,
    split          VARCHAR NOT NULL,         -- the pool the distractors came from
    seed           INTEGER NOT NULL,
    class          VARCHAR NOT NULL,
    response_id    VARCHAR NOT NULL,         -- the description shown
    candidates     VARCHAR[] NOT NULL,       -- object ids in the order shown
    target_index   INTEGER NOT NULL,
    target_object  VARCHAR NOT NULL,
    chosen_index   INTEGER NOT NULL,
    chosen_object  VARCHAR NOT NULL,
    correct        BOOLEAN NOT NULL,
    shown_at       TIMESTAMP NOT NULL,
    answered_at    TIMESTAMP NOT NULL
);
CREATE TABLE IF NOT EXISTS app_sessions (
    session_id   VARCHAR PRIMARY KEY,        -- the random part of a signed session token (the
    annotator_id VARCHAR NOT NULL,           -- HMAC key lives in STORE/secrets/, not here)
    role         VARCHAR NOT NULL,
    created_at   TIMESTAMP NOT NULL,
    expires_at   TIMESTAMP NOT NULL,
    ended_at     TIMESTAMP                   -- signed out
);
CREATE TABLE IF NOT EXISTS annotation_drafts (
    annotator_id VARCHAR PRIMARY KEY,        -- one open form per worker: it survives a reload
    object_id    VARCHAR NOT NULL,
    token        VARCHAR NOT NULL,           -- the form's token, the response id once submitted
    class        VARCHAR NOT NULL,
    shown_at     TIMESTAMP NOT NULL,
    answers      VARCHAR NOT NULL,           -- JSON {attribute: label}
    text         VARCHAR NOT NULL,
    updated_at   TIMESTAMP NOT NULL
);
CREATE TABLE IF NOT EXISTS annotation_skips (
    annotator_id VARCHAR NOT NULL,           -- objects a worker skipped or reported broken are
    object_id    VARCHAR NOT NULL,           -- not served to them again
    kind         VARCHAR NOT NULL CHECK (kind IN ('skip', 'broken')),
    note         VARCHAR NOT NULL,
    skipped_at   TIMESTAMP NOT NULL,
    PRIMARY KEY (annotator_id, object_id)
);
CREATE TABLE IF NOT EXISTS gold_items (
    object_id  VARCHAR NOT NULL,             -- a curator's known answer to one question about an
    attribute  VARCHAR NOT NULL,             -- object (annotation.gold): a rating within
    value      DOUBLE NOT NULL CHECK (value BETWEEN 1 AND 5),       -- `tolerance` points of
    tolerance  DOUBLE NOT NULL CHECK (tolerance BETWEEN 0 AND 2),   -- `value` is correct
    curator    VARCHAR NOT NULL,
    created_at TIMESTAMP NOT NULL,
    PRIMARY KEY (object_id, attribute)
);
CREATE TABLE IF NOT EXISTS sign_in_failures (
    key       VARCHAR NOT NULL,              -- a curator sign-in attempt, one row per key:
    failed_at TIMESTAMP NOT NULL             -- 'account:<id>', 'ip:<addr>', 'session:<tab>', 'device:<id>'
);
"""


class StoreLockedError(GroundingError, RuntimeError):
    """Another process kept the store's database locked for longer than we were willing to wait."""


def default_store_path() -> Path:
    return Path(os.environ.get(STORE_ENV, DEFAULT_STORE))


def _is_lock_error(exc: Exception) -> bool:
    msg = str(exc).lower()
    return "lock" in msg and ("could not set" in msg or "conflicting" in msg)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def atomic_write_bytes(path: Path, data: bytes, sync: bool = True) -> None:
    """Write via a temporary file and rename, so a crash never leaves a half-written file.

    `sync=False` skips the per-file fsync for callers that sync a whole batch at once."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if sync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def pid_alive(pid: int) -> bool:
    """Whether another process with this pid runs: the owner test for temporary folders named
    after their writer (a folder of our own pid is a leftover of an earlier failed attempt)."""
    if pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """Handle on a store folder; cheap to create, holds no open connection between calls."""

    def __init__(self, root: str | Path | None = None, lock_timeout: float = 120.0,
                 retry_interval: float = 0.2):
        self.root = Path(root) if root is not None else default_store_path()
        self.lock_timeout = lock_timeout
        self.retry_interval = retry_interval
        self._initialized = False

    def __repr__(self) -> str:
        return f"Store({str(self.root)!r})"

    @property
    def db_path(self) -> Path:
        return self.root / DB_FILE

    @property
    def snapshots_dir(self) -> Path:
        return self.root / "snapshots"

    @property
    def blobs_dir(self) -> Path:
        return self.root / "blobs"

    @property
    def reports_dir(self) -> Path:
        return self.root / "reports"

    # -- connections -------------------------------------------------------------------------
    def _connect(self, read_only: bool) -> duckdb.DuckDBPyConnection:
        return self.retry_on_lock(lambda: duckdb.connect(str(self.db_path), read_only=read_only))

    def retry_on_lock(self, open_fn):
        """Call `open_fn` until it stops failing on the database file lock, or time runs out."""
        deadline = time.monotonic() + self.lock_timeout
        told = False
        while True:
            try:
                return open_fn()
            except duckdb.IOException as exc:
                if not _is_lock_error(exc):
                    raise
                if time.monotonic() >= deadline:
                    raise StoreLockedError(
                        f"store database {self.db_path} is still locked by another process after "
                        f"{self.lock_timeout:.0f}s; is a long job writing to it? ({exc})") from exc
                if not told:
                    print(f"store {self.db_path} is busy (another process holds it); "
                          f"waiting up to {self.lock_timeout:.0f}s and retrying…", file=sys.stderr)
                    told = True
                time.sleep(self.retry_interval)

    def ensure_schema(self) -> None:
        if self._initialized and self.db_path.exists():
            return
        self.root.mkdir(parents=True, exist_ok=True)
        con = self._connect(read_only=False)
        try:
            con.execute(SCHEMA_SQL)
            self._record_published_snapshots(con)
            # curator password hashes never stay in this file: the SQL console can read it
            credentials.migrate(con, self.root, timeout=self.lock_timeout)
        finally:
            con.close()
        self._initialized = True

    def _record_published_snapshots(self, con: duckdb.DuckDBPyConnection) -> None:
        """Give every published snapshot folder its `snapshots` row, if it lacks one.

        A snapshot is published by renaming its folder into place and then recorded in the
        table; a writer killed between the two left a version that loads but is not in the
        table. The folder is the truth (it is complete and verified by hash), so the row is
        recovered from its manifest on the next open. Unreadable manifests are left alone here:
        `dataset.core.catalog` reports them by name.
        """
        if not self.snapshots_dir.is_dir():
            return
        recorded = {v for (v,) in con.execute("SELECT version FROM snapshots").fetchall()}
        for folder in sorted(self.snapshots_dir.iterdir()):
            if folder.name.startswith(".") or folder.name in recorded:
                continue
            try:
                m = json.loads((folder / MANIFEST).read_text())
            except (OSError, ValueError):
                continue
            if isinstance(m, dict) and m.get("version") == folder.name \
                    and isinstance(m.get("created_at"), str):
                con.execute("INSERT OR IGNORE INTO snapshots VALUES (?, ?, ?, ?)",
                            [folder.name, m.get("parent"), m["created_at"], json.dumps(m)])

    @contextmanager
    def write(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """A connection inside one transaction: everything in the block commits, or nothing does."""
        self.ensure_schema()
        con = self._connect(read_only=False)
        try:
            con.execute("BEGIN TRANSACTION")
            try:
                yield con
            except BaseException:
                try:
                    con.execute("ROLLBACK")
                except duckdb.Error:
                    pass  # an interrupted statement may have aborted it already; closing ends it
                raise
            con.execute("COMMIT")
        finally:
            con.close()

    @contextmanager
    def read(self) -> Iterator[duckdb.DuckDBPyConnection]:
        self.ensure_schema()
        con = self._connect(read_only=True)
        try:
            yield con
        finally:
            con.close()

    def rows(self, sql: str, params: list | tuple | None = None) -> tuple[list[str], list[tuple]]:
        """Column names and rows of a query, without pandas (for light command-line paths)."""
        with self.read() as con:
            cur = con.execute(sql, params or [])
            return [d[0] for d in cur.description or []], cur.fetchall()

    def df(self, sql: str, params: list | tuple | None = None) -> "pd.DataFrame":
        with self.read() as con:
            return con.execute(sql, params or []).df()

    # -- blobs ---------------------------------------------------------------------------------
    def blob_path(self, digest: str) -> Path:
        return self.blobs_dir / digest[:2] / digest

    def put_blob(self, data: bytes, sync: bool = True) -> str:
        """Store bytes under their SHA-256 (idempotent) and return the digest.

        With `sync=False` the caller must `os.sync()` before committing rows that point at it."""
        digest = sha256_bytes(data)
        path = self.blob_path(digest)
        if not path.exists():
            atomic_write_bytes(path, data, sync=sync)
        else:
            try:   # in use again: young, so `gc` spares it until the rows pointing at it commit
                os.utime(path)
            except FileNotFoundError:   # collected in between: write it anew
                atomic_write_bytes(path, data, sync=sync)
            except OSError:
                pass   # a blob we may not touch (another owner, read-only): it is there
        return digest

    def get_blob(self, digest: str, verify: bool = False) -> bytes:
        """The bytes of a blob; with `verify`, checked against the digest that names them.

        A blob that fails the check is moved aside (`<digest>.corrupt`): its bytes are garbage,
        and with the file gone the job that made it (`voxelize`, `render`) makes it again.
        """
        path = self.blob_path(digest)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise FileNotFoundError(f"blob {digest} is missing from {self.blobs_dir}") from None
        if verify and sha256_bytes(data) != digest:
            try:
                os.replace(path, path.with_name(f"{digest}.corrupt"))
            except OSError:
                pass  # a read-only store: the error below still says what is wrong
            raise ChecksumError(f"blob {digest} is corrupt ({path}: its SHA-256 no longer "
                                f"matches its name)", digest=digest)
        return data


class ChecksumError(GroundingError, RuntimeError):
    """Stored bytes no longer match the hash recorded for them."""

    def __init__(self, message: str, digest: str | None = None):
        super().__init__(message)
        self.digest = digest
