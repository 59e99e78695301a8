"""Issue 38.3: a worker who reaches the session's target is told so plainly and given a
completion code the curator can verify (and a forged or altered one cannot); the page says how
long the rest will take, from this session's pace or the crowd's."""
from __future__ import annotations

from datetime import datetime, timedelta

import pytest
from streamlit.testing.v1 import AppTest

from app import services, ui
from app.services import completion, sessions
from conftest import REPO, run_cli
from dataset.core import completion as codes
from dataset.core.schema import get_class

TEXT = "a wide couch with thick rolled arms and a low straight back"
SID = "abcdefghijklmnopqrstuvwx"


def test_a_genuine_code_verifies_and_an_altered_or_forged_one_does_not(app_store):
    root = app_store.root
    code = codes.completion_code(root, "W-1.a", SID, 20)
    assert codes.completion_code(root, "W-1.a", SID, 20) == code    # a reload: the same code
    got = codes.verify_code(root, f"  {code[:-20]}{code[-20:].upper()}\n")  # a paste, MAC in caps
    assert got == codes.Completion("W-1.a", SID, 20)
    key = root / "secrets" / codes.KEY_FILE
    assert key.stat().st_size == 32 and key.stat().st_mode & 0o777 == 0o600
    worker, sid, target, mac = code.split(":")
    flipped = mac[:-1] + ("0" if mac[-1] != "0" else "1")
    for bad in (f"W-1.b:{sid}:{target}:{mac}",            # another worker's id
                f"{worker}:{sid}:21:{mac}",                 # a bigger target
                f"{worker}:{sid[:-1]}y:{target}:{mac}",     # another session
                f"{worker}:{sid}:{target}:{flipped}",       # one digit of the MAC
                f"{worker}:{sid}:{target}:{'0' * 20}"):     # made up
        with pytest.raises(codes.CodeRefused, match="does not verify"):
            codes.verify_code(root, bad)
    for malformed in ("", "W1", f"{code}:x", f"{worker}:{sid}:0:{mac}", f"{worker}:{sid}:{target}"):
        with pytest.raises(codes.CodeRefused, match="is not a completion code"):
            codes.verify_code(root, malformed)
    other = app_store.root.parent / "other-store"                   # a store that never issued one
    other.mkdir()
    with pytest.raises(codes.CodeRefused, match="no completion key"):
        codes.verify_code(other, code)
    assert not (other / "secrets" / codes.KEY_FILE).exists()        # and none was made by asking
    with pytest.raises(ValueError, match="target"):
        codes.completion_code(root, "W1", SID, 0)


def test_curator_verify_code_on_the_command_line(app_store):
    code = codes.completion_code(app_store.root, "W7", SID, 5)
    ok = run_cli("dataset", "curator", "verify-code", code, store=app_store)
    assert ok.returncode == 0, ok.stderr
    assert f"verified: worker W7 reached the target of 5 responses in session {SID}" in ok.stdout
    bad = run_cli("dataset", "curator", "verify-code", code.replace(":5:", ":9:"), store=app_store)
    assert bad.returncode == 2 and "does not verify" in bad.stderr and "Traceback" not in bad.stderr
    assert "verified" not in bad.stdout


def test_the_completion_key_is_out_of_the_sql_consoles_reach(app_store):
    codes.completion_code(app_store.root, "W7", SID, 5)
    path = app_store.root / "secrets" / codes.KEY_FILE
    secret = path.read_bytes().hex()
    for sql in (f"SELECT hex(content) FROM read_blob('{path}')",
                f"SELECT * FROM read_parquet('secrets/{codes.KEY_FILE}')"):
        proc = run_cli("dataset", "sql", sql, store=app_store)
        assert proc.returncode != 0 and secret not in (proc.stdout + proc.stderr).lower(), sql


def test_the_estimate_uses_this_sessions_pace_once_it_has_three_else_the_crowds():
    crowd = [60.0, 90.0, 120.0, 30.0, 7200.0]                        # a lunch break left out
    e = completion.estimate([40.0, 50.0], crowd, 10)
    assert (e.source, e.per_object, e.minutes) == ("other annotators", 75.0, 13)
    e = completion.estimate([40.0, 50.0, 60.0], crowd, 10)
    assert (e.source, e.per_object, e.minutes) == ("this session", 50.0, 8)   # 8.3 min
    assert e.text().startswith("About 8 min for the remaining 10 objects")
    assert completion.estimate([20.0] * 3, [], 1).text().startswith(
        "About 1 min for the remaining object")
    assert completion.estimate([], [], 5) is None                    # nothing measured yet
    assert completion.estimate([40.0] * 5, crowd, 0) is None         # nothing left


