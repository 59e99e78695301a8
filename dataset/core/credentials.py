"""Where curator password hashes live: ``STORE/secrets/credentials.sqlite``, never in store.duckdb.

The SQL console (``python -m dataset sql`` and the app's SQL box) attaches store.duckdb and can
read every byte DuckDB is allowed to open, so a secret kept in that file is one bypass away from
a web page (``query_table('curator_' || 'credentials')``, ``read_blob('store.duckdb')``, ...). The
hashes therefore live in a separate SQLite file that the console never attaches and that is not
among its allowed paths: the folder is 0700, the file 0600, every change is one SQLite
transaction (all or nothing), and the file is checked to be a plain file (not a link, FIFO or
device) before it is opened.

The same folder holds the server's secret keys (`secret_key`: ``session.key`` and any other
``*.key``). Every path in it is checked the same way before use: the folder a real folder (not a
symbolic link), every file a plain file with one name (no hard link that a name outside the
store could read or write through), both owned by this user, modes tightened to 0700/0600, and a
file that is not this project's SQLite database (random bytes, truncated, another schema, a
stray journal) refused; each refusal is a `SecretsError` naming the file and the fix, and
nothing is replaced or repaired behind the user's back.

Stores made before this file existed kept a ``curator_credentials`` table in store.duckdb;
`migrate` moves its rows here on the store's first read-write open, drops the table and
overwrites the database's free blocks, so the old hashes are not left in the file's bytes either.
"""
from __future__ import annotations

import os
import re
import sqlite3
import stat
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from dataset.core.errors import GroundingError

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


class SecretsError(GroundingError, PermissionError):
    """A file or folder under STORE/secrets/ that is not what it must be; nothing was changed.

    ``str()`` names the full path, for the command line; ``public`` names it from the store
    (``STORE/secrets/session.key``), for a web page, which must not show the server's paths.
    Both say what was found and how to fix it.
    """

    def __init__(self, path: Path, root: str | Path, problem: str, fix: str,
                 shown_problem: str | None = None):
        self.path = Path(path)
        self.problem = problem
        self.fix = fix
        try:
            shown = "STORE/" + self.path.relative_to(Path(root)).as_posix()
        except ValueError:
            shown = self.path.name
        self.public = (f"the server's secrets are not usable: {shown} {shown_problem or problem}. An "
                       f"administrator must fix it: {fix}")
        super().__init__(f"{self.path} {problem}; {fix} (nothing was read or changed)")


_REMOVE_KEY = ("delete it, and a new key is made on the next use (for session.key: everyone "
               "is signed out)")
_RESTORE = ("restore it from a backup, or move it out of the store and set each curator's "
            "password again with `python -m dataset curator add NAME`")
_LINK_RETRIES = 50  # 10 ms apart: a key being created has a second name for a moment


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISREG, "a plain file"), (stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISDIR, "a folder")):
        if test(mode):
            return name
    return "not a plain file"


def secrets_dir(root: str | Path, create: bool = True) -> Path | None:
    """STORE/secrets: what no console may read; None if it is missing and `create` is False.

    It must be a real folder owned by this user: a symbolic link (even to a good folder) is
    refused, because whoever can change the link decides where the secrets are read from and
    written to. Created 0700; an existing one that others may enter is tightened to 0700, since
    nothing in it was created readable by them. Checked by lstat: nothing is followed.
    """
    folder = Path(root) / SECRETS_DIR
    try:
        info = os.lstat(folder)
    except FileNotFoundError:
        if not create:
            return None
        Path(root).mkdir(parents=True, exist_ok=True)
        try:
            os.mkdir(folder, 0o700)
        except FileExistsError:
            pass  # another process made it first: it is checked below like any other
        info = os.lstat(folder)
    except OSError as exc:
        raise SecretsError(folder, root, f"cannot be examined ({exc.strerror})",
                           "check the store folder's permissions") from None
    if stat.S_ISLNK(info.st_mode):
        target = os.readlink(folder)
        state = "" if os.path.exists(folder) else ", which does not exist"
        raise SecretsError(folder, root, f"is a symbolic link (to {target}{state}), not a "
                           f"folder", "the secrets folder must be a real folder inside the "
                           "store: replace the link with the folder it points to (or remove a "
                           "dangling link; curators then need their passwords set again)",
                           shown_problem=f"is a symbolic link{state}, not a folder")
    if not stat.S_ISDIR(info.st_mode):
        raise SecretsError(folder, root, f"is {_kind(info.st_mode)}, not the secrets folder",
                           "move it out of the store; the folder is made again on the next "
                           "use (curators then need their passwords set again)")
    _owned(folder, root, info)
    if info.st_mode & 0o077:
        os.chmod(folder, 0o700)
    return folder


