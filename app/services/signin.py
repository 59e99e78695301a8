"""Sign-in: annotators by worker id, curators by password (`dataset.core.accounts` decides),
and the curator sign-in's throttle.

Throttle (after OWASP's "slow down online guessing with device cookies" and NIST SP 800-63B
§5.2.2: limit the guesses per account, never lock the account for good). Every curator sign-in
attempt is counted on the server (`sign_in_failures`), before its password is checked, under
each of its keys:

* ``account:<exact id>`` -- the curator tried (ids are case-sensitive, so is the key);
* ``ip:<address>`` and ``session:<Streamlit session id>`` -- where it came from (a new tab
  gets a new session id, so the address is what holds across tabs); an attempt without an
  address (Streamlit reports none for 127.0.0.1 and ::1, which is what a reverse proxy on the
  same host looks like) counts under the one key ``ip:unknown``, so such clients share one
  bound instead of having none;
* or, from a browser that showed a valid *device token* for that curator (a signed cookie the
  app sets after a correct password), ``device:<token id>`` instead of the account and the
  address: failures made by others slow others, never the curator's own browser.

After `THROTTLE_FREE` attempts under one key within `THROTTLE_WINDOW_S`, the next must wait
`THROTTLE_BASE_S` seconds, doubling with each further attempt up to `THROTTLE_MAX_S`; a waiting
attempt is refused before the password is checked, with the same message for a known and an
unknown name. The count and the reservation are one transaction under one lock, so sixteen
attempts at once check five passwords, not sixteen. A correct password clears its keys' counts;
`python -m dataset curator unlock NAME` clears an account's. Nothing ever locks an account for
longer than `THROTTLE_MAX_S`, and the curator's own browser is slowed only by its own failures.
"""
from __future__ import annotations

import hashlib
import hmac
import math
import re
import secrets
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from dataset.core import accounts, credentials
from dataset.core.accounts import Principal, SignInError, require_curator
from dataset.core.store import Store

__all__ = ["Principal", "SignInError", "Source", "sign_in_annotator", "sign_in_curator",
           "check_curator", "throttle_wait", "device_token"]

THROTTLE_FREE = 5
THROTTLE_WINDOW_S = 24 * 3600  # an attempt counts for a day: steady guessing stays at the cap
THROTTLE_BASE_S = 30.0
THROTTLE_MAX_S = 15 * 60.0
DEVICE_COOKIE = "gbeo_curator_device"
UNKNOWN_SOURCE = "ip:unknown"  # the one source key of every attempt whose address is not known
DEVICE_DAYS = 90
_DEVICE_RE = re.compile(r"([A-Za-z0-9][A-Za-z0-9_.-]{1,63}):([A-Za-z0-9_-]{16}):"
                        r"([1-9][0-9]{0,11}):([0-9a-f]{64})")
_RESERVE = threading.Lock()  # threads of one process; DuckDB's file lock covers processes


@dataclass(frozen=True)
class Source:
    """Where a sign-in comes from: the tab's session id, the client's address, and the device
    token its cookie holds (any may be None)."""
    session: str | None = None
    address: str | None = None
    device: str | None = None


def _utc(ts: float) -> datetime:
    return datetime.fromtimestamp(ts, timezone.utc).replace(tzinfo=None)


def _device_sig(store: Store, name: str, nonce: str, expires: int) -> str:
    # Its own domain under the session key: a device token is never a session token.
    msg = "\x1f".join(["curator-device-v1", name, nonce, str(expires)]).encode()
    return hmac.new(accounts.session_key(store), msg, hashlib.sha256).hexdigest()


def device_token(store: Store, name: str, now: float | None = None) -> str:
    """A token for the cookie of a browser where curator `name` just signed in."""
    now = time.time() if now is None else now
    nonce = secrets.token_urlsafe(12)
    expires = int(now + DEVICE_DAYS * 86400)
    return f"{name}:{nonce}:{expires}:{_device_sig(store, name, nonce, expires)}"


def _device_id(store: Store, token: str | None, name: str, now: float) -> str | None:
    """The token's id if it is a valid, unexpired device token of curator `name`, else None."""
    m = _DEVICE_RE.fullmatch(token or "")
    if not m or m.group(1) != name or int(m.group(3)) <= now:
        return None
    want = _device_sig(store, name, m.group(2), int(m.group(3)))
    return m.group(2) if hmac.compare_digest(want, m.group(4)) else None


def _source(client: str | Source | None) -> Source:
    return client if isinstance(client, Source) else Source(session=client)