def test_the_session_estimate_reads_the_stores_times(app_store):
    import time

    from app.services import annotation
    w = services.sign_in_annotator(app_store, "W1")
    since = datetime.utcnow() - timedelta(minutes=1)   # the session's start, UTC as stored
    old = datetime(2026, 1, 1, 12, 0)                    # the crowd's, from before the live store
    with app_store.write() as con:
        con.executemany("INSERT INTO response_times VALUES (?, ?, ?, ?, ?, ?)",
                        [(f"r{i}", "crowd", f"o{i}", old, old, 100.0) for i in range(5)])

    def submit_one() -> None:   # a real submission, 20 s after its form was shown
        a = annotation.new_assignment(app_store, w)
        a.shown_at = time.time() - 20
        answers = {x.name: x.labels[2] for x in get_class(a.class_name).attributes}
        assert annotation.submit_annotation(app_store, w, a, answers, TEXT).stored

    submit_one()
    submit_one()
    e = completion.session_estimate(app_store, "W1", since, 6)    # two of its own: the crowd's
    assert (e.source, e.minutes, e.per_object) == ("other annotators", 10, 100.0)
    submit_one()
    e = completion.session_estimate(app_store, "W1", since, 6)    # three: its own pace
    assert e.source == "this session" and 20 <= e.per_object < 25 and e.minutes == 2
    assert completion.session_estimate(app_store, "W1", None, 6).source == "other annotators"


def _annotate(app_store, session, target: int) -> AppTest:
    at = AppTest.from_file(str(REPO / "app" / "pages" / "1_Annotate.py"), default_timeout=60)
    at.session_state[ui.PRINCIPAL], at.session_state[ui.SESSION] = session.principal, session
    at.query_params["target"] = str(target)
    at = at.run()
    assert not at.exception, [e.value for e in at.exception]
    return at


def _submit(at: AppTest) -> AppTest:
    a = at.session_state["assignment"]
    for r, x in zip(at.radio, get_class(a.class_name).attributes):
        r.set_value(x.labels[2])
    at.text_area[0].input(TEXT)
    at = [b for b in at.button if b.label == "Submit"][0].click().run()
    assert not at.exception, [e.value for e in at.exception]
    return at


def test_the_page_says_the_target_is_reached_and_gives_a_code_that_verifies(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    session = sessions.start_session(app_store, w)
    at = _annotate(app_store, session, 2)
    assert "0 of 2 this session" in at.get("progress")[0].proto.text
    assert not at.code and not at.success
    at = _submit(at)
    at = _submit(at)
    bar = at.get("progress")[0].proto.text
    assert "2 rated this session — the target of 2 is reached" in bar and "3 of 2" not in bar
    said = at.success[0].value
    assert said.startswith("You have rated 2 of 2 — the target is reached") and \
        "completion code" in said and "close the tab" in said
    code = at.code[0].value
    assert codes.verify_code(app_store.root, code) == codes.Completion("W1", session.session_id, 2)
    at = _submit(at)                                                 # one more: said, not silent
    assert "3 rated this session — the target of 2 is reached (1 more than the target)" in \
        at.get("progress")[0].proto.text
    assert at.success[0].value.startswith("You have rated 2 of 2 (and 1 more) — the target is "
                                          "reached") and at.code[0].value == code


def test_the_page_shows_the_time_left_before_the_target(app_store):
    with app_store.write() as con:
        con.execute("INSERT INTO response_times VALUES ('r1', 'crowd', 'o1', now(), now(), 90.0)")
    w = services.sign_in_annotator(app_store, "W2")
    at = _annotate(app_store, sessions.start_session(app_store, w), 4)
    assert any(c.value.startswith("About 6 min for the remaining 4 objects (a median of 90 s per "
                                  "object, from other annotators)") for c in at.caption)


def test_the_curate_page_verifies_a_code(app_store):
    from conftest import APP_CURATOR
    code = codes.completion_code(app_store.root, "W7", SID, 5)
    at = AppTest.from_file(str(REPO / "app" / "pages" / "2_Curate.py"), default_timeout=60)
    at.session_state[ui.PRINCIPAL] = services.Principal(APP_CURATOR, "curator")
    at = at.run()
    for pasted, expected in ((code, "Verified: worker W7 reached the target of 5"),
                             (code.replace("W7:", "W8:"), "Not verified: the code for worker W8")):
        box = [t for t in at.text_input if t.label == "Completion code"][0]
        box.input(pasted)
        at = [b for b in at.button if b.label == "Verify"][0].click().run()
        assert not at.exception, [e.value for e in at.exception]
        shown = [m.value for m in (*at.success, *at.error)]
        assert any(m.startswith(expected) for m in shown), shown
    with pytest.raises(PermissionError):
        completion.verify_for_curator(app_store, services.sign_in_annotator(app_store, "W7"), code)
