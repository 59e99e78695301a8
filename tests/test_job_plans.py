"""Issue 35.4: a job states its cost before it starts, refuses a short disk, handles SIGTERM as
Ctrl-C, and writes the simulated crowd in chunks that survive an interrupt.

Real stores throughout (the tiny demo, copied), real subprocesses for SIGTERM; the only fake is
`shutil.disk_usage`, the disk being short.
"""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from collections import namedtuple
from pathlib import Path

import pytest

from conftest import REPO
from dataset import demo, snapshot
from dataset.__main__ import main as dataset_main
from dataset.core import progress
from dataset.core.cli import run_command
from dataset.core.errors import EXIT_REFUSED, EXIT_TERMINATED
from dataset.core.store import Store
from test_interrupts import _gone_within, _wait_for_pool


def _tree(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder under `root` with its size and modification time."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in [root, *root.rglob("*")]}


@pytest.fixture
def demo_copy(tiny_demo, tmp_path) -> Store:
    src, _ = tiny_demo
    shutil.copytree(src.root, tmp_path / "store")
    return Store(tmp_path / "store")


def _counts(store: Store) -> dict:
    tables = ("objects", "sentences", "ratings", "voxels", "renders", "views", "splits",
              "annotators", "meshes")
    with store.read() as con:
        out = {t: con.execute(f"SELECT count(*) FROM {t}").fetchone()[0] for t in tables}
        out["distinct responses"] = con.execute(
            "SELECT count(DISTINCT response_id) FROM sentences").fetchone()[0]
    m = snapshot.load("demo-v1", store).manifest
    out["snapshot"] = (m["counts"], {f: v["rows"] for f, v in m["files"].items()})
    return out


def _fake_disk(free: int):
    usage = namedtuple("usage", "total used free")
    return lambda path: usage(10 * free, 9 * free, free)


# ----------------------------------------------------------------------------- the plan

def test_dry_run_of_build_demo_writes_nothing_and_states_the_cost(tmp_path, capsys):
    root = tmp_path / "new" / "store"
    assert dataset_main(["--store", str(root), "build-demo", "--preset", "tiny", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert not (tmp_path / "new").exists()        # not even the store folder
    tiny = demo.PRESETS["tiny"]
    assert "objects: 72" in out and "dry run: nothing was written" in out
    assert f"{72 * tiny.render.n_views:,} images" in out and "estimate" in out, out
    plan = demo.plan_demo(Store(root), "tiny")
    assert plan.objects == 72 and plan.bytes > 0 and plan.seconds > 0


def test_the_plans_bytes_match_what_the_build_stores(tiny_demo, tmp_path):
    """The tiny build's plan (made for an empty store) is within a third of the bytes the build
    then stored (the tiny_demo fixture, built from nothing; measured: 11.1 MB planned, 10.6
    stored)."""
    src, _ = tiny_demo
    planned = demo.plan_demo(Store(tmp_path / "empty"), "tiny").bytes
    stored = sum(p.stat().st_size for p in src.root.rglob("*") if p.is_file()
                 and "models" not in p.relative_to(src.root).parts)
    assert 0.75 < planned / stored < 1.33, (planned, stored)


def test_dry_runs_leave_an_existing_store_unchanged(demo_copy, capsys):
    before = _tree(demo_copy.root)
    s = ["--store", str(demo_copy.root)]
    assert dataset_main([*s, "render", "--views", "8", "--size", "64", "--turntable", "4",
                         "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "depth views  0 objects to do" in out, out        # the tiny build made these views
    assert dataset_main([*s, "render", "--views", "4", "--size", "64", "--turntable", "0",
                         "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "72 objects to do, 288 images" in out and "measured from this store" in out, out
    assert dataset_main([*s, "voxelize", "--resolution", "48", "--dry-run"]) == 0
    assert "72 objects to do" in capsys.readouterr().out
    assert dataset_main([*s, "build-demo", "--preset", "tiny", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "meshes" in out and "0 objects to do" in out and "snapshot" not in out, out
    from training.run import main as training_main
    assert training_main([*s, "--snapshot", "demo-v1", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "[couch]" in out and "to train on" in out and "dry run" in out, out
    assert _tree(demo_copy.root) == before


def test_a_plan_refuses_when_the_disk_is_short(demo_copy, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(shutil, "disk_usage", _fake_disk(1_000_000))
    root = tmp_path / "new" / "store"
    assert dataset_main(["--store", str(root), "build-demo", "--preset", "tiny"]) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert "only 1.0 MB is free" in err and "nothing was written" in err, err
    assert not (tmp_path / "new").exists()
    before = _tree(demo_copy.root)
    s = ["--store", str(demo_copy.root)]
    assert dataset_main([*s, "voxelize", "--resolution", "48"]) == EXIT_REFUSED
    assert dataset_main([*s, "render", "--views", "4", "--size", "64"]) == EXIT_REFUSED
    from training.run import main as training_main
    assert training_main([*s, "--snapshot", "demo-v1", "--no-eval"]) == EXIT_REFUSED
    assert "needs about" in capsys.readouterr().err
    assert _tree(demo_copy.root) == before
    # with the disk it needs, the same dry run only says it would be refused
    assert dataset_main(["--store", str(root), "build-demo", "--preset", "tiny",
                         "--dry-run"]) == 0
    assert "would be refused" in capsys.readouterr().out


# ----------------------------------------------------------------------------- SIGTERM

class Unhandled(Exception):
    """What SIGTERM raises where nothing of ours handles it (instead of ending the test run)."""


@pytest.fixture
def sigterm_guard():
    def unhandled(signum, frame):
        raise Unhandled("SIGTERM reached the default handler")
    before = signal.signal(signal.SIGTERM, unhandled)
    yield unhandled
    signal.signal(signal.SIGTERM, before)


def test_sigterm_is_handled_as_ctrl_c_with_exit_143(capsys, sigterm_guard):

    def job(argv):
        progress.record("voxelize 64³", "12 of 72 objects stored")
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10)
        return 0

    assert run_command(job, ["voxelize"], "dataset") == EXIT_TERMINATED == 143
    err = capsys.readouterr().err
    assert "interrupted (SIGTERM)" in err and "voxelize 64³: 12 of 72 objects stored" in err
    assert "python -m dataset voxelize" in err
    assert signal.getsignal(signal.SIGTERM) is sigterm_guard


def test_sigterm_while_results_are_published_waits_for_the_block(sigterm_guard):
    written = []
    with pytest.raises(KeyboardInterrupt):
        with progress.deferred_interrupt():
            for name in ("metrics", "trials", "runs"):
                if name == "trials":
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(0.05)
                written.append(name)
    assert written == ["metrics", "trials", "runs"]
    assert progress.stop_signal() == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is sigterm_guard
    progress.reset()


def test_sigterm_stops_build_demo_and_a_rerun_completes_it(tiny_demo, tmp_path):
    store = Store(tmp_path / "store")
    cmd = [sys.executable, "-m", "dataset", "--store", str(store.root), "build-demo", "--preset",
           "tiny", "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    workers = _wait_for_pool(proc, 2)      # meshes and the crowd are committed, voxels running
    os.kill(proc.pid, signal.SIGTERM)      # `kill PID`: the job alone, not its workers
    try:
        out, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"SIGTERM did not stop the job: {proc.communicate()}")
    assert proc.returncode == EXIT_TERMINATED, err
    assert "Traceback" not in err and "interrupted (SIGTERM)" in err, err
    assert "Finished and kept:" in err and "objects stored" in err, err
    assert "build-demo --preset tiny" in err and "run the same command again" in err, err
    assert "plan: build-demo --preset tiny" in out
    assert _gone_within(workers, 5) == set()
    again = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    assert _counts(store) == _counts(tiny_demo[0])


# ----------------------------------------------------------------------------- the crowd

def test_chunked_crowd_writes_survive_an_interrupt(demo_copy, tiny_demo, monkeypatch):
    with demo_copy.write() as con:
        con.execute("DELETE FROM ratings")
        con.execute("DELETE FROM sentences")
    preset = demo.PRESETS["tiny"]            # 10 responses per object: 10 objects per chunk
    calls = []
    real = demo.simulate_annotations

    def interrupted_in_the_third_chunk(*args, **kwargs):
        calls.append(1)
        if len(calls) == 25:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(demo, "simulate_annotations", interrupted_in_the_third_chunk)
    progress.reset()
    with pytest.raises(KeyboardInterrupt):
        demo.simulate_crowd(demo_copy, preset, chunk=100)
    kept = demo_copy.rows("SELECT count(*), count(DISTINCT object_id) FROM sentences")[1][0]
    assert kept == (200, 20)                  # two whole chunks, nothing of the third
    assert demo_copy.rows("SELECT count(*) FROM ratings")[1][0][0] == 1200
    assert progress.finished() == ["simulated annotations: 200 of 720 new responses stored "
                                   "(whole objects)"]
    monkeypatch.setattr(demo, "simulate_annotations", real)
    assert demo.simulate_crowd(demo_copy, preset, chunk=100) == 520
    assert demo.simulate_crowd(demo_copy, preset, chunk=100) == 0     # nothing left, no doubles
    rows = "SELECT response_id, object_id, annotator_id, text FROM sentences ORDER BY 1"
    assert demo_copy.rows(rows) == tiny_demo[0].rows(rows)           # as the uninterrupted build
    ratings = "SELECT response_id, attribute, value FROM ratings ORDER BY 1, 2"
    assert demo_copy.rows(ratings) == tiny_demo[0].rows(ratings)
    progress.reset()


def test_sigterm_stops_training_run_and_keeps_its_finished_stages(demo_copy, tmp_path):
    out, err = tmp_path / "out.txt", tmp_path / "err.txt"
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen([sys.executable, "-m", "training.run", "--store",
                                 str(demo_copy.root), "--snapshot", "demo-v1", "--no-eval"],
                                cwd=REPO, stdout=o, stderr=e, start_new_session=True)
    stages = demo_copy.root / "models" / "demo-v1" / "airplane"
    deadline = time.monotonic() + 120
    while not list(stages.glob("beo-*/stage.json")) and time.monotonic() < deadline \
            and proc.poll() is None:
        time.sleep(0.1)
    assert proc.poll() is None, err.read_text()
    os.kill(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("SIGTERM did not stop training.run")
    text = err.read_text()
    assert proc.returncode == EXIT_TERMINATED, text
    assert "interrupted (SIGTERM)" in text and "airplane beo: trained in" in text, text
    assert "python -m training.run --store" in text and "Traceback" not in text, text
    assert "plan: training.run --snapshot demo-v1" in out.read_text()
    assert list(stages.glob("beo-*/stage.json"))             # the finished stage is kept


_REPEAT_RACE = r"""
import os, signal, sys, threading, time
from dataset.core import progress
from dataset.core.cli import CtrlC
strays = []
signal.signal(signal.SIGINT, lambda s, f: strays.append(1))   # the handler before the command
for i in range(int(sys.argv[1])):
    progress.reset()
    c = CtrlC(repeat_every=0.001)          # repeats every millisecond: the race, 1000x as often
    c.install()
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    except KeyboardInterrupt:
        pass
    end = time.perf_counter() + 0.001 + 0.0004 * (i % 5)
    while time.perf_counter() < end:        # the command's cleanup, while the watcher repeats
        try:
            time.sleep(0.0002)
        except KeyboardInterrupt:
            pass
    c.handled()
    c.uninstall()
    for t in threading.enumerate():
        if t.name == "ctrl-c":
            t.join()
    time.sleep(0.001)
print(len(strays))
"""


def test_no_repeated_sigint_reaches_the_handler_restored_after_the_command():
    """The flake of test_sigterm_stops_training_run_and_keeps_its_finished_stages: the watcher's
    wait for `handled` timed out just before the command handled the interruption, and its
    SIGINT went out after `uninstall` had put Python's default handler back, so training.run
    printed "interrupted (SIGTERM)", returned 143 and then died of that SIGINT (exit -2). The
    repeat is now sent under a lock that `handled`/`uninstall` take, and waited for until it has
    landed. With a 1 ms repeat, the old code let 13 of 3,000 repeats through on a loaded machine
    (none on an idle one: the test can pass on old code, never fail on the new)."""
    out = subprocess.run([sys.executable, "-c", _REPEAT_RACE, "1500"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "0", f"{out.stdout.strip()} SIGINT repeat(s) after uninstall"
