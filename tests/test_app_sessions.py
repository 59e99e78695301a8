"""Issue 29.1 without a browser: session tokens, the sign-in throttle, bans at sign-in, drafts,
skips and broken reports, editing the last answer, the curator's queue and the Audit sentences
(services directly, and the real page scripts through AppTest)."""
from __future__ import annotations

import os
import stat

import pytest

from app.services import annotation, auditing, curation, sessions, signin
from conftest import APP_CURATOR, APP_PASSWORD
from dataset.core import accounts
from dataset.core.accounts import SIGN_IN_REFUSED, Principal, SignInError
from dataset.core.schema import get_class
from test_app_pages import TEXT, click, page, texts

CURATOR = Principal(APP_CURATOR, "curator")


# ------------------------------------------------------------------------------ sessions

def test_a_session_token_signs_in_until_it_expires_or_ends(app_store):
    w = signin.sign_in_annotator(app_store, "S1")
    s = sessions.start_session(app_store, w, hours=1, now=1_000_000.0)
    assert sessions.resume_session(app_store, s.token, now=1_000_100.0).principal == w
    sid, expires, sig = s.token.split(".")
    bad = [f"{sid}.{expires}.{sig[:-1]}{'0' if sig[-1] != '0' else '1'}",  # signature
           f"{sid}.{int(expires) + 3600}.{sig}",                           # a longer life
           f"{'A' * 24}.{expires}.{sig}",                                  # someone else's id
           "", "not-a-token", s.token + "x", "../" * 40]
    for token in bad:
        with pytest.raises(sessions.SessionRefused):
            sessions.resume_session(app_store, token, now=1_000_100.0)
    with pytest.raises(sessions.SessionRefused, match="expired"):
        sessions.resume_session(app_store, s.token, now=1_000_000.0 + 3601)
    assert sessions.end_session(app_store, s.token, now=1_000_100.0)
    with pytest.raises(sessions.SessionRefused, match="signed out"):
        sessions.resume_session(app_store, s.token, now=1_000_100.0)


def test_a_session_of_a_worker_banned_meanwhile_is_refused(app_store):
    w = signin.sign_in_annotator(app_store, "S2")
    s = sessions.start_session(app_store, w)
    accounts.ban(app_store, CURATOR, "S2", "straight-lining")
    with pytest.raises(sessions.SessionRefused, match="banned"):
        sessions.resume_session(app_store, s.token)


def test_the_signing_key_is_out_of_the_sql_consoles_reach(app_store):
    from app.services.console import run_query
    s = sessions.start_session(app_store, signin.sign_in_annotator(app_store, "S3"))
    key = app_store.root / "secrets" / "session.key"
    info = os.lstat(key)
    assert stat.S_ISREG(info.st_mode) and info.st_size == 32 and stat.S_IMODE(info.st_mode) == 0o600
    assert accounts.session_key(app_store) == key.read_bytes()  # one key, made once
    # the sessions table (the live store's, issue 38) holds no token: without the key none
    # can be made from it
    import sqlite3
    con = sqlite3.connect(app_store.root / "live.sqlite")
    rows = con.execute("SELECT * FROM sessions").fetchall()
    con.close()
    assert s.session_id in {r[0] for r in rows} and s.token not in repr(rows)
    for sql in (f"SELECT * FROM read_blob('{key}')", f"SELECT * FROM read_text('{key}')",
                "SELECT * FROM read_blob('secrets/session.key')"):
        with pytest.raises(Exception):
            run_query(app_store, sql)


def test_a_broken_key_file_is_refused_not_used(app_store):
    folder = app_store.root / "secrets"
    folder.mkdir(exist_ok=True)
    (folder / "session.key").write_bytes(b"short")
    with pytest.raises(PermissionError, match="plain file of 32 bytes"):
        accounts.session_key(app_store)


# ----------------------------------------------------------------------- sign-in rules

