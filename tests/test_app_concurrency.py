"""Many sessions in one server process at once, while another process creates snapshots.

Streamlit serves each session from a thread of one process; `AppStore` keeps those threads'
DuckDB connections from overlapping, and the store's wait-and-retry handles the other process.
The figures (submits per second, the longest wait a person saw while a snapshot ran) are
printed (`pytest -s`) and written to `concurrency.json` in the test's temporary folder.
"""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

from app import services
from app.services import annotation
from conftest import REPO
from dataset import snapshot
from dataset.core.schema import get_class

SESSIONS, SUBMITS = 10, 20
TEXT = "a mid-sized {} with a rounded body and {} visible parts, submitted by session {}"

SNAPSHOTTER = """
import json, sys, time
from pathlib import Path
from dataset import snapshot
from dataset.core.store import Store
store, stop = Store(sys.argv[1]), Path(sys.argv[2])
print("ready", flush=True)
i = 0
while not stop.exists():
    t0 = time.time()
    m = snapshot.create(store, f"conc-{i}", note="concurrency test")
    print(json.dumps({"version": m["version"], "start": t0, "end": time.time(),
                      "responses": m["counts"]["responses"]}), flush=True)
    i += 1
"""


def test_ten_sessions_store_200_annotations_while_snapshots_are_created(app_store, tmp_path):
    store = app_store
    base = store.df("SELECT count(*) AS n FROM sentences")["n"][0]
    stop = tmp_path / "stop"
    proc = subprocess.Popen([sys.executable, "-c", SNAPSHOTTER, str(store.root), str(stop)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        barrier = threading.Barrier(SESSIONS)
        submits: list[tuple[float, float, str]] = []
        problems: list[str] = []
        guard = threading.Lock()

        def session(k: int) -> None:
            try:
                who = services.sign_in_annotator(store, f"conc{k:02d}")
                barrier.wait()
                for i in range(SUBMITS):
                    a = services.next_object(store, who.annotator_id)
                    answers = {x.name: x.labels[(k + i + j) % 5]
                               for j, x in enumerate(get_class(a.class_name).attributes)}
                    text = TEXT.format(a.class_name, i + 2, k)
                    t0 = time.time()
                    r = services.submit_annotation(store, who, a, answers, text)
                    t1 = time.time()
                    if not r.stored:
                        problems.append(f"{who.annotator_id} #{i}: {r}")
                    if i % 4 == 0:  # a double submit now and then: it must store nothing
                        again = services.submit_annotation(store, who, a, answers, text)
                        if not again.duplicate:
                            problems.append(f"{who.annotator_id} #{i} resubmitted: {again}")
                    with guard:
                        submits.append((t0, t1, a.token))
            except Exception as exc:  # reported below; a thread must not die silently
                problems.append(f"session {k}: {type(exc).__name__}: {exc}")

        threads = [threading.Thread(target=session, args=(k,)) for k in range(SESSIONS)]
        t_start = time.time()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        wall = time.time() - t_start
        stuck = [k for k, t in enumerate(threads) if t.is_alive()]
        assert not stuck, f"sessions {stuck} were still submitting after 300 s"
    finally:
        stop.touch()
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert not problems, problems[:5]

    snaps = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert snaps, "no snapshot was created during the run"
    # stored means committed to the live store; the mover copies it into store.duckdb in the
    # background, and under load it may still be behind when the last thread returns
    annotation.flush(store)
    rows = store.df("SELECT annotator_id, count(*) AS n, count(DISTINCT object_id) AS objects "
                    "FROM sentences WHERE batch = 'app' GROUP BY 1 ORDER BY 1")
    assert rows["n"].tolist() == [SUBMITS] * SESSIONS  # all 200 stored, none twice
    assert rows["objects"].tolist() == [SUBMITS] * SESSIONS  # nobody rated an object twice
    counts = store.df("SELECT (SELECT count(*) FROM ratings WHERE batch = 'app') AS ratings, "
                      "(SELECT count(*) FROM response_times) AS times, "
                      "(SELECT count(*) FROM sentences) AS sentences").iloc[0]
    assert counts["ratings"] == 6 * SESSIONS * SUBMITS
    assert counts["times"] == SESSIONS * SUBMITS
    assert counts["sentences"] == base + SESSIONS * SUBMITS
    tokens = {t for _, _, t in submits}
    assert len(tokens) == SESSIONS * SUBMITS
    # every snapshot saw whole responses only: six ratings for each sentence, never a part
    for s in snaps:
        snap = snapshot.load(s["version"], store)
        sent = snap.table("sentences")
        rat = snap.table("ratings")
        app_sent = set(sent.loc[sent["batch"] == "app", "response_id"])
        per = rat[rat["batch"] == "app"].groupby("response_id").size()
        assert set(per.index) == app_sent and (per == 6).all(), s["version"]
        assert app_sent <= tokens

    waits = [t1 - t0 for t0, t1, _ in submits]
    during = [t1 - t0 for t0, t1, _ in submits
              if any(t0 < s["end"] and t1 > s["start"] for s in snaps)]
    figures = {
        "sessions": SESSIONS, "submits": len(submits), "wall_seconds": round(wall, 2),
        "submits_per_second": round(len(submits) / wall, 1),
        "median_wait_seconds": round(sorted(waits)[len(waits) // 2], 3),
        "longest_wait_seconds": round(max(waits), 3),
        "snapshots_created": len(snaps),
        "submits_overlapping_a_snapshot": len(during),
        "longest_wait_while_a_snapshot_ran_seconds": round(max(during), 3) if during else None,
        "snapshot_seconds": [round(s["end"] - s["start"], 2) for s in snaps],
    }
    (tmp_path / "concurrency.json").write_text(json.dumps(figures, indent=2))
    print("\nconcurrency:", json.dumps(figures))
    assert during, "no submit overlapped a snapshot: the test did not test the contention"
    assert figures["longest_wait_seconds"] < 30  # nobody waited anywhere near the lock timeout


def test_threads_reading_and_writing_at_once_do_not_collide(app_store):
    """DuckDB refuses a read-only and a read-write connection to one file in one process
    ("different configuration"); AppStore serialises them. Plain Store threads would fail."""
    store = app_store
    errors: list[str] = []

    def reader():
        for _ in range(15):
            try:
                store.df("SELECT count(*) FROM ratings")
            except Exception as exc:
                errors.append(repr(exc))

    def writer(k):
        for i in range(15):
            try:
                with store.write() as con:
                    con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role) VALUES "
                                "(?, 'annotator')", [f"t{k}-{i}"])
            except Exception as exc:
                errors.append(repr(exc))

    threads = [threading.Thread(target=reader) for _ in range(3)] + \
              [threading.Thread(target=writer, args=(k,)) for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors[:3]
    n = store.df("SELECT count(*) AS n FROM annotators WHERE annotator_id LIKE 't%-%'")["n"][0]
    assert n == 45
