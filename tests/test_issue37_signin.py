"""Issue 37, points 3, 4 and 11: a sign-in throttle that holds under concurrency, keys on the
exact id, never locks the real curator out, can be cleared from the command line; and session
tokens that only their exact signed form can use or end."""
from __future__ import annotations

import threading

import pytest

from app.services import sessions, signin
from app.services.signin import Source
from conftest import APP_CURATOR, APP_PASSWORD, run_cli
from dataset.core import accounts
from dataset.core.accounts import SIGN_IN_REFUSED, Principal, SignInError

CURATOR = Principal(APP_CURATOR, "curator")
TOO_MANY = "too many failed sign-ins"
EVIL, HOME = "203.0.113.66", "198.51.100.1"   # the guesser's address and the curator's


def _try(store, name, password, client, now):
    """'ok', 'checked' (the password was checked and was wrong) or 'throttled' (not checked)."""
    try:
        signin.sign_in_curator(store, name, password, client=client, now=now)
    except SignInError as exc:
        assert str(exc) == SIGN_IN_REFUSED or str(exc).startswith(TOO_MANY), str(exc)
        return "checked" if str(exc) == SIGN_IN_REFUSED else "throttled"
    return "ok"


# ------------------------------------------------------------------------------- point 3

def test_37_3_sixteen_concurrent_attempts_check_at_most_five_passwords(app_store):
    """Each attempt from its own fresh tab, all at once: the count is reserved before scrypt,
    so no two attempts read the same count (the old code checked 14 of 16)."""
    results: list[str] = []
    start = threading.Barrier(16)

    def attempt(i: int) -> None:
        start.wait()
        results.append(_try(app_store, APP_CURATOR, f"wrong-password-{i}",
                            Source(session=f"session:tab-{i}"), now=5_000_000.0))

    threads = [threading.Thread(target=attempt, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert len(results) == 16
    assert results.count("checked") == signin.THROTTLE_FREE, results
    assert results.count("throttled") == 16 - signin.THROTTLE_FREE


def test_37_3_one_address_in_many_tabs_is_throttled_across_tabs(app_store):
    """The tab's session id is new in every tab; the address is not."""
    t = 5_100_000.0
    got = [_try(app_store, f"name{i}", "wrong-password", Source(session=f"tab-{i}",
                                                                address="203.0.113.7"), t + i)
           for i in range(signin.THROTTLE_FREE + 1)]
    assert got == ["checked"] * signin.THROTTLE_FREE + ["throttled"]


def test_37_3_no_address_is_one_source_not_none(app_store):
    """Streamlit gives no address for 127.0.0.1 and ::1 (a reverse proxy on the same host):
    before, 20 new names from 20 new tabs without an address had all 20 passwords checked.
    They now share one source key, so its bound of THROTTLE_FREE checked attempts holds."""
    t = 5_200_000.0
    got = [_try(app_store, f"nobody{i}", "wrong-password",
                Source(session=f"session:tab-{i}", address=None), t + i) for i in range(20)]
    assert got == ["checked"] * signin.THROTTLE_FREE + ["throttled"] * (20 - signin.THROTTLE_FREE)
    assert signin.throttle_wait(app_store, [signin.UNKNOWN_SOURCE], now=t + 20) > 0
    # a client with an address is a source of its own; the curator's device cookie still gets in
    assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="s", address="198.51.100.2"),
                t + 21) == "ok"
    device = signin.device_token(app_store, APP_CURATOR, now=t)
    assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="s2", device=device),
                t + 22) == "ok"


# ------------------------------------------------------------------------------- point 4

def test_37_4_failures_on_ALICE_do_not_slow_alice_or_Alice(app_store):
    accounts.add_curator(app_store, "Alice", "another-good-password")
    t = 6_000_000.0
    for i in range(10):  # the non-existent upper-case name, from fresh tabs
        _try(app_store, APP_CURATOR.upper(), "wrong-password",
             Source(session=f"x{i}", address=EVIL), t + i)
    assert signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR.upper())],
                                now=t + 10) > 0
    assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="real", address=HOME),
                t + 11) == "ok"
    assert _try(app_store, "Alice", "another-good-password", Source(session="real2", address=HOME),
                t + 12) == "ok"