def _owned(path: Path, root: str | Path, info: os.stat_result) -> None:
    if info.st_uid != os.geteuid():
        raise SecretsError(path, root, f"belongs to user id {info.st_uid}, not to the server's "
                           f"user ({os.geteuid()})", "`chown` it to the user that runs the app "
                           "and the command line")


def _plain(path: Path, root: str | Path, what: str, fix: str) -> os.stat_result | None:
    """lstat of `path` if it is a plain file owned by us with one name; None if it is missing;
    SecretsError for anything else. A mode wider than 0600 is tightened (see `secrets_dir`)."""
    for _ in range(_LINK_RETRIES):
        try:
            info = os.lstat(path)
        except FileNotFoundError:
            return None
        if not stat.S_ISREG(info.st_mode) or info.st_nlink == 1:
            break
        time.sleep(0.01)
    if not stat.S_ISREG(info.st_mode):
        raise SecretsError(path, root, f"is {_kind(info.st_mode)}, not {what}", fix)
    _owned(path, root, info)
    if info.st_nlink != 1:
        raise SecretsError(path, root, f"has {info.st_nlink} names (hard links): a name outside "
                           f"the secrets folder would read and change it too", "find the other "
                           "names (`find / -samefile FILE`) and remove them, or give this one its "
                           "own copy: `cp -p FILE FILE.new && mv FILE.new FILE`")
    if info.st_mode & 0o077:
        os.chmod(path, 0o600)
    return info


SECRET_KEY_BYTES = 32
_KEY_NAME = re.compile(r"[a-z][a-z0-9_-]{0,31}\.key")


def secret_key(root: str | Path, name: str, size: int = SECRET_KEY_BYTES) -> bytes:
    """The bytes of the server secret STORE/secrets/<name> (e.g. ``session.key``), made once.

    For whatever must not be computable from the code and the store: the HMAC key of the app's
    session tokens, the seed of the gold schedule. The folder and the file are checked as
    `secrets_dir` and `_plain` say; a missing key is written to a temporary file (0600, fsync)
    and hard-linked into place, so two processes starting at once agree on one key and nobody
    reads a half-written one. A key of the wrong size, a link, a FIFO, a folder, a file with a
    second name: SecretsError naming the file and the fix; nothing is replaced.
    """
    if not _KEY_NAME.fullmatch(name):
        raise ValueError(f"secret key name {name!r}: expected lowercase letters, digits, '_' or "
                         f"'-' ending in .key (e.g. session.key)")
    folder = secrets_dir(root)
    path = folder / name
    what = f"a plain file of {size} bytes (a secret key)"
    if _plain(path, root, what, _REMOVE_KEY) is None:
        tmp = folder / f".{name}.{os.getpid()}.{os.urandom(4).hex()}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        try:
            os.write(fd, os.urandom(size))
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass  # another process made it first: use theirs
        finally:
            os.unlink(tmp)
    info = _plain(path, root, what, _REMOVE_KEY)
    if info is None or info.st_size != size:
        got = "is missing" if info is None else f"has {info.st_size} bytes"
        raise SecretsError(path, root, f"{got}, not {what}", _REMOVE_KEY)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError as exc:
        raise SecretsError(path, root, f"cannot be opened ({exc.strerror})", _REMOVE_KEY) from None
    try:
        opened = os.fstat(fd)
        if (opened.st_ino, opened.st_dev) != (info.st_ino, info.st_dev):
            raise SecretsError(path, root, "was replaced while it was being read", "try again")
        data = b""
        while len(data) < size and (chunk := os.read(fd, size - len(data))):
            data += chunk
    finally:
        os.close(fd)
    if len(data) != size:
        raise SecretsError(path, root, f"has {len(data)} bytes, not {what}", _REMOVE_KEY)
    return data


def credentials_path(root: str | Path) -> Path:
    return Path(root) / SECRETS_DIR / CREDENTIALS_FILE


_JOURNAL_MAGIC = bytes.fromhex("d9d505f920a163d7")  # the first 8 bytes of an SQLite rollback journal


