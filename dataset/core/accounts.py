"""Who may do what: annotators by worker id, curators by password, and bans.

Annotators sign in with a worker id, as on a crowd platform: no password, because the id is what
the platform vouches for. Curators change what every later snapshot contains, so they sign in
with a password that the store keeps only as a salted ``hashlib.scrypt`` hash together with its
parameters (so stronger parameters can be adopted later without breaking old hashes), in
``STORE/secrets/credentials.sqlite`` (``dataset.core.credentials``), a file no SQL console opens or
may read; store.duckdb says only who is a curator. A failed
curator sign-in says the same thing whether the name or the password was wrong, and costs the
same scrypt either way, so neither the text nor the timing tells which.

A ban keeps the annotator's rows in the store (nothing stored is lost) and makes snapshots
created afterwards leave them out (``dataset.snapshot.TABLE_QUERIES``); a banned worker cannot
submit new work.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import re
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import TYPE_CHECKING

from dataset.core import credentials
from dataset.core.store import Store
from dataset.core.errors import GroundingError

if TYPE_CHECKING:
    import pandas as pd

ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{1,63}$")
MIN_PASSWORD = 8
MAX_PASSWORD = 1024
# scrypt's recommended interactive parameters: 16 MiB and ~50 ms per attempt.
SCRYPT = {"n": 2**14, "r": 8, "p": 1, "dklen": 32}
SIGN_IN_REFUSED = "unknown curator name or wrong password"
_DUMMY_SALT = bytes(16)


class SignInError(GroundingError, PermissionError):
    """A refused sign-in; the message never says which part was wrong."""


@dataclass(frozen=True)
class Principal:
    """A signed-in person: who they are and the role they signed in with."""
    annotator_id: str
    role: str  # annotator | curator

    @property
    def is_curator(self) -> bool:
        return self.role == "curator"


def _now() -> datetime:
    return datetime.now(timezone.utc).replace(tzinfo=None)


def check_id(value: str, what: str = "worker id") -> str:
    """The id stripped of surrounding blanks, or ValueError saying what an id looks like."""
    text = (value or "").strip()
    if not ID_RE.match(text):
        raise ValueError(f"{what} {text!r} is not valid: use 2-64 letters, digits, '.', '_' or "
                         f"'-', starting with a letter or digit (e.g. A1B2C3D4E5)")
    return text


def _hash(password: str, salt: bytes, n: int, r: int, p: int, dklen: int) -> bytes:
    return hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, dklen=dklen,
                          maxmem=64 * 2**20)


def _check_password(password: str) -> None:
    if not isinstance(password, str) or len(password) < MIN_PASSWORD:
        raise ValueError(f"a curator password needs at least {MIN_PASSWORD} characters")
    if len(password) > MAX_PASSWORD:
        raise ValueError(f"a curator password has at most {MAX_PASSWORD} characters")


def add_curator(store: Store, name: str, password: str, replace: bool = False) -> None:
    """Register `name` as a curator with a password (or a new one with `replace`)."""
    name = check_id(name, "curator name")
    _check_password(password)
    salt = os.urandom(16)
    digest = _hash(password, salt, **SCRYPT)
    now = _now()
    with store.write() as con:
        row = con.execute("SELECT role FROM annotators WHERE annotator_id = ?", [name]).fetchone()
        if row is not None and row[0] != "curator":
            raise ValueError(f"{name!r} is already an annotator's worker id; choose another "
                             f"curator name")
        # The hash goes to the secrets file (`dataset.core.credentials`), committed just before
        # the store's transaction: a credential without its curator row is never used and is
        # replaced by the next `add`.
        with credentials.connect(store.root, write=True, timeout=store.lock_timeout) as sq:
            has = sq.execute("SELECT 1 FROM credentials WHERE annotator_id = ?", [name]).fetchone()
            if has and row is not None and not replace:
                raise ValueError(f"curator {name!r} already has a password (use --replace to set "
                                 f"a new one)")
            if row is None:
                con.execute("INSERT INTO annotators (annotator_id, role, note) VALUES (?, "
                            "'curator', 'added with a password')", [name])
            credentials.set_hash(sq, name, salt.hex(), digest.hex(), SCRYPT, str(now))


def sign_in_curator(store: Store, name: str, password: str) -> Principal:
    """A curator principal, or SignInError with the same message for every failure.

    The credentials file is opened for every name, known or not, so a broken secrets folder
    gives the same `credentials.SecretsError` whatever name is tried (it would otherwise tell
    which names are curators).
    """
    name = (name or "").strip()
    valid = bool(ID_RE.match(name)) and isinstance(password, str) and len(password) <= MAX_PASSWORD
    with store.read() as con:  # first: the store's first open moves an old store's hashes
        role = con.execute("SELECT role FROM annotators WHERE annotator_id = ?",
                           [name if valid else ""]).fetchone()
    row = credentials.get(store.root, name if valid else "", timeout=store.lock_timeout)
    if role is None or role[0] != "curator":
        row = None
    if row is None:
        _hash(str(password)[:MAX_PASSWORD], _DUMMY_SALT, **SCRYPT)  # same cost as a real check
        raise SignInError(SIGN_IN_REFUSED)
    salt, expected, n, r, p, dklen = row
    if not hmac.compare_digest(_hash(password, bytes.fromhex(salt), n, r, p, dklen).hex(),
                               expected):
        raise SignInError(SIGN_IN_REFUSED)
    return Principal(name, "curator")


def throttle_key(name: str) -> str:
    """The sign-in throttle's key of one curator account: the exact id, as ids are
    case-sensitive (`Alice` and `alice` are two people; failures on one never slow the other)."""
    return f"account:{(name or '').strip()[:64]}"


def unlock_curator(store: Store, name: str) -> int:
    """Forget the failed sign-ins counted against curator `name` (`curator unlock NAME`), so the
    next attempt from anywhere is checked at once; how many were forgotten. Per-browser and
    per-address counts are left alone: they slow whoever made the failures."""
    name = check_id(name, "curator name")
    with store.write() as con:
        row = con.execute("SELECT role FROM annotators WHERE annotator_id = ?", [name]).fetchone()
        if row is None or row[0] != "curator":
            raise KeyError(f"{name!r} is not a curator (see `python -m dataset curator list`)")
        return len(con.execute("DELETE FROM sign_in_failures WHERE key = ? RETURNING key",
                               [throttle_key(name)]).fetchall())


def sign_in_annotator(store: Store, worker_id: str) -> Principal:
    """An annotator principal for a worker id, registering the id on first use.

    A curator's name cannot be used as a worker id: it would let anyone submit in their name.
    """
    worker_id = check_id(worker_id)
    with store.write() as con:
        row = con.execute("SELECT role FROM annotators WHERE annotator_id = ?",
                          [worker_id]).fetchone()
        if row is not None and row[0] == "curator":
            raise SignInError(f"{worker_id!r} is a curator: sign in with the curator password")
        if row is not None and is_banned(con, worker_id):  # refused before any work is done
            raise SignInError(f"worker {worker_id!r} has been banned from this project and can "
                              f"no longer annotate")
        if row is None:
            con.execute("INSERT INTO annotators (annotator_id, role, note) VALUES "
                        "(?, 'annotator', 'signed in with a worker id')", [worker_id])
    return Principal(worker_id, "annotator")


SESSION_KEY_BYTES = credentials.SECRET_KEY_BYTES


def session_key(store: Store) -> bytes:
    """The HMAC key that signs the app's session tokens: STORE/secrets/session.key, created once.

    It lives outside store.duckdb, in a folder the SQL console cannot reach (its allowed paths
    are the database and the result tables), so reading every table gives no way to forge a
    token. `credentials.secret_key` makes and checks it (a plain 0600 file of 32 bytes with one
    name, in a real 0700 folder); anything else is a `credentials.SecretsError`.
    """
    return credentials.secret_key(store.root, "session.key", SESSION_KEY_BYTES)


def require_curator(con, principal: Principal | None) -> None:
    """PermissionError unless `principal` signed in as a curator and still is one in the store.

    `con` is an open store connection, so the check and the action share one transaction.
    """
    if principal is None or not principal.is_curator:
        raise PermissionError("this needs a curator: sign in with a curator name and password")
    row = con.execute("SELECT role FROM annotators WHERE annotator_id = ?",
                      [principal.annotator_id]).fetchone()
    if row is None or row[0] != "curator":
        raise PermissionError(f"{principal.annotator_id!r} is no longer a curator")


def is_banned(con, annotator_id: str) -> bool:
    return con.execute("SELECT 1 FROM bans WHERE annotator_id = ?", [annotator_id]).fetchone() \
        is not None


def ban(store: Store, principal: Principal, annotator_id: str, reason: str) -> None:
    """Ban an annotator: their rows stay, later snapshots and new submissions leave them out."""
    reason = (reason or "").strip()
    if not reason:
        raise ValueError("a ban needs a reason (e.g. 'straight-lining', 'copied descriptions')")
    with store.write() as con:
        require_curator(con, principal)
        row = con.execute("SELECT role FROM annotators WHERE annotator_id = ?",
                          [annotator_id]).fetchone()
        if row is None:
            raise KeyError(f"unknown annotator {annotator_id!r}")
        if row[0] == "curator":
            raise ValueError(f"{annotator_id!r} is a curator; only annotators can be banned")
        when = con.execute("SELECT banned_at FROM bans WHERE annotator_id = ?",
                           [annotator_id]).fetchone()
        if when is not None:
            raise ValueError(f"{annotator_id!r} has been banned since {when[0]:%Y-%m-%d %H:%M}")
        con.execute("INSERT INTO bans VALUES (?, ?, ?, ?)",
                    [annotator_id, principal.annotator_id, _now(), reason])


def list_bans(store: Store) -> "pd.DataFrame":
    return store.df("SELECT * FROM bans ORDER BY banned_at")


def list_curators(store: Store) -> "pd.DataFrame":
    """Curators, whether each has a password and when it was set (never the hash)."""
    import pandas as pd
    df = store.df("SELECT annotator_id AS curator, created_at FROM annotators "
                  "WHERE role = 'curator' ORDER BY 1")
    set_at = credentials.updated(store.root, timeout=store.lock_timeout)
    df["has_password"] = df["curator"].isin(set_at)
    df["password_set_at"] = pd.to_datetime(df["curator"].map(set_at))
    return df
