"""Killed and interrupted jobs: no orphaned workers, and Ctrl-C stops cleanly with exit 130.

Real processes throughout: `python -m dataset build-demo` with a pool of two workers, killed with
SIGKILL or sent SIGINT to its whole process group (as a terminal's Ctrl-C does).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO
from dataset import snapshot
from dataset.demo import PRESETS
from dataset.core.store import Store


def _children(pid: int) -> set[int]:
    """Live (non-zombie) child processes of `pid`, from /proc."""
    out = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            state, ppid = stat.rsplit(")", 1)[1].split()[:2]
            if int(ppid) == pid and state != "Z":
                out.add(int(entry))
    return out


def _alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _start_demo(store: Store) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dataset", "--store", str(store.root),
                             "build-demo", "--preset", "tiny", "--workers", "2"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _wait_for_pool(proc: subprocess.Popen, nth: int = 1, timeout: float = 90) -> set[int]:
    """Wait until the job runs its `nth` worker pool; returns that pool's worker pids."""
    seen: set[int] = set()
    pools = 0
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        kids = _children(proc.pid)
        if len(kids) >= 2 and not kids & seen:
            pools += 1
            if pools == nth:
                return kids
            seen |= kids
        time.sleep(0.01)
    proc.kill()
    pytest.fail(f"the job never ran worker pool {nth}: {proc.communicate()}")


def _gone_within(pids: set[int], seconds: float) -> set[int]:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.05)
    survivors = {p for p in pids if _alive(p)}
    for p in survivors:  # do not leave them behind for the rest of the suite
        os.kill(p, signal.SIGKILL)
    return survivors


def test_sigkill_of_a_job_ends_its_workers(tmp_path):
    proc = _start_demo(Store(tmp_path / "store"))
    workers = _wait_for_pool(proc)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _gone_within(workers, 5) == set(), "pool workers outlived their killed parent"


@pytest.mark.parametrize("nth_pool, resume", [(1, True), (3, False)])
def test_ctrl_c_stops_within_seconds_says_what_is_kept_and_resumes(tmp_path, nth_pool, resume):
    store = Store(tmp_path / "store")
    proc = _start_demo(store)
    workers = _wait_for_pool(proc, nth_pool)
    os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole group
    t0 = time.monotonic()
    try:
        out, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"Ctrl-C did not stop the job: {proc.communicate()}")
    assert time.monotonic() - t0 < 10
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted (Ctrl-C)" in err, err
    assert "python -m dataset --store" in err and "build-demo --preset tiny" in err
    if nth_pool > 1:
        assert "Finished and kept:" in err and "objects stored" in err, err
    assert _gone_within(workers, 5) == set()
    if resume:
        again = subprocess.run([sys.executable, "-m", "dataset", "--store", str(store.root),
                                "build-demo", "--preset", "tiny", "--workers", "2"], cwd=REPO,
                               capture_output=True, text=True, timeout=300)
        assert again.returncode == 0, again.stderr
        assert snapshot.load("demo-v1", store).manifest["counts"]["objects_by_class"] == \
            PRESETS["tiny"].objects_per_class


def test_ctrl_c_during_a_query_exits_130(tmp_path):
    store = Store(tmp_path / "store")
    store.ensure_schema()
    proc = subprocess.Popen([sys.executable, "-m", "dataset", "--store", str(store.root), "sql",
                             "SELECT sum(hash(i)) FROM range(100000000000) t(i)"], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    time.sleep(3)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("Ctrl-C did not stop the query")
    assert proc.returncode == 130 and "Traceback" not in err and "interrupted" in err, err


WATCHDOG = """
import os, sys, time
from dataset.core.executor import _watch_parent
parent = os.getpid()
child = os.fork()
if child == 0:  # the worker side, without PR_SET_PDEATHSIG: only the watchdog can end it
    _watch_parent(parent, interval=0.1)
    os._exit(0)
print(child, flush=True)
time.sleep(30)
"""


def test_watchdog_alone_ends_a_worker_whose_parent_died():
    parent = subprocess.Popen([sys.executable, "-c", WATCHDOG], cwd=REPO, stdout=subprocess.PIPE,
                              text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.kill()
    parent.wait()
    assert _gone_within({child}, 3) == set()


def test_ctrl_c_while_results_are_published_waits_for_the_last_rename():
    """The evaluation publishes its three result tables together: Ctrl-C in the middle is held
    until the block ends, then raised (nothing half-published), and the handler is restored."""
    from dataset.core.progress import deferred_interrupt
    written = []
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with deferred_interrupt():
            for name in ("metrics", "trials", "runs"):
                if name == "trials":
                    os.kill(os.getpid(), signal.SIGINT)
                    time.sleep(0.05)
                written.append(name)
    assert written == ["metrics", "trials", "runs"]
    assert signal.getsignal(signal.SIGINT) is before
    with deferred_interrupt():          # no signal: nothing raised
        written.append("again")
    assert written[-1] == "again"