def _keys(store: Store, name: str, source: Source, now: float) -> list[str]:
    name = (name or "").strip()
    device = _device_id(store, source.device, name, now) if source.device else None
    keys = [f"device:{device}"] if device else [accounts.throttle_key(name)]
    if not device:   # no address (Streamlit gives none for 127.0.0.1 and ::1, i.e. a reverse
        # proxy on this host): one shared source, or each new tab would bring fresh attempts
        keys.append(f"ip:{str(source.address)[:64]}" if source.address else UNKNOWN_SOURCE)
    if source.session:
        session = str(source.session)
        keys.append(session[:128] if session.startswith("session:") else
                    f"session:{session[:120]}")
    return keys


def _wait(con, keys: Sequence[str], now: float) -> float:
    since = _utc(now) - timedelta(seconds=THROTTLE_WINDOW_S)
    wait = 0.0
    for key in keys:
        n, last = con.execute("SELECT count(*), max(failed_at) FROM sign_in_failures "
                              "WHERE key = ? AND failed_at > ?", [key, since]).fetchone()
        if n >= THROTTLE_FREE:
            pause = min(THROTTLE_BASE_S * 2 ** min(n - THROTTLE_FREE, 30), THROTTLE_MAX_S)
            wait = max(wait, pause - (_utc(now) - last).total_seconds())
    return max(0.0, wait)


def throttle_wait(store: Store, keys: Sequence[str], now: float | None = None) -> float:
    """Seconds before another curator sign-in may be tried under any of `keys` (0: now)."""
    now = time.time() if now is None else now
    with store.read() as con:
        return _wait(con, keys, now)


def _reserve(store: Store, keys: Sequence[str], now: float) -> float:
    """Count one attempt under every key, unless one of them must wait: the wait (0: counted).
    Checked and counted in one transaction under `_RESERVE`, so no two attempts read the same
    count."""
    with _RESERVE, store.write() as con:
        wait = _wait(con, keys, now)
        if wait > 0:
            return wait
        con.execute("DELETE FROM sign_in_failures WHERE failed_at < ?",
                    [_utc(now - THROTTLE_WINDOW_S)])
        con.executemany("INSERT INTO sign_in_failures VALUES (?, ?)",
                        [[k, _utc(now)] for k in keys])
    return 0.0


def sign_in_annotator(store: Store, worker_id: str) -> Principal:
    return accounts.sign_in_annotator(store, worker_id)


def sign_in_curator(store: Store, name: str, password: str, client: str | Source | None = None,
                    now: float | None = None) -> Principal:
    """A curator principal, or SignInError; throttled per account and per source (see above).

    `client` is a `Source` (or just the tab's session id). A broken secrets folder is a
    SignInError too, with `SecretsError.public` (the file from the store, and the fix), and the
    attempt is not counted: it checked no password.
    """
    now = time.time() if now is None else now
    try:
        keys = _keys(store, name, _source(client), now)
        wait = _reserve(store, keys, now)
        if wait > 0:
            raise SignInError(f"too many failed sign-ins for this name or from this browser: "
                              f"try again in {math.ceil(wait)} s")
        try:
            principal = accounts.sign_in_curator(store, name, password)
        except credentials.SecretsError:
            with _RESERVE, store.write() as con:
                con.execute("DELETE FROM sign_in_failures WHERE key IN (SELECT unnest(?)) AND "
                            "failed_at = ?", [list(keys), _utc(now)])
            raise
    except credentials.SecretsError as exc:
        raise SignInError(exc.public) from None
    with _RESERVE, store.write() as con:  # a correct password: its keys start afresh
        con.execute("DELETE FROM sign_in_failures WHERE key IN (SELECT unnest(?))", [list(keys)])
    return principal


def check_not_banned(store: Store, principal: Principal) -> None:
    """PermissionError if an annotator was banned after signing in (every page checks).

    Read from the app's kept view of store.duckdb (`liveview.current`, re-read whenever the file
    changed and is free), not from the file itself: every request of every annotator passes
    here, and while a snapshot or an import holds store.duckdb a direct read waits for it. A ban
    therefore takes effect on the first request after store.duckdb is free again; submissions
    check the same view, so nothing a banned worker sends after that is stored."""
    if principal.is_curator:
        return
    from app.services import liveview
    if principal.annotator_id in liveview.current(store).bans:
        raise PermissionError(f"worker {principal.annotator_id!r} has been banned from this "
                              f"project and can no longer annotate")


def check_curator(store: Store, principal: Principal | None) -> None:
    """PermissionError unless `principal` is a curator now (pages call it before anything)."""
    with store.read() as con:
        require_curator(con, principal)