def test_a_banned_worker_is_refused_at_sign_in(app_store):
    signin.sign_in_annotator(app_store, "B1")
    accounts.ban(app_store, CURATOR, "B1", "copied descriptions")
    with pytest.raises(SignInError, match="banned"):
        signin.sign_in_annotator(app_store, "B1")
    at = page("Home")
    at.text_input[0].input("B1")
    at = click(at, "Sign in")
    assert "principal" not in at.session_state and "banned" in at.error[0].value


def test_a_worker_banned_while_signed_in_is_refused_on_the_next_page(app_store):
    w = signin.sign_in_annotator(app_store, "B2")
    at = page("1_Annotate", w)
    assert at.radio
    accounts.ban(app_store, CURATOR, "B2", "straight-lining")
    for name in ("1_Annotate", "4_Human_baseline", "6_Ground"):
        at = page(name, w)
        assert any("has been banned" in e.value for e in at.error) and not at.radio, name


def test_fifteen_wrong_passwords_in_twelve_seconds_meet_a_lockout(app_store):
    t0 = 2_000_000.0
    messages = []
    for i in range(15):
        with pytest.raises(SignInError) as exc:
            signin.sign_in_curator(app_store, APP_CURATOR, f"wrong-password-{i}", now=t0 + 0.8 * i)
        messages.append(str(exc.value))
    assert messages[:signin.THROTTLE_FREE] == [SIGN_IN_REFUSED] * signin.THROTTLE_FREE
    assert all(m.startswith("too many failed sign-ins") for m in messages[signin.THROTTLE_FREE:])
    # the right password is refused too while the wait runs, and the wait is stored server-side
    with pytest.raises(SignInError, match="too many failed"):
        signin.sign_in_curator(app_store, APP_CURATOR, APP_PASSWORD, now=t0 + 13)
    wait = signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR)], now=t0 + 13)
    assert signin.THROTTLE_BASE_S - 14 < wait <= signin.THROTTLE_BASE_S
    # ... an unknown name is throttled the same way (nothing tells which names exist)
    for i in range(6):
        with pytest.raises(SignInError) as exc:
            signin.sign_in_curator(app_store, "nobody", "whatever-pw", now=t0 + i)
    assert str(exc.value).startswith("too many failed sign-ins")
    # after the wait, the right password works and clears the name's failures
    assert signin.sign_in_curator(app_store, APP_CURATOR, APP_PASSWORD, now=t0 + 60) == CURATOR
    assert signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR)], now=t0 + 60) == 0


def test_each_further_failure_doubles_the_wait(app_store):
    t = 3_000_000.0
    for _ in range(signin.THROTTLE_FREE):
        with pytest.raises(SignInError):
            signin.sign_in_curator(app_store, APP_CURATOR, "wrong-password", now=t)
    waits = []
    for _ in range(3):
        w = signin.throttle_wait(app_store, [accounts.throttle_key(APP_CURATOR)], now=t)
        waits.append(round(w))
        t += w + 0.01
        with pytest.raises(SignInError, match="^" + SIGN_IN_REFUSED):
            signin.sign_in_curator(app_store, APP_CURATOR, "wrong-password", now=t)
    assert waits == [30, 60, 120]


def test_one_browser_session_trying_many_names_is_throttled(app_store):
    t = 4_000_000.0
    for i in range(signin.THROTTLE_FREE):
        with pytest.raises(SignInError, match="^" + SIGN_IN_REFUSED):
            signin.sign_in_curator(app_store, f"name{i}", "wrong-password", client="session:x",
                                   now=t + i)
    with pytest.raises(SignInError, match="too many failed"):
        signin.sign_in_curator(app_store, APP_CURATOR, APP_PASSWORD, client="session:x", now=t + 6)
    # another browser (its own address: without one, all share the source key ip:unknown)
    assert signin.sign_in_curator(app_store, APP_CURATOR, APP_PASSWORD,
                                  client=signin.Source(session="session:y", address="192.0.2.9"),
                                  now=t + 6) == CURATOR


def test_home_throttles_curator_sign_in(app_store):
    errors = []
    for i in range(signin.THROTTLE_FREE + 1):
        at = page("Home")
        at.text_input[1].input(APP_CURATOR)
        at.text_input[2].input(f"wrong-password-{i}")
        at = [b for b in at.button if b.label == "Sign in"][1].click().run()
        errors.append(at.error[0].value)
    assert errors[-1].startswith("too many failed sign-ins") and errors[0] == SIGN_IN_REFUSED
    assert str(app_store.root) not in texts(at)  # Home no longer shows the server's store path


