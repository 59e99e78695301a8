"""The live write path: ``STORE/live.sqlite``, where the app's many small writes go at once.

Why not store.duckdb: DuckDB lets one process at a time hold the file read-write, so every
answer click (a draft), submission, skip and sign-in of the app waited behind ``snapshot
create``, ``import-amt`` and every job that writes the store (issue 38: 27 s from Enter to the
next object under a snapshot loop, the first answer stored after 3.5 minutes). SQLite in WAL
mode, beside store.duckdb, is made for this: many processes and threads, one short writer
transaction at a time (a few hundred microseconds), readers never blocked by the writer, and no
server to run on one machine. The app's write side lives behind this module only (`LiveStore`),
so a deployment that names a PostgreSQL server could put another class with the same methods
here.

What it holds (the schema `SCHEMA`): ``responses`` (each submitted form, its ratings as JSON;
kept after they are moved so that a token or a (worker, object) pair can never be stored twice),
``skips`` (skipped or broken objects), ``drafts`` (one open form per worker) and ``sessions``
(the app's sign-in sessions). Responses and skips reach store.duckdb through one writer,
`dataset.core.mover`, in batches: a row is "moved" when its ``moved_rev`` equals its ``rev``.

The file and SQLite's files beside it are checked before they are opened, as the credentials
file is (`dataset.core.credentials`): a symbolic link, a FIFO, a device, a folder, a file with a
second name, another program's database or a journal that is not one is refused with
`LiveStoreError` naming the file and the fix; nothing is repaired behind the user's back.
"""
from __future__ import annotations

import os
import sqlite3
import stat
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from dataset.core.credentials import _kind
from dataset.core.errors import GroundingError

LIVE_FILE = "live.sqlite"
BUSY_TIMEOUT_S = 30.0   # SQLite writers take turns; each holds the file for well under 1 ms
SCHEMA_VERSION = 1
TABLES = {
    "live_meta": ("key", "value"),
    "responses": ("seq", "response_id", "annotator_id", "object_id", "class", "text", "ratings",
                  "shown_at", "submitted_at", "seconds", "rev", "moved_rev"),
    "skips": ("seq", "annotator_id", "object_id", "kind", "note", "skipped_at", "rev",
              "moved_rev"),
    "drafts": ("annotator_id", "object_id", "token", "class", "shown_at", "answers", "text",
               "updated_at"),
    "sessions": ("session_id", "annotator_id", "role", "created_at", "expires_at", "ended_at"),
}
SCHEMA = """
CREATE TABLE IF NOT EXISTS live_meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS responses (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,  -- order of arrival: the mover's order
    response_id  TEXT NOT NULL UNIQUE,               -- the form's token
    annotator_id TEXT NOT NULL,
    object_id    TEXT NOT NULL,
    class        TEXT NOT NULL,
    text         TEXT NOT NULL,
    ratings      TEXT NOT NULL,                      -- JSON {attribute: 1..5}
    shown_at     REAL NOT NULL,                      -- unix seconds (UTC)
    submitted_at REAL NOT NULL,
    seconds      REAL NOT NULL,
    rev          INTEGER NOT NULL DEFAULT 1,         -- +1 on each edit
    moved_rev    INTEGER NOT NULL DEFAULT 0,         -- the rev store.duckdb holds (0: none)
    UNIQUE (annotator_id, object_id)                 -- a person rates an object once
);
CREATE INDEX IF NOT EXISTS responses_pending ON responses (moved_rev, rev);
CREATE TABLE IF NOT EXISTS skips (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    annotator_id TEXT NOT NULL,
    object_id    TEXT NOT NULL,
    kind         TEXT NOT NULL CHECK (kind IN ('skip', 'broken')),
    note         TEXT NOT NULL,
    skipped_at   REAL NOT NULL,
    rev          INTEGER NOT NULL DEFAULT 1,
    moved_rev    INTEGER NOT NULL DEFAULT 0,
    UNIQUE (annotator_id, object_id)
);
CREATE TABLE IF NOT EXISTS drafts (
    annotator_id TEXT PRIMARY KEY,                   -- one open form per worker
    object_id    TEXT NOT NULL,
    token        TEXT NOT NULL,
    class        TEXT NOT NULL,
    shown_at     REAL NOT NULL,
    answers      TEXT NOT NULL,                      -- JSON {attribute: label}
    text         TEXT NOT NULL,
    updated_at   REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS sessions (
    session_id   TEXT PRIMARY KEY,                   -- the random part of a signed token
    annotator_id TEXT NOT NULL,
    role         TEXT NOT NULL,
    created_at   REAL NOT NULL,
    expires_at   REAL NOT NULL,
    ended_at     REAL
);
"""
_INDEXES = {"responses_pending"}
_OPEN_RETRIES = 250   # 20 ms apart
_JOURNAL_MAGIC = bytes.fromhex("d9d505f920a163d7")
_WAL_MAGIC = (bytes.fromhex("377f0682"), bytes.fromhex("377f0683"))
_FIX = ("move it out of the store (answers not yet in store.duckdb are in it: keep a copy); "
        "a new, empty live store is made on the next use")


