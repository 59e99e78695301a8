"""Start-up cost of the store's light commands, against the same query in bare DuckDB.

    python bench/bench_startup.py [--repeats 15] [--store PATH] [--quick]

The goal (issue 40): `python -m dataset sql "SELECT count(*) FROM objects"` within 1.5x of a
bare `python -c "import duckdb; ..."` doing the same query on the same file (issue 13 asked for
2x). Both are whole processes, timed wall-clock from spawn to exit, interleaved so that a busy
machine slows both alike; the ratio is of medians. Peak RSS comes from each child's rusage (for
`dataset sql`: the command or its query's process, whichever is larger). The console runs each
query in a child process (issue 37.1): the command line forks it, which is what this goal
measures; the app's server starts it afresh (`spawn`), whose cost is printed beside, measured in
this process (`query start=fork|spawn`). Other light commands (`snapshot list`, `curate --list
status`, `import-amt --help`) are printed for reference.
By default the store is a temporary one with a small imported annotation set and one snapshot,
so the SQL console attaches a snapshot's views as it would in real use.
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from harness import REPO, Bench

QUERY = "SELECT count(*) FROM objects"


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall seconds, peak RSS in MB) of one child process, which must succeed."""
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode()
    proc.stderr.close()
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {err}")
    return wall, usage.ru_maxrss / 1024


def start_costs(store: Path, repeats: int) -> dict[str, float]:
    """Median seconds of one console query from this process, by how its child starts."""
    from dataset.core.store import Store
    from dataset.snapshot.sql import query
    out = {}
    for start in ("fork", "spawn"):
        walls = []
        for _ in range(max(1, repeats)):
            t = time.perf_counter()
            query(Store(store), QUERY, start=start)
            walls.append(time.perf_counter() - t)
        out[start] = statistics.median(walls)
    return out


def make_store(root: Path) -> None:
    amt = root / "amt"
    amt.mkdir(parents=True)
    rows = "".join(f"obj{i:03d},{1 + i % 5},2,3,4,5,1,\"A couch with two seats.\"\n"
                   for i in range(50) for _ in range(10))
    (amt / "couch_train.csv").write_text(rows)
    env = {**os.environ, "GBEO_STORE": str(root / "store")}
    for args in (["import-amt", str(amt)], ["curate", "--accept", *[f"obj{i:03d}" for i in range(50)]],
                 ["snapshot", "create", "v1"]):
        subprocess.run([sys.executable, "-m", "dataset", *args], cwd=REPO, env=env, check=True,
                       capture_output=True)


def main(argv: list[str] | None = None) -> None:
    bench = Bench("bench_startup", __doc__)
    bench.parser.add_argument("--repeats", type=int, default=15)
    bench.parser.add_argument("--store", default=None,
                              help="an existing store (default: a small temporary one)")
    args = bench.parse(argv)
    if args.quick:
        args.repeats = 1
    with tempfile.TemporaryDirectory() as tmp:
        store = Path(args.store) if args.store else Path(tmp) / "store"
        if not args.store:
            make_store(Path(tmp))
        env = {**os.environ, "GBEO_STORE": str(store)}
        db = str(store / "store.duckdb")
        bare = [sys.executable, "-c", "import duckdb; print(duckdb.connect(%r, read_only=True)"
                ".execute(%r).fetchall())" % (db, QUERY)]
        commands = {
            "bare duckdb": bare,
            "dataset sql": [sys.executable, "-m", "dataset", "sql", QUERY],
            "dataset snapshot list": [sys.executable, "-m", "dataset", "snapshot", "list"],
            "dataset curate --list status": [sys.executable, "-m", "dataset", "curate", "--list",
                                             "status"],
            "dataset import-amt --help": [sys.executable, "-m", "dataset", "import-amt", "--help"],
        }
        for cmd in commands.values() if not args.quick else ():  # warm page cache and .pyc
            timed(cmd, env)
        walls = {name: [] for name in commands}
        rss = {name: 0.0 for name in commands}
        for _ in range(args.repeats):
            for name, cmd in commands.items():
                w, m = timed(cmd, env)
                walls[name].append(w)
                rss[name] = max(rss[name], m)
        starts = start_costs(store, args.repeats)
    base = statistics.median(walls["bare duckdb"])
    print(f"{'command':32s} {'median s':>9s} {'min s':>7s} {'peak MB':>8s} {'vs bare':>8s}")
    for name in commands:
        med = statistics.median(walls[name])
        print(f"{name:32s} {med:9.3f} {min(walls[name]):7.3f} {rss[name]:8.0f} {med / base:7.2f}x")
    for start, secs in starts.items():
        print(f"{'  query start=' + start + ' (in process)':32s} {secs:9.3f}")
    print(f"\n{args.repeats} interleaved repeats")
    if os.environ.get("PYTHONDONTWRITEBYTECODE"):
        print("note: PYTHONDONTWRITEBYTECODE is set, so every command compiles the project's "
              "modules from source each time (DuckDB's are compiled already): the ratio is "
              "higher than an installed checkout's")
    bench.compare("`python -m dataset sql`", statistics.median(walls["dataset sql"]), base,
                  "bare DuckDB process", goal=1.5)
    bench.note(repeats=args.repeats, peak_mb=rss, query_start_s=starts)
    bench.finish()


if __name__ == "__main__":
    main()
