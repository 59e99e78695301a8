"""Where curator password hashes live: ``STORE/secrets/credentials.sqlite``, never in store.duckdb.

The SQL console (``python -m dataset sql`` and the app's SQL box) attaches store.duckdb and can
read every byte DuckDB is allowed to open, so a secret kept in that file is one bypass away from
a web page (``query_table('curator_' || 'credentials')``, ``read_blob('store.duckdb')``, ...). The
hashes therefore live in a separate SQLite file that the console never attaches and that is not
among its allowed paths: the folder is 0700, the file 0600, every change is one SQLite
transaction (all or nothing), and the file is checked to be a plain file (not a link, FIFO or
device) before it is opened.

Stores made before this file existed kept a ``curator_credentials`` table in store.duckdb;
`migrate` moves its rows here on the store's first read-write open, drops the table and
overwrites the database's free blocks, so the old hashes are not left in the file's bytes either.
"""
from __future__ import annotations

import os
import sqlite3
import stat
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

SECRETS_DIR = "secrets"
CREDENTIALS_FILE = "credentials.sqlite"
LEGACY_TABLE = "curator_credentials"  # the table old stores kept in store.duckdb
COLUMNS = ("annotator_id", "algorithm", "salt", "password_hash", "n", "r", "p", "dklen",
           "created_at", "updated_at")
SCHEMA = """
CREATE TABLE IF NOT EXISTS credentials (
    annotator_id  TEXT PRIMARY KEY,          -- a curator in store.duckdb's `annotators`
    algorithm     TEXT NOT NULL,             -- scrypt
    salt          TEXT NOT NULL,             -- hex, 16 random bytes per password
    password_hash TEXT NOT NULL,             -- hex hashlib.scrypt(password, salt, n, r, p, dklen)
    n             INTEGER NOT NULL,
    r             INTEGER NOT NULL,
    p             INTEGER NOT NULL,
    dklen         INTEGER NOT NULL,
    created_at    TEXT NOT NULL,             -- ISO 8601, UTC
    updated_at    TEXT NOT NULL
)"""


def secrets_dir(root: str | Path) -> Path:
    """STORE/secrets: what no console may read (created 0700, tightened if it is wider)."""
    folder = Path(root) / SECRETS_DIR
    if not _existing(folder, "a folder for the store's secrets", folder=True):
        folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    return folder


def credentials_path(root: str | Path) -> Path:
    return Path(root) / SECRETS_DIR / CREDENTIALS_FILE


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISDIR, "a folder")):
        if test(mode):
            return name
    return "not a plain file"


def _existing(path: Path, what: str, folder: bool = False) -> bool:
    """Whether `path` exists as `what` (a folder, else a plain file), made private to its owner
    if it was wider; PermissionError if it is anything else. Checked by lstat: nothing opened."""
    if not os.path.lexists(path):
        return False
    info = os.lstat(path)
    if not (stat.S_ISDIR if folder else stat.S_ISREG)(info.st_mode):
        raise PermissionError(f"{path}: expected {what}, found {_kind(info.st_mode)}; nothing "
                              f"was read")
    if info.st_mode & 0o077:
        os.chmod(path, 0o700 if folder else 0o600)
    return True


def _checked(path: Path) -> bool:
    """Whether the credentials file exists; PermissionError if it is anything but a plain file."""
    return _existing(path, "the curators' credentials file (a plain SQLite file)")


@contextmanager
def connect(root: str | Path, write: bool = False, timeout: float = 120.0
            ) -> Iterator[sqlite3.Connection | None]:
    """The credentials database; None for a read when it does not exist yet.

    A write is one transaction (committed at the end of the block, rolled back on error), and
    creates the file with mode 0600 first, so it is never readable by others even for a moment.
    """
    path = credentials_path(root)
    exists = _checked(path)
    if not exists and not write:
        yield None
        return
    if not exists:
        secrets_dir(root)
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600))
        except FileExistsError:
            _checked(path)  # another process made it first
    uri = f"{path.resolve().as_uri()}?mode={'rw' if write else 'ro'}"
    con = sqlite3.connect(uri, uri=True, timeout=timeout, isolation_level=None)
    try:
        if write:
            con.execute("BEGIN IMMEDIATE")
            try:
                con.execute(SCHEMA)
                yield con
            except BaseException:
                con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")
        else:
            has = con.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = "
                              "'credentials'").fetchone()
            yield con if has else None
    finally:
        con.close()