class LiveStoreError(GroundingError, RuntimeError):
    """``STORE/live.sqlite`` (or a file beside it) is not what it must be; nothing was changed."""

    def __init__(self, path: Path, problem: str, fix: str = _FIX):
        self.path = Path(path)
        super().__init__(f"live store {self.path} {problem}; {fix} (nothing was changed)")


class StoreBusy(RuntimeError):
    """store.duckdb is held by another process (or thread) right now; the caller does not wait."""


def live_path(root: str | Path) -> Path:
    return Path(root) / LIVE_FILE


def _check_plain(path: Path, what: str) -> os.stat_result | None:
    """lstat of a plain file with one name owned by us, None if missing, else LiveStoreError."""
    try:
        info = os.lstat(path)
    except FileNotFoundError:
        return None
    if not stat.S_ISREG(info.st_mode):
        raise LiveStoreError(path, f"is {_kind(info.st_mode)}, not {what}")
    if info.st_uid != os.geteuid():
        raise LiveStoreError(path, f"belongs to user id {info.st_uid}, not to this user "
                             f"({os.geteuid()})", "`chown` it to the user that runs the app")
    if info.st_nlink != 1:
        raise LiveStoreError(path, f"has {info.st_nlink} names (hard links): a name outside the "
                             f"store would change it too", "give it its own copy: "
                             "`cp -p FILE FILE.new && mv FILE.new FILE`")
    return info


def _head(path: Path, n: int) -> bytes:
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    try:
        return os.read(fd, n)
    finally:
        os.close(fd)


def check_files(root: str | Path, contents: bool = True) -> os.stat_result | None:
    """The live file's lstat (None when missing) after checking it and SQLite's files beside it.

    Checked by lstat, nothing followed or waited on: a link, FIFO, device or folder is refused,
    as is a ``-wal`` or ``-journal`` file whose first bytes are not SQLite's (SQLite would
    otherwise decide what to do with a stranger's bytes). ``contents=False`` leaves the
    bytes unread: a process with an SQLite connection open on the file must not open and close
    it (POSIX drops every lock a process holds on a file when any of its descriptors closes, and
    SQLite then reads a WAL another writer is changing: SQLITE_IOERR_SHORT_READ).
    """
    path = live_path(root)
    info = _check_plain(path, "the live store (a plain SQLite file)")
    if not contents:
        for suffix in ("-journal", "-wal", "-shm"):
            _check_plain(path.with_name(path.name + suffix), f"SQLite's {suffix[1:]} file of "
                         f"{path.name}")
        return info
    if info is not None and info.st_size:
        head = _head(path, 16)
        if head != b"SQLite format 3\x00"[:len(head)] or len(head) < 16:
            raise LiveStoreError(path, "is not an SQLite database (its first bytes are not "
                                 "'SQLite format 3')")
    for suffix, magic in (("-journal", (_JOURNAL_MAGIC,)), ("-wal", _WAL_MAGIC), ("-shm", None)):
        side = path.with_name(path.name + suffix)
        got = _check_plain(side, f"SQLite's {suffix[1:]} file of {path.name}")
        if got is not None and got.st_size and magic is not None:
            head = _head(side, len(magic[0]))
            if head not in magic and head != bytes(len(head)):
                raise LiveStoreError(side, f"is not an SQLite {suffix[1:]} file",
                                     f"move it out of the store ({path.name} was not changed)")
    return info