# --------------------------------------------------------------------- annotate services

def test_a_draft_comes_back_after_a_reload_and_goes_with_the_submission(app_store):
    w = signin.sign_in_annotator(app_store, "D1")
    at = page("1_Annotate", w)
    a = at.session_state["assignment"]
    cls = get_class(a.class_name)
    at.radio[0].set_value(cls.attributes[0].labels[1]).run()
    at.text_area[0].input(TEXT).run()
    again = page("1_Annotate", w)  # a new session of the same person: the same form
    b = again.session_state["assignment"]
    assert (b.object_id, b.token) == (a.object_id, a.token)
    assert again.radio[0].value == cls.attributes[0].labels[1] and again.radio[1].value is None
    assert again.text_area[0].value == TEXT
    for r, x in zip(again.radio, cls.attributes):
        r.set_value(x.labels[2])
    again = click(again, "Submit")
    assert "Stored — thank you." in [s.value for s in again.success]
    assert annotation.open_draft(app_store, "D1")[0].object_id != a.object_id  # the next one


def test_skip_and_broken_reports_leave_the_queue_and_flag_for_curators(app_store):
    w = signin.sign_in_annotator(app_store, "K1")
    a = annotation.new_assignment(app_store, w)
    annotation.skip_object(app_store, w, a, "skip")
    b = annotation.new_assignment(app_store, w)
    assert b.object_id != a.object_id
    annotation.skip_object(app_store, w, b, "broken", "the wheels are missing")
    c = annotation.new_assignment(app_store, w)
    assert c.object_id not in (a.object_id, b.object_id)
    # reports land in the live store and move into store.duckdb (where curation reads them)
    # at once when the file is free, else soon after from the background mover: wait for it
    annotation.flush(app_store)
    flagged = curation.curation_queue(app_store, flag="flagged")
    assert b.object_id in set(flagged["object_id"]) and a.object_id not in set(flagged["object_id"])
    checks = curation.object_checks(app_store, b.object_id)
    row = checks[checks["check_name"] == annotation.BROKEN_CHECK].iloc[0]
    assert row["flagged"] and "the wheels are missing" in row["reason"] and row["score"] == 1
    # a second worker's report counts; a decision takes it off the flagged list
    v = signin.sign_in_annotator(app_store, "K2")
    annotation.skip_object(app_store, v, annotation.Assignment(b.object_id, b.class_name,
                                                               "app-" + "0" * 24, 0.0), "broken")
    annotation.flush(app_store)
    checks = curation.object_checks(app_store, b.object_id)
    assert checks.loc[checks["check_name"] == annotation.BROKEN_CHECK, "score"].iloc[0] == 2
    curation.decide(app_store, CURATOR, [b.object_id], "accepted", "the mesh is fine")
    assert b.object_id not in set(curation.curation_queue(app_store, flag="flagged")["object_id"])
    assert b.object_id in set(curation.curation_queue(app_store, flag="not flagged")["object_id"])
    with pytest.raises(ValueError, match="kind must be"):
        annotation.skip_object(app_store, w, c, "later")


def test_the_last_answer_can_be_changed_and_only_the_last(app_store):
    w = signin.sign_in_annotator(app_store, "E1")
    first = annotation.new_assignment(app_store, w)
    cls = get_class(first.class_name)
    annotation.submit_annotation(app_store, w, first, {x.name: x.labels[0] for x in cls.attributes},
                                 TEXT)
    second = annotation.new_assignment(app_store, w)
    cls2 = get_class(second.class_name)
    annotation.submit_annotation(app_store, w, second,
                                 {x.name: x.labels[0] for x in cls2.attributes}, TEXT)
    new = {x.name: x.labels[4] for x in cls2.attributes}
    r = annotation.edit_last_response(app_store, w, second.token, new, TEXT + " and a tall back")
    assert r.stored
    got = annotation.last_response(app_store, "E1")
    assert got["answers"] == new and got["text"] == TEXT + " and a tall back"
    refused = annotation.edit_last_response(app_store, w, first.token, new, TEXT)
    assert not refused.stored and "latest" in refused.errors["form"]
    other = signin.sign_in_annotator(app_store, "E2")
    assert not annotation.edit_last_response(app_store, other, second.token, new, TEXT).stored
    bad = annotation.edit_last_response(app_store, w, second.token, {}, "short")
    assert not bad.stored and len(bad.errors) == 7