def get(root: str | Path, annotator_id: str, timeout: float = 120.0) -> tuple | None:
    """(salt, password_hash, n, r, p, dklen) of a scrypt credential, or None."""
    with connect(root, timeout=timeout) as con:
        if con is None:
            return None
        return con.execute("SELECT salt, password_hash, n, r, p, dklen FROM credentials "
                           "WHERE annotator_id = ? AND algorithm = 'scrypt'",
                           [annotator_id]).fetchone()


def set_hash(con: sqlite3.Connection, annotator_id: str, salt: str, password_hash: str,
             params: dict, now: str) -> None:
    """Insert or replace one curator's scrypt credential inside `connect(write=True)`."""
    old = con.execute("SELECT created_at FROM credentials WHERE annotator_id = ?",
                      [annotator_id]).fetchone()
    con.execute("INSERT OR REPLACE INTO credentials VALUES (?, 'scrypt', ?, ?, ?, ?, ?, ?, "
                "?, ?)", [annotator_id, salt, password_hash, params["n"], params["r"],
                          params["p"], params["dklen"], old[0] if old else now, now])


def updated(root: str | Path, timeout: float = 120.0) -> dict[str, str]:
    """annotator_id -> when its password was last set (no hash, no salt)."""
    with connect(root, timeout=timeout) as con:
        if con is None:
            return {}
        return dict(con.execute("SELECT annotator_id, updated_at FROM credentials"))


def migrate(con, root: str | Path, timeout: float = 120.0) -> int:
    """Move an old store's `curator_credentials` table out of store.duckdb; rows moved.

    `con` is a read-write DuckDB connection to store.duckdb. The rows are committed to the
    secrets file first (a row already there is newer and wins), then the table is dropped and
    the database's free blocks are overwritten, so a crash in between leaves both copies and
    the next open finishes the move.
    """
    has = con.execute("SELECT count(*) FROM duckdb_tables() WHERE database_name = "
                      "current_database() AND schema_name = 'main' AND table_name = ?",
                      [LEGACY_TABLE]).fetchone()[0]
    if not has:
        return 0
    rows = con.execute(f"SELECT {', '.join(COLUMNS)} FROM {LEGACY_TABLE}").fetchall()
    with connect(root, write=True, timeout=timeout) as sq:
        sq.executemany(f"INSERT OR IGNORE INTO credentials VALUES "
                       f"({', '.join('?' * len(COLUMNS))})",
                       [[*r[:8], str(r[8]), str(r[9])] for r in rows])
    con.execute(f"DROP TABLE {LEGACY_TABLE}")
    con.execute("CHECKPOINT")
    scrub_free_blocks(con)
    return len(rows)


def scrub_free_blocks(con, rounds: int = 64) -> None:
    """Overwrite the database file's free blocks with random bytes (DuckDB does not zero them).

    A dropped table's blocks keep its bytes until they are reused; filling every free block
    with a throw-away table of random text and dropping it again reuses them all.
    """
    block = con.execute("SELECT block_size FROM pragma_database_size() WHERE database_name = "
                        "current_database()").fetchone()[0]
    made = []
    for i in range(rounds):
        free = con.execute("SELECT free_blocks FROM pragma_database_size() WHERE database_name = "
                           "current_database()").fetchone()[0]
        if not free:
            break
        name = f"_scrub_{i}"
        con.execute(f"CREATE TABLE {name} AS SELECT md5(random()::VARCHAR) || md5(random()::VARCHAR) "
                    f"AS x FROM range({free * block // 64 + 1})")
        made.append(name)
        con.execute("CHECKPOINT")
    for name in made:
        con.execute(f"DROP TABLE {name}")
    con.execute("CHECKPOINT")