def _schema_problem(con: sqlite3.Connection) -> str | None:
    """What makes this file another program's database, or None (this schema, or empty)."""
    names = {r[0]: r[1] for r in con.execute("SELECT name, type FROM sqlite_master WHERE name "
                                             "NOT LIKE 'sqlite_%'")}
    other = sorted(n for n in names if n not in TABLES and n not in _INDEXES)
    if other:
        return f"holds tables this project does not make ({', '.join(other[:5])})"
    for table, want in TABLES.items():
        cols = tuple(r[1] for r in con.execute(f"PRAGMA table_info({table})"))
        if cols and cols != want:
            return (f"has a table {table!r} with the columns ({', '.join(cols)}), not this "
                    f"project's ({', '.join(want)})")
    return None


class LiveStore:
    """The live database of one store folder; one SQLite connection per thread, kept open.

    Every write is one ``BEGIN IMMEDIATE`` transaction (all or nothing; writers take turns,
    readers never wait). The files are checked once per connection and their identity on every
    use, so a file replaced under a running app is checked again before it is written.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = live_path(self.root)
        self._local = threading.local()
        self._open_lock = threading.Lock()
        self._opened = 0   # connections this process opened and has not closed

    def __repr__(self) -> str:
        return f"LiveStore({str(self.root)!r})"

    def _open(self) -> sqlite3.Connection:
        with self._open_lock:   # this process's threads open one at a time (WAL set-up)
            return self._open_checked()

    def _open_checked(self) -> sqlite3.Connection:
        first = self._opened == 0   # no connection of ours yet: the bytes may be read too
        info = check_files(self.root, contents=first)
        if info is None:
            self.root.mkdir(parents=True, exist_ok=True)
            try:
                os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW,
                                 0o600))
            except FileExistsError:
                pass  # another process made it first: checked below like any other
            info = check_files(self.root, contents=first)
        try:
            con = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=rw", uri=True,
                                  timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                  check_same_thread=False)
        except sqlite3.Error as exc:
            raise LiveStoreError(self.path, f"cannot be opened ({exc})") from None
        try:
            for attempt in range(_OPEN_RETRIES):
                try:   # a new file's first opens race to turn WAL on: they take turns
                    mode = con.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                    break
                except sqlite3.OperationalError as exc:
                    if attempt == _OPEN_RETRIES - 1 or not any(
                            w in str(exc) for w in ("locked", "busy", "I/O")):
                        raise
                    time.sleep(0.02)
            if str(mode).lower() != "wal":
                raise LiveStoreError(self.path, f"cannot be put in WAL mode (journal mode "
                                     f"{mode!r}: a file system without shared memory?)",
                                     "keep the store on a local disk")
            # FULL: a committed answer survives a power cut too. Measured on the project's VM
            # (2026-12-25): 5.6 ms median a commit (an fsync) against 0.02 ms with NORMAL;
            # store.duckdb took 21 ms (the app's lingering connection) to 129 ms (a fresh
            # one), and any time at all while another process held its writer lock.
            con.execute("PRAGMA synchronous=FULL")
            problem = _schema_problem(con)
            if problem:
                raise LiveStoreError(self.path, problem)
            have = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = "
                                              "'table'")}
            if not set(TABLES) <= have:
                con.execute("BEGIN IMMEDIATE")
                con.executescript(SCHEMA)   # commits the transaction
                con.execute("INSERT OR IGNORE INTO live_meta VALUES ('schema_version', ?)",
                            [str(SCHEMA_VERSION)])
        except sqlite3.DatabaseError as exc:
            con.close()
            raise LiveStoreError(self.path, f"is not a usable SQLite database ({exc}; "
                                 f"{getattr(exc, 'sqlite_errorname', '')})") from None
        except BaseException:
            con.close()
            raise
        self._local.ident = (info.st_dev, info.st_ino)
        self._opened += 1
        return con

    def _con(self) -> sqlite3.Connection:
        con = getattr(self._local, "con", None)
        if con is not None:
            try:
                info = os.lstat(self.path)
                same = stat.S_ISREG(info.st_mode) and (info.st_dev, info.st_ino) == self._local.ident
            except FileNotFoundError:
                same = False
            if same:
                return con
            con.close()   # replaced or removed under us: check the new file before any use
            self._local.con = None
            with self._open_lock:
                self._opened -= 1
        self._local.con = self._open()
        return self._local.con

    @contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """One transaction: everything in the block commits, or nothing does."""
        con = self._con()
        try:
            con.execute("BEGIN IMMEDIATE")
        except sqlite3.OperationalError as exc:
            raise LiveStoreError(self.path, f"stayed locked ({exc})",
                                 "try again; if it persists, a process holds it open") from None
        try:
            yield con
        except BaseException:
            if con.in_transaction:   # an error SQLite rolled back itself leaves none to end
                con.execute("ROLLBACK")
            raise
        con.execute("COMMIT")

    @contextmanager
    def read(self) -> Iterator[sqlite3.Connection]:
        """A consistent read (one snapshot of the WAL) of the live tables."""
        con = self._con()
        con.execute("BEGIN")
        try:
            yield con
        finally:
            con.execute("COMMIT")

    def df(self, sql: str, params: list | tuple | None = None):
        """A query's rows as a pandas DataFrame (for tests and a curator's look at the tables)."""
        import pandas as pd
        with self.read() as con:
            cur = con.execute(sql, params or [])
            return pd.DataFrame(cur.fetchall(), columns=[d[0] for d in cur.description or []])

    def close(self) -> None:
        """Close this thread's connection (the next use opens it again)."""
        con = getattr(self._local, "con", None)
        if con is not None:
            con.close()
            self._local.con = None
            with self._open_lock:
                self._opened -= 1

    def pending(self) -> tuple[int, int]:
        """(responses, skips) not yet in store.duckdb at their latest revision."""
        with self.read() as con:
            return (con.execute("SELECT count(*) FROM responses WHERE moved_rev <> rev")
                    .fetchone()[0],
                    con.execute("SELECT count(*) FROM skips WHERE moved_rev <> rev").fetchone()[0])


