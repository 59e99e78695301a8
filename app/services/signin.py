"""Sign-in: annotators by worker id, curators by password (`dataset.core.accounts` decides),
and the curator sign-in's throttle.

Throttle: every failed curator sign-in is stored (`sign_in_failures`, on the server, so a new
tab or a reload does not reset it) under the name tried and under the browser session that
tried it. After `THROTTLE_FREE` failures of one key within `THROTTLE_WINDOW_S`, the next
attempt must wait `THROTTLE_BASE_S` seconds, doubling with each further failure up to
`THROTTLE_MAX_S`; while it waits, the attempt is refused before the password is even checked,
with the same message for a known and an unknown name. A success clears the name's failures.
"""
from __future__ import annotations

import math
import time
from collections.abc import Sequence
from datetime import datetime, timedelta, timezone

from dataset.core import accounts
from dataset.core.accounts import Principal, SignInError, require_curator
from dataset.core.store import Store

__all__ = ["Principal", "SignInError", "sign_in_annotator", "sign_in_curator", "check_curator",
           "throttle_wait"]

THROTTLE_FREE = 5
THROTTLE_WINDOW_S = 15 * 60
THROTTLE_BASE_S = 30.0
THROTTLE_MAX_S = 15 * 60.0


def _utc(ts: float) -> datetime:
    return datetime.fromtimestamp(ts, timezone.utc).replace(tzinfo=None)


def _keys(name: str, client: str | None) -> list[str]:
    keys = [f"name:{(name or '').strip().lower()[:64]}"]
    if client:
        keys.append(f"client:{str(client)[:128]}")
    return keys


def throttle_wait(store: Store, keys: Sequence[str], now: float | None = None) -> float:
    """Seconds before another curator sign-in may be tried under any of `keys` (0: now)."""
    now = time.time() if now is None else now
    since = _utc(now) - timedelta(seconds=THROTTLE_WINDOW_S)
    wait = 0.0
    with store.read() as con:
        for key in keys:
            n, last = con.execute("SELECT count(*), max(failed_at) FROM sign_in_failures "
                                  "WHERE key = ? AND failed_at > ?", [key, since]).fetchone()
            if n >= THROTTLE_FREE:
                pause = min(THROTTLE_BASE_S * 2 ** (n - THROTTLE_FREE), THROTTLE_MAX_S)
                wait = max(wait, pause - (_utc(now) - last).total_seconds())
    return max(0.0, wait)


def sign_in_annotator(store: Store, worker_id: str) -> Principal:
    return accounts.sign_in_annotator(store, worker_id)


def sign_in_curator(store: Store, name: str, password: str, client: str | None = None,
                    now: float | None = None) -> Principal:
    """A curator principal, or SignInError; throttled per name and per `client` (see above)."""
    now = time.time() if now is None else now
    keys = _keys(name, client)
    wait = throttle_wait(store, keys, now)
    if wait > 0:
        raise SignInError(f"too many failed sign-ins for this name or from this browser: try "
                          f"again in {math.ceil(wait)} s")
    try:
        principal = accounts.sign_in_curator(store, name, password)
    except SignInError:
        with store.write() as con:
            con.execute("DELETE FROM sign_in_failures WHERE failed_at < ?",
                        [_utc(now - THROTTLE_WINDOW_S)])
            con.executemany("INSERT INTO sign_in_failures VALUES (?, ?)",
                            [[k, _utc(now)] for k in keys])
        raise
    with store.write() as con:
        con.execute("DELETE FROM sign_in_failures WHERE key = ?", [keys[0]])
    return principal


def check_not_banned(store: Store, principal: Principal) -> None:
    """PermissionError if an annotator was banned after signing in (every page checks)."""
    if principal.is_curator:
        return
    with store.read() as con:
        if accounts.is_banned(con, principal.annotator_id):
            raise PermissionError(f"worker {principal.annotator_id!r} has been banned from this "
                                  f"project and can no longer annotate")


def check_curator(store: Store, principal: Principal | None) -> None:
    """PermissionError unless `principal` is a curator now (pages call it before anything)."""
    with store.read() as con:
        require_curator(con, principal)