def test_37_4_an_attacker_failing_as_each_wait_ends_never_locks_the_curator_out(app_store):
    """The issue's attack: 82 one-minute checks over 81 minutes while someone fails from fresh
    tabs whenever the account's wait ends. The curator's own browser (the device cookie the app
    set at an earlier sign-in) gets in every time; the attacker stays slowed meanwhile."""
    t0 = 7_000_000.0
    device = signin.device_token(app_store, APP_CURATOR, now=t0)
    attacker_checked = 0
    tab = 0
    for minute in range(82):
        now = t0 + 60 * minute
        while True:  # the attacker tries until refused unchecked
            tab += 1
            got = _try(app_store, APP_CURATOR, f"guess-{tab}", Source(session=f"evil-{tab}"), now)
            if got != "checked":
                break
            attacker_checked += 1
        assert _try(app_store, APP_CURATOR, APP_PASSWORD,
                    Source(session=f"curator-tab-{minute}", device=device), now + 1) == "ok", minute
    # capped exponential backoff: 5 free, then 30 s, 60 s, ... at most one per 15 minutes
    assert attacker_checked <= signin.THROTTLE_FREE + 5 + 81 * 60 // signin.THROTTLE_MAX_S + 1
    # ... and the account (for browsers without the cookie) is still slowed
    assert signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR)],
                                now=t0 + 60 * 81 + 2) > 0
    # a device token is the curator's own: not another curator's, not forged, not expired
    for bad in (device.replace(APP_CURATOR, "Alice", 1), device[:-1] + ("1" if device[-1] == "0" else "0"),
                signin.device_token(app_store, APP_CURATOR, now=t0 - 100 * 86400)):
        assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="new", device=bad),
                    t0 + 60 * 81 + 2) == "throttled"


def test_37_4_no_wait_grows_past_the_cap_and_the_right_password_then_works(app_store):
    t = 8_000_000.0
    for i in range(40):
        _try(app_store, APP_CURATOR, "wrong-password", Source(session=f"e{i}"), t)
        t += signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR)], now=t) + 0.01
    assert signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR)], now=t - 0.01) \
        <= signin.THROTTLE_MAX_S
    assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="real"), t) == "ok"


def test_37_4_curator_unlock_clears_the_accounts_count(app_store):
    t = 9_000_000.0
    for i in range(signin.THROTTLE_FREE + 2):
        _try(app_store, APP_CURATOR, "wrong-password", Source(session=f"e{i}", address=EVIL), t)
    assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="real", address=HOME),
                t + 1) == "throttled"
    proc = run_cli("dataset", "curator", "unlock", APP_CURATOR, store=app_store)
    assert proc.returncode == 0, proc.stderr
    assert "forgotten" in proc.stdout
    assert _try(app_store, APP_CURATOR, APP_PASSWORD, Source(session="real", address=HOME),
                t + 2) == "ok"
    proc = run_cli("dataset", "curator", "unlock", "nobody", store=app_store)
    assert proc.returncode == 2 and "not a curator" in proc.stderr and "Traceback" not in proc.stderr


# ------------------------------------------------------------------------------ point 11

def test_37_11_a_session_id_alone_or_a_forged_token_does_not_end_a_session(app_store):
    w = signin.sign_in_annotator(app_store, "E1")
    s = sessions.start_session(app_store, w)
    sid, expires, sig = s.token.split(".")
    for forged in (f"{sid}.{expires}.{'0' * 64}", f"{sid}.{int(expires) + 1}.{sig}", sid,
                   f"{sid}.0{expires}.{sig}", s.token + "\n"):
        assert not sessions.end_session(app_store, forged), forged
    assert sessions.resume_session(app_store, s.token).principal == w  # still signed in
    assert sessions.end_session(app_store, s.token)


def test_37_11_only_the_canonical_token_resumes(app_store):
    s = sessions.start_session(app_store, signin.sign_in_annotator(app_store, "E2"))
    sid, expires, sig = s.token.split(".")
    for variant in (f"{sid}.0{expires}.{sig}", f"{sid}.00{expires}.{sig}", s.token + "\n",
                    " " + s.token, s.token.upper()):
        with pytest.raises(sessions.SessionRefused):
            sessions.resume_session(app_store, variant)
    assert sessions.resume_session(app_store, s.token).session_id == sid
