"""Issue 37.1: the console's time and memory limits hold inside one expression.

DuckDB's interrupt and `memory_limit` do not reach inside a single expression's evaluation, so
each console query now runs in a child process with an OS cap on its address space and a kill
at its deadline (`dataset.snapshot.sandbox`). Every harmful input runs under an external cap of
its own (`prlimit --as`, a subprocess timeout), so a regression fails the test instead of taking
the machine down; each asserts the refusal, the wall time and the peak resident memory of the
whole process tree (the command and the query's process it waits for, from `wait4`).
"""
from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import REPO
from dataset.snapshot import sandbox, sqllimits
from dataset.snapshot import sql as console
from test_sql import _filled

GB = 1 << 30
EXTERNAL_CAP = 3 * GB  # the whole command, query process included (rlimits are inherited)
# The inputs (point 1) and the 20M list that returned at 1.9 GB under a 200MB limit.
MEMORY_HOGS = ["SELECT list_sum(range(150000000))", "SELECT length(repeat('x',1500000000))",
               "SELECT list_sum(range(20000000))"]
SLOW_EXPRESSION = "SELECT length(regexp_replace(repeat('a',100000000),'a','bb','g'))"  # ~27 s


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return _filled(tmp_path_factory.mktemp("limits"))


@dataclass
class Ran:
    code: int
    out: str
    err: str
    wall: float
    peak_mb: float  # largest resident set of the process and the children it waited for


# Peak RSS is read by a small launcher, not by the test process: Linux carries the resident
# high-water mark of a process that forks into its child (and keeps it across exec), so a
# command started straight from a pytest process that has grown to 1.7 GB reported 1.7 GB
# whatever it used. The launcher is a fresh interpreter; the command it forks starts small.
LAUNCHER = ("import os, sys\n"
            "pid = os.fork()\n"
            "if pid == 0:\n"
            "    os.execvp(sys.argv[2], sys.argv[2:])\n"
            "_, status, usage = os.wait4(pid, 0)\n"
            "open(sys.argv[1], 'w').write(str(usage.ru_maxrss))\n"
            "code = os.waitstatus_to_exitcode(status)\n"
            "sys.exit(code if code >= 0 else 128 - code)\n")


def _run_capped(args: list[str], timeout: float = 120, env: dict | None = None) -> Ran:
    """`args` under `prlimit --as=EXTERNAL_CAP` with a kill at `timeout`; the peak RSS of
    the command and the children it waited for, by wait4 in ``LAUNCHER``."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err, \
            tempfile.TemporaryDirectory() as tmp:
        peak = Path(tmp) / "maxrss"
        t = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-c", LAUNCHER, str(peak), "prlimit",
                                 f"--as={EXTERNAL_CAP}", "--", *args], cwd=REPO,
                                stdout=out, stderr=err, start_new_session=True,
                                env={**os.environ, **(env or {})})
        timer = threading.Timer(timeout, lambda: os.killpg(proc.pid, signal.SIGKILL))
        timer.start()
        try:
            proc.wait()
        finally:
            timer.cancel()
        wall = time.monotonic() - t
        out.seek(0)
        err.seek(0)
        kb = float(peak.read_text()) if peak.exists() else float("nan")
        ran = Ran(proc.returncode, out.read().decode(), err.read().decode(), wall, kb / 1024)
    assert ran.wall < timeout, f"{args} still ran after {timeout} s: {ran}"
    return ran


def _cli(store, *args: str) -> list[str]:
    return [sys.executable, "-m", "dataset", "--store", str(store.root), "sql", *args]


def _ceiling_mb(memory_mb: float) -> float:
    """The most a capped query's process tree may hold: the limit, the sandbox's margin for
    DuckDB's threads, and an idle interpreter with DuckDB (about 75 MB measured, 150 allowed)."""
    threads = os.cpu_count() or 1
    return memory_mb + (sandbox.MARGIN_BYTES + sandbox.PER_THREAD_BYTES * threads) / 2**20 + 150


@pytest.mark.parametrize("sql", MEMORY_HOGS)
def test_37_1_one_expression_cannot_outgrow_the_memory_limit(store, sql):
    ran = _run_capped(_cli(store, "--memory-limit", "200MB", "--timeout", "60", sql))
    assert ran.peak_mb < _ceiling_mb(200), ran
    if ran.code == 0:  # small enough to be answered inside the cap: then it is answered
        assert sql.endswith("range(20000000))") and "199999990000000" in ran.out, ran
    else:
        assert ran.code == 1 and "query stopped: it needs more than 200MB of memory (limit " \
            "--memory-limit" in ran.err and "Traceback" not in ran.err, ran
        assert ran.wall < 45, ran


