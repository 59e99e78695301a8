"""Sessions that survive a reload: a signed, expiring token in the page's address (and a cookie).

Streamlit forgets everything about a browser tab when it reloads (a new websocket, a new
session), so the signed-in person is carried by a token the page puts in its URL
(`?session=...`) and in a cookie: `<session id>.<expiry, unix seconds>.<HMAC-SHA256>`. The HMAC
key is `dataset.core.accounts.session_key` (STORE/secrets/, out of the SQL console's reach), so
the sessions table, which anyone with the store's files can read, does not let anyone forge a
token. The row (in the live store, `dataset.core.live`, so that signing in never waits for
store.duckdb's writer; sessions of an app from before it must sign in again) is what makes
signing out real (`ended_at`) and what the progress counter
counts from. A token is refused when it is malformed, badly signed, expired, ended, or names a
person who is now banned or no longer a curator.
"""
from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import time
from dataclasses import dataclass
from datetime import datetime, timezone

from app.services import liveview
from dataset.core import accounts
from dataset.core.accounts import Principal
from dataset.core.live import live_store
from dataset.core.store import Store

SESSION_HOURS = 12
QUERY_PARAM = "session"
COOKIE = "gbeo_session"
# Only the form `start_session` writes: no leading zero, no trailing newline (`fullmatch`), so
# one session has exactly one token.
TOKEN_RE = re.compile(r"([A-Za-z0-9_-]{24})\.([1-9][0-9]{0,11})\.([0-9a-f]{64})")


class SessionRefused(PermissionError):
    """A token that does not (or no longer) sign anyone in; the message says why."""


@dataclass(frozen=True)
class Session:
    principal: Principal
    session_id: str
    token: str
    started: datetime  # UTC, naive (as the store keeps timestamps)
    expires: datetime


def _utc(ts: float) -> datetime:
    return datetime.fromtimestamp(ts, timezone.utc).replace(tzinfo=None)


def _sign(key: bytes, session_id: str, who: str, role: str, expires: int) -> str:
    msg = "\x1f".join([session_id, who, role, str(expires)]).encode()
    return hmac.new(key, msg, hashlib.sha256).hexdigest()


def start_session(store: Store, principal: Principal, hours: float = SESSION_HOURS,
                  now: float | None = None) -> Session:
    """A new session for someone who just signed in; its token goes into the URL and a cookie."""
    if not 0 < hours <= 24 * 7:
        raise ValueError(f"a session lasts between 0 and 168 hours, got {hours}")
    now = time.time() if now is None else now
    sid = secrets.token_urlsafe(18)
    expires = int(now + hours * 3600)
    key = accounts.session_key(store)
    token = f"{sid}.{expires}.{_sign(key, sid, principal.annotator_id, principal.role, expires)}"
    with live_store(store.root).write() as con:   # never waits for store.duckdb (issue 38)
        con.execute("INSERT INTO sessions VALUES (?, ?, ?, ?, ?, NULL)",
                    [sid, principal.annotator_id, principal.role, float(now), float(expires)])
    return Session(principal, sid, token, _utc(now), _utc(expires))


def _verified(store: Store, con, token: str | None, now: float) -> tuple:
    """The live ``sessions`` row (annotator_id, role, created_at, expires_at, ended_at) that
    `token` validly signs, or SessionRefused: malformed, expired, unknown or badly signed.
    Times come back as UTC datetimes (naive), as the store keeps them."""
    m = TOKEN_RE.fullmatch(token) if isinstance(token, str) else None
    if not m:
        raise SessionRefused("not a session token")
    sid, expires = m.group(1), int(m.group(2))
    if expires <= now:
        raise SessionRefused("your session has expired: sign in again")
    row = con.execute("SELECT annotator_id, role, created_at, expires_at, ended_at "
                      "FROM sessions WHERE session_id = ?", [sid]).fetchone()
    if row is None:
        raise SessionRefused("unknown session: sign in again")
    row = (row[0], row[1], _utc(row[2]), _utc(row[3]), None if row[4] is None else _utc(row[4]))
    who, role, _, stored_expiry, _ = row
    want = _sign(accounts.session_key(store), sid, who, role, expires)
    if not hmac.compare_digest(want, m.group(3)) or _utc(expires) != stored_expiry:
        raise SessionRefused("this session token is not valid: sign in again")
    return row


def resume_session(store: Store, token: str | None, now: float | None = None) -> Session:
    """The session a token signs, or SessionRefused saying why not (never a traceback); a
    broken STORE/secrets/ is `credentials.SecretsError`, which the pages show as such."""
    now = time.time() if now is None else now
    with live_store(store.root).read() as con:
        who, role, started, stored_expiry, ended = _verified(store, con, token, now)
    sid = str(token).split(".", 1)[0]
    if ended is not None:
        raise SessionRefused("you signed out of this session: sign in again")
    principal = Principal(who, role)
    if role == "curator":   # a curator's pages read store.duckdb anyway: checked there, now
        with store.read() as con:
            try:
                accounts.require_curator(con, principal)
            except PermissionError as exc:
                raise SessionRefused(str(exc)) from None
    elif who in liveview.current(store).bans:   # an annotator's: without waiting (issue 38)
        raise SessionRefused(f"worker {who!r} has been banned from this project and can no "
                             f"longer annotate")
    return Session(principal, sid, str(token), started, stored_expiry)


def end_session(store: Store, token: str | None, now: float | None = None) -> bool:
    """Sign out: the token stops working everywhere (URL, cookie, other tabs). True if it did.

    Only the whole signed token ends a session: its id alone (which the sessions table shows
    to anyone who can read the live store) does not, nor a forged, expired or non-canonical token.
    """
    now = time.time() if now is None else now
    with live_store(store.root).write() as con:
        try:
            _verified(store, con, token, now)
        except SessionRefused:
            return False
        n = con.execute("UPDATE sessions SET ended_at = ? WHERE session_id = ? AND ended_at "
                        "IS NULL RETURNING session_id",
                        [float(now), str(token).split(".", 1)[0]]).fetchall()
    return bool(n)