def _check_files(root: str | Path) -> os.stat_result | None:
    """The credentials file's lstat (None if missing) after checking it and SQLite's files
    beside it; a rollback journal that is not one is refused rather than let SQLite decide."""
    path = credentials_path(root)
    info = _plain(path, root, "the curators' credentials file (a plain SQLite file)", _RESTORE)
    for suffix in ("-journal", "-wal", "-shm"):
        side = path.with_name(path.name + suffix)
        got = _plain(side, root, f"SQLite's {suffix[1:]} file of {path.name}",
                     f"move it out of the store ({path.name} was not changed)")
        if got is not None and suffix == "-journal" and got.st_size:
            # checked above: a plain file with one name, ours (no link followed, no FIFO waited on)
            fd = os.open(side, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
            try:
                head = os.read(fd, len(_JOURNAL_MAGIC))
            finally:
                os.close(fd)
            if head != _JOURNAL_MAGIC and head != bytes(len(head)):
                raise SecretsError(side, root, "is not an SQLite rollback journal", "move it out "
                                   f"of the store ({path.name} was not changed)")
    return info


def _schema_problem(con: sqlite3.Connection) -> str | None:
    """What makes this SQLite file someone else's database, or None (this schema, or empty)."""
    other = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE name NOT LIKE "
                                       "'sqlite_%' AND name NOT IN ('credentials', "
                                       "'sqlite_autoindex_credentials_1')")]
    if other:
        return f"holds tables this project does not make ({', '.join(sorted(other)[:5])})"
    cols = [r[1] for r in con.execute("PRAGMA table_info(credentials)")]
    if cols and tuple(cols) != COLUMNS:
        return (f"has a table 'credentials' with the columns ({', '.join(cols)}), not this "
                f"project's ({', '.join(COLUMNS)})")
    return None


@contextmanager
def connect(root: str | Path, write: bool = False, timeout: float = 120.0
            ) -> Iterator[sqlite3.Connection | None]:
    """The credentials database; None for a read when it does not exist yet.

    A write is one transaction (committed at the end of the block, rolled back on error), and
    creates the file with mode 0600 first, so it is never readable by others even for a moment.
    The folder is checked on every call (a dangling link is refused, not read as "no
    passwords"), and a file that is not an SQLite database of this schema is refused with
    SecretsError before anything is written to it.
    """
    path = credentials_path(root)
    folder = secrets_dir(root, create=write)
    exists = folder is not None and _check_files(root) is not None
    if not exists and not write:
        yield None
        return
    if not exists:
        try:
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600))
        except FileExistsError:
            _check_files(root)  # another process made it first
    # mode=rw for reads too: a hot journal left by a crash is rolled back, not an error
    uri = f"{path.resolve().as_uri()}?mode=rw"
    try:
        con = sqlite3.connect(uri, uri=True, timeout=timeout, isolation_level=None)
    except sqlite3.Error as exc:
        raise SecretsError(path, root, f"cannot be opened ({exc})", _RESTORE) from None
    try:
        try:
            if write:
                con.execute("BEGIN IMMEDIATE")
            problem = _schema_problem(con)
        except sqlite3.DatabaseError as exc:
            raise _unusable(path, root, exc) from None
        if problem:
            if write:
                con.execute("ROLLBACK")
            raise SecretsError(path, root, problem, _RESTORE)
        if write:
            try:
                con.execute(SCHEMA)
                yield con
            except BaseException as exc:
                con.execute("ROLLBACK")
                if type(exc) in (sqlite3.DatabaseError, sqlite3.OperationalError):
                    raise _unusable(path, root, exc) from None
                raise
            con.execute("COMMIT")
        else:
            has = con.execute("SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = "
                              "'credentials'").fetchone()
            try:
                yield con if has else None
            except (sqlite3.DatabaseError, sqlite3.OperationalError) as exc:
                if type(exc) not in (sqlite3.DatabaseError, sqlite3.OperationalError):
                    raise
                raise _unusable(path, root, exc) from None
    finally:
        con.close()


def _unusable(path: Path, root: str | Path, exc: sqlite3.Error) -> SecretsError:
    """SQLite's own words ('file is not a database', 'database is locked', ...) with the file."""
    text = str(exc)
    if "locked" in text:
        return SecretsError(path, root, f"stayed locked by another process ({text})",
                            "try again when the other command has finished")
    return SecretsError(path, root, f"is not a usable SQLite database ({text})", _RESTORE)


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