def test_37_1_the_deadline_holds_inside_one_expression(store):
    """The regexp runs 27 s whatever DuckDB's interrupt says; the kill ends it at 2 s."""
    start_up = _run_capped(_cli(store, "SELECT 1"))
    assert start_up.code == 0, start_up
    ran = _run_capped(_cli(store, "--timeout", "2", "--memory-limit", "1GB", SLOW_EXPRESSION),
                      timeout=90)
    assert ran.code == 1 and "query stopped after 2 s (limit --timeout" in ran.err, ran
    assert ran.wall < start_up.wall + 2 + 8, (ran, start_up.wall)
    assert ran.peak_mb < _ceiling_mb(1000), ran


APP_SCRIPT = """
import json, sys, time
from app import services
from dataset.snapshot.sql import QueryLimitError
store = services.open_store(sys.argv[1])
for sql in sys.argv[2:]:
    t = time.monotonic()
    try:
        services.run_query(store, sql)
        outcome = "answered"
    except QueryLimitError as exc:
        outcome = str(exc)
    print(json.dumps([sql, outcome, time.monotonic() - t]), flush=True)
"""


def test_37_1_the_app_box_is_bounded_and_the_server_survives(store):
    """The server's process calls the box four times: each query is stopped inside the app's
    limits in its own process, and the server goes on to answer the next."""
    queries = [MEMORY_HOGS[0], SLOW_EXPRESSION, MEMORY_HOGS[2], "SELECT 42"]
    ran = _run_capped([sys.executable, "-c", APP_SCRIPT, str(store.root), *queries], timeout=120,
                      env={"GBEO_APP_SQL_TIMEOUT": "3", "GBEO_APP_SQL_MEMORY": "200MB"})
    assert ran.code == 0, ran
    results = [json.loads(line) for line in ran.out.splitlines()]
    assert [r[0] for r in results] == queries
    by_sql = {sql: (outcome, wall) for sql, outcome, wall in results}
    assert "it needs more than 200MB of memory (limit $GBEO_APP_SQL_MEMORY" in by_sql[queries[0]][0]
    assert "query stopped after 3 s (limit $GBEO_APP_SQL_TIMEOUT" in by_sql[queries[1]][0]
    assert by_sql["SELECT 42"][0] == "answered"
    assert all(wall < 3 + 10 for _, wall in by_sql.values()), results  # start-up allowed
    assert ran.peak_mb < _ceiling_mb(200) + 250, ran  # + the app's own imports (pandas, arrow)


def _children(pid: int) -> set[int]:
    """Live processes whose parent is `pid` (from /proc)."""
    found = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                found.add(int(entry))
    return found


@pytest.mark.parametrize("start", ["fork", "spawn"])
def test_37_1_a_stopped_query_leaves_no_process_behind(store, start):
    before = _children(os.getpid())
    t = time.monotonic()
    with pytest.raises(console.QueryLimitError, match="query stopped after 1 s"):
        console.query(store, SLOW_EXPRESSION, limit=console.Limits(1, "1GB"), start=start)
    assert time.monotonic() - t < 1 + 8
    assert _children(os.getpid()) - before == set()


