"""Issue 38.1: the app's writes go to the live store and never wait for store.duckdb's writer;
one mover takes them on, idempotently, and a snapshot holds every answer submitted before it.

Real components throughout: a real store.duckdb held by a real second process, the real
SQLite file, the mover run as `python -m dataset move-live` and killed with SIGKILL."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from app import services
from app.services import annotation, liveview, sessions
from conftest import REPO
from dataset.core import mover
from dataset.core.live import LiveStoreError, live_store
from dataset.core.schema import get_class

TEXT = "a wide couch with thick rolled arms and a low straight back"

HOLD = """
import sys, time, duckdb
# as a snapshot would, wait for the store: this test's own process may still be closing its
# connection (the app's mover thread after sign-in), and DuckDB refuses a second writer
for attempt in range(200):
    try:
        con = duckdb.connect(sys.argv[1])
        break
    except duckdb.IOException:
        time.sleep(0.05)
else:
    raise SystemExit("store.duckdb stayed locked for 10 s")
con.execute("BEGIN TRANSACTION")
con.execute("SELECT count(*) FROM objects").fetchall()
open(sys.argv[2], "w").close()
time.sleep(float(sys.argv[3]))
con.execute("COMMIT")
"""


@contextmanager
def writer_lock_held(store, seconds: float = 30.0):
    """store.duckdb held read-write, in a transaction, by another process (as `snapshot create`
    or `import-amt` hold it), for the block."""
    ready = Path(store.root) / ".held"
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(store.db_path), str(ready),
                             str(seconds)])
    try:
        deadline = time.monotonic() + 60
        while not ready.exists():
            assert proc.poll() is None, "the holding process died"
            assert time.monotonic() < deadline, "the holding process never got the file"
            time.sleep(0.05)
        yield proc
    finally:
        proc.kill()
        proc.wait()
        ready.unlink(missing_ok=True)


def answers_for(class_name: str, k: int = 0) -> dict[str, str]:
    return {a.name: a.labels[(i + k) % 5] for i, a in enumerate(get_class(class_name).attributes)}


def app_count(store) -> tuple[int, int, int]:
    """(app sentences, distinct response ids, distinct (worker, object)) in store.duckdb."""
    return store.rows("SELECT count(*), count(DISTINCT response_id), count(DISTINCT "
                      "(annotator_id, object_id)) FROM sentences WHERE batch = 'app'")[1][0]


def submit_pending(store, n: int, prefix: str = "L") -> list[str]:
    """n responses by n workers submitted while store.duckdb is held: all left pending."""
    workers = [services.sign_in_annotator(store, f"{prefix}{i}") for i in range(n)]
    forms = [annotation.new_assignment(store, w) for w in workers]
    with writer_lock_held(store):
        for w, a in zip(workers, forms):
            assert annotation.submit_annotation(store, w, a, answers_for(a.class_name), TEXT).stored
        assert live_store(store.root).pending()[0] == n
    mover.settle(store)
    return [a.token for a in forms]


def test_drafts_and_submissions_do_not_wait_for_a_held_writer_lock(app_store):
    w = services.sign_in_annotator(app_store, "W1")
    token = sessions.start_session(app_store, w).token
    first = annotation.new_assignment(app_store, w)
    before = app_count(app_store)[0]
    with writer_lock_held(app_store):
        t = time.perf_counter()
        assert sessions.resume_session(app_store, token).principal == w   # a reload
        cls = get_class(first.class_name)
        for i, attr in enumerate(cls.attributes):                           # six clicks
            assert annotation.save_draft(app_store, w, first, answers_for(cls.name) if i == 5
                                         else {attr.name: attr.labels[0]}, "half")
        got = annotation.open_draft(app_store, "W1")
        assert got is not None and got[0].token == first.token
        r = annotation.submit_annotation(app_store, w, first, answers_for(cls.name), TEXT)
        assert r.stored
        nxt = annotation.new_assignment(app_store, w)                       # the next object
        assert nxt is not None and nxt.object_id != first.object_id
        assert annotation.session_progress(app_store, "W1", sessions.resume_session(
            app_store, token).started) == 1
        assert annotation.annotation_progress(app_store, "W1")["submitted"] >= 1
        assert annotation.last_response(app_store, "W1")["response_id"] == first.token
        again = annotation.submit_annotation(app_store, w, first, answers_for(cls.name), TEXT)
        assert again.duplicate                                              # still once
        elapsed = time.perf_counter() - t
        assert elapsed < 5.0, f"the app waited {elapsed:.1f}s for store.duckdb's writer"
        assert live_store(app_store.root).pending() == (1, 0)
    annotation.flush(app_store)   # the lock is gone: the mover takes the answer on
    assert app_count(app_store) == (before + 1,) * 3
    assert live_store(app_store.root).pending() == (0, 0)


def test_the_annotate_page_draws_the_next_object_while_the_writer_lock_is_held(app_store):
    """The whole page, not just the services: signing-in checks, the turntable and the next
    object come from the kept view and cached blobs, so a snapshot holding store.duckdb delays
    none of it (before: the ban check and the turntable's and 3D view's reads waited up to
    120 s for the file, and every annotator's next object with them)."""
    from streamlit.testing.v1 import AppTest

    from app import ui
    w = services.sign_in_annotator(app_store, "P1")
    s = sessions.start_session(app_store, w)
    at = AppTest.from_file(str(REPO / "app" / "pages" / "1_Annotate.py"), default_timeout=60)
    at.session_state[ui.PRINCIPAL], at.session_state[ui.SESSION] = w, s
    at.run()
    assert not at.exception, [e.value for e in at.exception]
    with writer_lock_held(app_store, seconds=60):
        t = time.perf_counter()
        for _ in range(2):
            a = at.session_state["assignment"]
            for r, x in zip(at.radio, get_class(a.class_name).attributes):
                r.set_value(x.labels[1])
            at.text_area[0].input(TEXT)
            next(b for b in at.button if b.label == "Submit").click()
            at.run()
            assert not at.exception, [e.value for e in at.exception]
            assert "Stored — thank you." in [x.value for x in at.success]
            nxt = at.session_state["assignment"]
            assert nxt is not None and nxt.object_id != a.object_id
            assert len(at.image) == 1      # the next object's turntable, drawn
        elapsed = time.perf_counter() - t
        assert elapsed < 20.0, f"the page waited {elapsed:.1f}s for store.duckdb's writer"
        assert live_store(app_store.root).pending()[0] == 2
        # the turnable 3D view, asked for, is drawn from the kept view's mesh blob too
        next(x for x in at.toggle if x.label == "3D view you can turn").set_value(True)
        at.run()
        assert not at.exception and len(at.get("plotly_chart")) == 1
    annotation.flush(app_store)
    assert live_store(app_store.root).pending() == (0, 0)


def test_the_queue_counts_answers_not_yet_moved_and_never_serves_one_twice(app_store):
    w = services.sign_in_annotator(app_store, "Q1")
    seen = set()
    a = annotation.new_assignment(app_store, w)
    with writer_lock_held(app_store):
        for _ in range(4):
            assert a.object_id not in seen
            seen.add(a.object_id)
            assert annotation.submit_annotation(app_store, w, a, answers_for(a.class_name),
                                                TEXT).stored
            a = annotation.new_assignment(app_store, w)
        annotation.skip_object(app_store, w, a)        # a skip waits neither
        skipped = a.object_id
        a = annotation.new_assignment(app_store, w)
        assert a.object_id not in seen | {skipped}
    annotation.flush(app_store)
    rows = app_store.df("SELECT object_id FROM annotation_skips WHERE annotator_id = 'Q1'")
    assert rows["object_id"].tolist() == [skipped]


def test_the_mover_is_idempotent(app_store, monkeypatch):
    monkeypatch.setenv(mover.APP_MOVER_ENV, "off")   # the test's own mover runs, not the app's
    tokens = submit_pending(app_store, 5)
    before = app_count(app_store)
    assert mover.move(app_store).responses == 5
    assert mover.move(app_store).responses == 0                 # nothing left: nothing done
    assert app_count(app_store) == (before[0] + 5,) * 3
    with sqlite3.connect(app_store.root / "live.sqlite") as con:   # as if every mark was lost
        con.execute("UPDATE responses SET moved_rev = 0")
    moved = app_count(app_store)
    assert mover.move(app_store).responses == 5                 # moved again ...
    assert app_count(app_store) == moved                        # ... and replaced, not added
    n = app_store.rows("SELECT count(*) FROM ratings WHERE response_id IN (SELECT unnest(?))",
                       [tokens])[1][0][0]
    assert n == 5 * 6


def test_an_edit_is_moved_again(app_store):
    w = services.sign_in_annotator(app_store, "E1")
    a = annotation.new_assignment(app_store, w)
    assert annotation.submit_annotation(app_store, w, a, answers_for(a.class_name), TEXT).stored
    annotation.flush(app_store)
    new_text = "a short couch with one cushion and a tall curved back"
    assert annotation.edit_last_response(app_store, w, a.token, answers_for(a.class_name, 1),
                                         new_text).stored
    annotation.flush(app_store)
    assert app_store.rows("SELECT text FROM sentences WHERE response_id = ?",
                          [a.token])[1] == [(new_text,)]
    assert app_store.rows("SELECT count(*) FROM ratings WHERE response_id = ?",
                          [a.token])[1] == [(6,)]


def _move_live(store, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dataset", "move-live", "--batch", "2"],
                            cwd=REPO, env={**os.environ, "GBEO_STORE": str(store.root), **env},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("where", ["between", "in-duckdb"])
def test_a_mover_killed_mid_batch_loses_and_duplicates_nothing(app_store, tmp_path, where,
                                                                monkeypatch):
    """SIGKILL after a batch committed to store.duckdb but before the live store marked it
    (``between``), or inside the store.duckdb transaction (``in-duckdb``); then a restart."""
    monkeypatch.setenv(mover.APP_MOVER_ENV, "off")
    tokens = submit_pending(app_store, 5)
    before = app_count(app_store)[0]
    mark = tmp_path / "at-fault"
    proc = _move_live(app_store, {mover.FAULT_ENV: f"{where}:60",
                                  mover.FAULT_ENV + "_MARK": str(mark)})
    try:
        deadline = time.monotonic() + 120
        while not mark.exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the mover never reached its first batch's end"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    moved = app_count(app_store)[0] - before
    assert moved == (2 if where == "between" else 0)     # the first batch of 2, or nothing
    assert live_store(app_store.root).pending()[0] == 5  # no mark was written either way
    again = _move_live(app_store, {})
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0, err
    assert "moved 5 responses" in out
    assert app_count(app_store) == (before + 5,) * 3     # every one, once
    assert app_store.rows("SELECT count(*) FROM ratings WHERE response_id IN (SELECT unnest(?))",
                          [tokens])[1][0][0] == 30
    assert live_store(app_store.root).pending() == (0, 0)


def test_a_snapshot_holds_every_answer_submitted_before_it_started(app_store, monkeypatch):
    monkeypatch.setenv(mover.APP_MOVER_ENV, "off")   # only snapshot create moves them
    from dataset import snapshot
    tokens = submit_pending(app_store, 4, prefix="S")
    m = snapshot.create(app_store, "after-live")
    ids = set(snapshot.load("after-live", app_store).table("sentences")["response_id"])
    assert set(tokens) <= ids
    assert live_store(app_store.root).pending() == (0, 0)
    assert m["counts"]["responses"] == len(ids)


def _fresh(app_store):
    live_store(app_store.root).close()
    liveview.forget(app_store)
    return app_store.root / "live.sqlite"


def _try_a_draft(app_store) -> str:
    """The message a worker's first step (the next object, its draft) meets."""
    w = services.sign_in_annotator(app_store, "H1")
    with pytest.raises(LiveStoreError) as err:
        annotation.new_assignment(app_store, w)
    return str(err.value)


def test_a_live_file_that_is_a_link_is_refused_naming_it(app_store, tmp_path):
    path = _fresh(app_store)
    path.unlink(missing_ok=True)
    (tmp_path / "elsewhere.sqlite").write_bytes(b"")
    os.symlink(tmp_path / "elsewhere.sqlite", path)
    msg = _try_a_draft(app_store)
    assert str(path) in msg and "a symbolic link" in msg


def test_a_live_file_that_is_a_fifo_is_refused_without_hanging(app_store):
    path = _fresh(app_store)
    path.unlink(missing_ok=True)
    os.mkfifo(path)
    t = time.perf_counter()
    msg = _try_a_draft(app_store)
    assert time.perf_counter() - t < 10
    assert str(path) in msg and "a FIFO" in msg


def test_a_live_file_of_another_schema_or_no_database_is_refused(app_store):
    path = _fresh(app_store)
    path.unlink(missing_ok=True)
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE invoices (id INTEGER)")
    con.commit()
    con.close()
    msg = _try_a_draft(app_store)
    assert str(path) in msg and "invoices" in msg
    path.write_bytes(os.urandom(4096))
    _fresh(app_store)
    msg = _try_a_draft(app_store)
    assert str(path) in msg and "not an SQLite database" in msg


def test_a_stray_wal_file_is_refused(app_store):
    path = _fresh(app_store)
    path.unlink(missing_ok=True)
    wal = path.with_name(path.name + "-wal")
    wal.write_bytes(b"not a write-ahead log at all" * 10)
    msg = _try_a_draft(app_store)
    assert str(wal) in msg and "not an SQLite wal file" in msg


def test_the_load_benchmark_runs_in_quick_mode(tmp_path):
    out = tmp_path / "ba.json"
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "bench_annotation.py"), "--quick",
                           "--out", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    body = json.loads(out.read_text())
    assert body["quick"] is True
    run = body["notes"]["runs"][0]
    assert run["responses"] == run["in_store"] > 0 and run["lost"] == run["duplicated"] == 0
    assert [c["name"].split(" ", 1)[1] for c in body["comparisons"]] == [
        "submit->stored p90", "submit->next p90", "responses lost", "responses duplicated"]