_STORES: dict[str, LiveStore] = {}
_STORES_GUARD = threading.Lock()


def live_store(root: str | Path) -> LiveStore:
    """The process's `LiveStore` of a store folder (one per folder: its connections are reused)."""
    key = str(Path(root).resolve())
    with _STORES_GUARD:
        if key not in _STORES:
            _STORES[key] = LiveStore(root)
        return _STORES[key]


@contextmanager
def without_waiting(store, write: bool = False):
    """A store.duckdb connection now, or `StoreBusy` at once: never the store's wait-and-retry.

    For work the app may leave for later (moving answers, refreshing its view of the tables):
    a store with its own ``without_waiting`` (the app's `AppStore`, which shares one connection
    among threads) decides itself; a plain `Store` tries the file once.
    """
    from dataset.core.store import Store, StoreLockedError
    own = getattr(store, "without_waiting", None)
    if own is not None:
        with own(write) as con:
            yield con
        return
    quick = Store(store.root, lock_timeout=0.0)
    quick._initialized = getattr(store, "_initialized", False)
    ctx = quick.write() if write else quick.read()
    try:
        con = ctx.__enter__()
    except StoreLockedError as exc:
        raise StoreBusy(str(exc)) from None
    try:
        yield con
    except BaseException as exc:
        if not ctx.__exit__(type(exc), exc, exc.__traceback__):
            raise
    else:
        ctx.__exit__(None, None, None)