def test_37_1_the_query_process_dies_with_its_command(store):
    """A command killed outright (SIGKILL, no cleanup) takes its query's process with it."""
    proc = subprocess.Popen(_cli(store, "--timeout", "120",
                                 "SELECT sum(hash(i)) FROM range(100000000000) t(i)"),
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not (kids := _children(proc.pid)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert kids, "the command never started its query's process"
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(os.path.exists(f"/proc/{k}") and _state(k) != "Z" for k in kids) \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(os.path.exists(f"/proc/{k}") and _state(k) != "Z" for k in kids)
    finally:
        proc.kill()


def _state(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


TYPED = ("SELECT 1 AS i, 2.5 AS f, 'x' || chr(10) AS s, NULL AS z, DATE '2020-01-02' AS d, "
         "TIMESTAMP '2020-01-02 03:04:05' AS ts, now()::TIMESTAMPTZ > DATE '2000-01-01' AS b, "
         "1.25::DECIMAL(6,2) AS dec, 'a'::BLOB AS bl, [1, 2] AS l, {'k': 'v'} AS st, "
         "INTERVAL 3 DAY AS iv, '6ba7b810-9dad-11d1-80b4-00c04fd430c8'::UUID AS u, "
         "TIMESTAMPTZ '2020-01-02 03:04:05+00' AS tz, 170141183460469231731687303715884105727::HUGEINT AS h")


def test_37_1_every_start_gives_the_rows_duckdb_gives(store):
    with console._session(store, TYPED, None) as con:
        expected = con.execute(TYPED).fetchall()
    for start in ("fork", "spawn"):
        columns, rows = console.query(store, TYPED, start=start)
        assert rows == expected and columns[0] == "i", start


def test_37_1_errors_come_back_as_themselves(store):
    import duckdb
    for start in ("fork", "spawn"):
        with pytest.raises(console.WriteRefused, match="read-only"):
            console.query(store, "DROP TABLE ratings", start=start)
        with pytest.raises(duckdb.CatalogException, match="nope"):
            console.query(store, "SELECT * FROM nope", start=start)
        with pytest.raises(ValueError, match="does not parse"):
            console.query(store, "SELEC 1", start=start)


def test_37_1_results_cannot_make_the_parent_run_code():
    # os.system; getattr(os, ...); getattr(date, '__subclasses__'), the first step of a walk
    for hostile in (pickle.dumps(os.system), b"cbuiltins\ngetattr\n(cos\nX\nVsystem\ntR.",
                    b"cbuiltins\ngetattr\n(cdatetime\ndate\nV__subclasses__\ntR."):
        with pytest.raises(pickle.UnpicklingError, match="refused in a query result"):
            sandbox._loads(hostile)
    import zoneinfo
    assert sandbox._loads(pickle.dumps([zoneinfo.ZoneInfo("UTC")])) == [zoneinfo.ZoneInfo("UTC")]


def test_37_1_a_fork_is_chosen_only_without_foreign_threads():
    assert sandbox.start_method("spawn") == "spawn"
    with pytest.raises(ValueError, match="start must be one of"):
        sandbox.start_method("thread")
    import duckdb
    con = duckdb.connect(":memory:")  # DuckDB's worker threads are not Python's
    try:
        if (os.cpu_count() or 1) > 1:
            assert sandbox.start_method("auto") == "spawn"
    finally:
        con.close()


# ------------------------------------------------------- the cap does not grow with the host

THREADS_SCRIPT = """
import json, resource, sys
import duckdb
from dataset.snapshot import sql as console
con = duckdb.connect(":memory:", config={"threads": int(sys.argv[1])})  # a host with N cores
console._capped(console.Limits(60, "100MB"))(con)                      # the child's on_connect
with open("/proc/self/statm") as f:
    mapped = int(f.read().split()[0]) * resource.getpagesize()
soft, _ = resource.getrlimit(resource.RLIMIT_AS)
try:
    con.execute("SELECT list_sum(range(40000000))").fetchall()
    outcome = "answered"
except (duckdb.Error, MemoryError) as exc:
    outcome = type(exc).__name__
threads = int(con.execute("SELECT current_setting('threads')").fetchone()[0])
print(json.dumps([threads, (soft - mapped) / 2**20, outcome]))
"""


@pytest.mark.parametrize("cores", [16, 64])
def test_the_memory_cap_does_not_grow_with_the_hosts_cores(cores):
    """Regression: the cap's margin was 48 MiB per DuckDB thread, one per core by default, so
    on 64 cores a 100MB limit let `list_sum(range(40000000))` (about 640 MB) be answered; the
    child's session now runs on at most `sandbox.MAX_THREADS`, and the margin is bounded."""
    ran = _run_capped([sys.executable, "-c", THREADS_SCRIPT, str(cores)], timeout=120)
    assert ran.code == 0, ran
    threads, margin_mb, outcome = json.loads(ran.out)
    assert threads == sandbox.CHILD_THREADS <= sandbox.MAX_THREADS
    most = 100e6 + sandbox.MARGIN_BYTES + sandbox.PER_THREAD_BYTES * sandbox.MAX_THREADS
    assert margin_mb < most / 2**20 + 16, ran   # + what the session mapped after its cap
    assert outcome in ("OutOfMemoryException", "MemoryError"), ran


def test_cap_memory_bounds_the_margin_whatever_thread_count_it_is_told():
    code = ("import resource; from dataset.snapshot import sandbox, sqllimits\n"
            "sandbox.cap_memory(sqllimits.Limits(60, '100MB'), threads=64)\n"
            "with open('/proc/self/statm') as f:\n"
            "    mapped = int(f.read().split()[0]) * resource.getpagesize()\n"
            "print((resource.getrlimit(resource.RLIMIT_AS)[0] - mapped) / 2**20)")
    ran = _run_capped([sys.executable, "-c", code], timeout=60)
    assert ran.code == 0, ran
    most = 100e6 + sandbox.MARGIN_BYTES + sandbox.PER_THREAD_BYTES * sandbox.MAX_THREADS
    assert float(ran.out) <= most / 2**20 + 1, ran


# ------------------------------------------------------------------- the limits' own bounds

@pytest.mark.parametrize("flag,value,message", [
    ("--timeout", "1e10", "SQL time limit (--timeout SECONDS or $GBEO_SQL_TIMEOUT) must be a "
                          "number of seconds > 0 and <= 86,400, got 10000000000.0"),
    ("--timeout", "86401", "<= 86,400, got 86401.0"),
    ("--memory-limit", "99999999999999TB", "SQL memory limit (--memory-limit SIZE or "
                                           "$GBEO_SQL_MEMORY) must be a size such as 512MB or "
                                           "4GB, >= 1MB and <= this machine's memory"),
    ("--memory-limit", "0KB", ">= 1MB and <= this machine's memory"),
    ("--memory-limit", "9" * 400 + "TB", ">= 1MB and <= this machine's memory"),
])
def test_limits_out_of_range_are_refused_before_anything_runs(store, flag, value, message):
    """Regression: 1e10 s overflowed select's timeout, 99999999999999TB setrlimit (tracebacks);
    0KB was accepted. Now each is refused by name and range, exit 2."""
    ran = _run_capped(_cli(store, flag, value, "SELECT 1"), timeout=60)
    assert ran.code == 2 and message in ran.err and "Traceback" not in ran.err, ran


def test_limits_from_the_environment_are_bounded_too(store):
    ran = _run_capped(_cli(store, "SELECT 1"), timeout=60, env={"GBEO_SQL_TIMEOUT": "1e10"})
    assert ran.code == 2 and "<= 86,400, got 10000000000.0" in ran.err, ran
    assert "Traceback" not in ran.err
    ran = _run_capped(_cli(store, "SELECT 1"), timeout=60, env={"GBEO_SQL_TIMEOUT": "soon"})
    assert ran.code == 2 and "$GBEO_SQL_TIMEOUT) must be a number of seconds" in ran.err, ran


def test_the_limits_bounds_have_one_owner():
    from dataset.core.errors import Refused
    for bad in ({"seconds": 0}, {"seconds": 86400.5}, {"seconds": float("inf")},
                {"memory": "0KB"}, {"memory": "999KB"},
                {"memory": f"{sqllimits.physical_memory() // 2**20 + 1}MiB"}):
        with pytest.raises(Refused) as err:
            console.Limits(**bad)
        assert isinstance(err.value, ValueError)
    assert console.Limits(86400, "1MB").memory_bytes == 1_000_000
    assert console.limits("cli").memory_bytes <= sqllimits.physical_memory()


APP_LIMITS_SCRIPT = """
import sys
from app import services
store = services.open_store(sys.argv[1])
try:
    services.run_query(store, "SELECT 1")
    print("answered")
except ValueError as exc:
    print(type(exc).__name__, exc)
"""


@pytest.mark.parametrize("env,message", [
    ({"GBEO_APP_SQL_TIMEOUT": "1e10"}, "SQL time limit ($GBEO_APP_SQL_TIMEOUT where the app "
                                       "runs) must be a number of seconds > 0 and <= 86,400"),
    ({"GBEO_APP_SQL_MEMORY": "99999999999999TB"}, "SQL memory limit ($GBEO_APP_SQL_MEMORY where "
                                                  "the app runs) must be a size"),
])
def test_the_app_box_refuses_limits_out_of_range_with_a_message(store, env, message):
    """Regression: GBEO_APP_SQL_TIMEOUT=1e10 made run_query raise OverflowError (a traceback on
    the page); now it is the console's refusal, which the page shows as its error."""
    ran = _run_capped([sys.executable, "-c", APP_LIMITS_SCRIPT, str(store.root)], timeout=60,
                      env=env)
    assert ran.code == 0 and ran.out.startswith("LimitRefused ") and message in ran.out, ran