def test_placeholders_and_instructions_are_per_class():
    guides = {name: annotation.class_guide(name) for name in ("couch", "car", "airplane")}
    assert len({g for g, _ in guides.values()}) == len({p for _, p in guides.values()}) == 3
    assert "cushion" in guides["couch"][1] and "cushion" not in guides["car"][1] + guides["airplane"][1]
    with pytest.raises(KeyError):
        annotation.class_guide("boat")


# -------------------------------------------------------------------------- curator pages

def test_curate_has_no_default_decision_and_moves_to_the_next_object(app_store):
    at = page("2_Curate", CURATOR)
    assert at.radio(key="one_status").value is None and at.radio(key="bulk_status").value is None
    ids = list(at.dataframe[0].value["object_id"])
    first = at.selectbox(key="curate_object").value
    at = click(at, "Record decision")
    assert any("choose a decision" in e.value for e in at.error)
    at.radio(key="one_status").set_value("accepted")
    at = click(at, "Record decision")
    assert f"{first}: accepted" in [s.value for s in at.success]
    assert at.selectbox(key="curate_object").value == ids[ids.index(first) + 1]
    assert at.radio(key="one_status").value is None  # the next decision starts empty


def test_audit_shows_the_sentences(app_store):
    at = page("3_Audit", CURATOR)
    table = at.dataframe[-1].value
    assert {"object_id", "annotator_id", "text", "banned"} <= set(table.columns)
    assert len(table) == min(auditing.MAX_SENTENCES, len(app_store.df("SELECT 1 FROM sentences")))
    who = table["annotator_id"].iloc[0]
    at.text_input(key="audit_writer").input(who).run()
    assert set(at.dataframe[-1].value["annotator_id"]) == {who}
    with pytest.raises(PermissionError):
        auditing.sentences(app_store, Principal("W1", "annotator"))


def test_annotate_shows_real_examples_of_each_scales_ends(app_store):
    w = signin.sign_in_annotator(app_store, "X1")
    at = page("1_Annotate", w)
    assert len(at.image) == 1  # examples only on request
    at.toggle(key="annotate_examples").set_value(True)
    at.run()
    cls = get_class(at.session_state["assignment"].class_name)
    assert len(at.image) == 1 + 2 * len(cls.attributes)
    ends = annotation.pole_examples(app_store, cls.name)
    means = app_store.df("SELECT attribute, object_id, avg(value) AS v FROM ratings GROUP BY ALL")
    mean = {(r.attribute, r.object_id): r.v for r in means.itertuples()}
    for attr in cls.attributes:
        low, high = ends[attr.name]
        assert mean[(attr.name, low)] < mean[(attr.name, high)]
    shown = [str(c) for im in at.image for c in (im.captions or [])]
    first = cls.attributes[0]
    low, high = ends[first.name]
    assert any(f"{first.labels[0]} ({low})" in s for s in shown)
    assert any(f"{first.labels[-1]} ({high})" in s for s in shown)


def test_the_session_target_comes_from_the_address(app_store):
    from streamlit.testing.v1 import AppTest

    from conftest import REPO
    w = signin.sign_in_annotator(app_store, "T1")
    shown = []
    for target in ("3", "0", "abc", "5000"):
        at = AppTest.from_file(str(REPO / "app" / "pages" / "1_Annotate.py"), default_timeout=60)
        at.session_state["principal"] = w
        at.query_params["target"] = target
        at.run()
        shown.append(at.get("progress")[0].proto.text)
    assert shown == ["0 of 3 this session"] + ["0 of 20 this session"] * 3  # bad values: 20
