"""The one harness every speed benchmark in bench/ runs on.

    python bench/bench_X.py [--quick] [--out FILE] [--store STORE] [--run RUN]

What it gives each benchmark:

* the common options: ``--quick`` (small inputs and few repeats, seconds; what ``.ci/run`` runs
  so that a broken benchmark fails CI; its figures are not the benchmark's), ``--out`` (the
  results file, JSON; default ``bench/out/<name>.json``, git-ignored), and, for those that read
  a store, ``--store`` and ``--run`` with the run loaded once through the run API
  (``training.runs.open_run``);
* :meth:`Bench.compare`: a measurement and its baseline *measured in the same process*, printed
  as a ratio against the goal, because this machine's speed drifts by +-20% within seconds and a
  ratio of two interleaved measurements is the only figure that holds still;
* :func:`timed`: wall-clock seconds of repeated calls after a warm-up.

The results file holds every comparison (value, baseline, ratio, goal, whether it was met), the
command line and whether it was a quick run. A full run that misses a goal exits 1 after writing
it (printed "NOT MET" alone went unnoticed for a whole release: issue 40); quick runs never do.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # `python bench/x.py` from a checkout that is not installed
    sys.path.insert(0, str(REPO))

from dataset.core.cli import command_parser  # noqa: E402  (after the checkout is on the path)
from dataset.core.errors import EXIT_ERROR  # noqa: E402


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> list[float]:
    """Seconds of ``repeats`` calls of ``fn``, after ``warmup`` untimed ones."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it, from /proc (workers, servers, browsers are
    processes; a process that ended meanwhile is left out)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except (OSError, ValueError):
            continue
        out.append(p)
    return out


class CpuByKind:
    """CPU seconds of this process's tree while the block runs, summed by kind of process.

    ``kind(cmdline)`` names a process from its command line (``/proc/PID/cmdline``, arguments
    joined by spaces). The tree is sampled every ``every`` seconds and a process keeps its last
    reading once it has ended, so short-lived children (one ``snapshot create`` after another)
    count too, up to one interval of their last run."""

    def __init__(self, kind: Callable[[str], str], every: float = 0.25):
        self.kind, self.every = kind, every
        self._last: dict[int, tuple[str, float]] = {}
        self._stop = threading.Event()
        self._tick = os.sysconf("SC_CLK_TCK")

    def _sample(self) -> None:
        for p in descendants(os.getpid()):
            try:
                with open(f"/proc/{p}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                with open(f"/proc/{p}/cmdline") as f:
                    cmd = f.read().replace("\0", " ").strip()
            except OSError:
                continue
            self._last[p] = (self.kind(cmd), (int(fields[11]) + int(fields[12])) / self._tick)

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            self._sample()

    def __enter__(self) -> "CpuByKind":
        self._sample()
        self._base = dict(self._last)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self._sample()

    def seconds(self) -> dict[str, float]:
        """CPU seconds by kind spent inside the block (what a process had before it, left out)."""
        out: dict[str, float] = {}
        for p, (k, s) in self._last.items():
            out[k] = out.get(k, 0.0) + s - self._base.get(p, (k, 0.0))[1]
        return out


def median(values: list[float]) -> float:
    return statistics.median(values)


@dataclass
class Comparison:
    name: str
    value: float
    baseline: float
    baseline_name: str
    unit: str
    ratio: float
    goal: float | None
    lower_is_better: bool
    goal_met: bool | None


class Bench:
    """One benchmark's options, run, comparisons and results file."""

    def __init__(self, name: str, doc: str, store: bool = False):
        self.name = name
        self.parser = command_parser(f"python bench/{name}.py", doc.strip().split("\n")[0],
                                     store=store)
        self.parser.add_argument("--quick", action="store_true",
                                 help="small inputs, few repeats: checks the benchmark runs "
                                      "(CI), its figures are not the benchmark's")
        self.parser.add_argument("--out", default=None, metavar="FILE",
                                 help=f"results file (default bench/out/{name}.json)")
        if store:
            self.parser.add_argument("--run", default="latest", help="a trained run of the store")
        self.args: argparse.Namespace | None = None
        self.comparisons: list[Comparison] = []
        self.notes: dict = {}
        self._run = None
        self._t0 = time.perf_counter()

    def parse(self, argv: list[str] | None = None) -> argparse.Namespace:
        self.args = self.parser.parse_args(argv)
        return self.args

    @property
    def quick(self) -> bool:
        return bool(self.args and self.args.quick)

    def store(self):
        from dataset.core.store import Store
        return Store(self.args.store) if self.args.store else Store()

    def run(self):
        """The ``--run`` of ``--store``, loaded once (``training.runs.Run``)."""
        if self._run is None:
            from training.runs import open_run
            self._run = open_run(self.store(), self.args.run)
        return self._run

    def compare(self, name: str, value: float, baseline: float, baseline_name: str,
                unit: str = "s", goal: float | None = None,
                lower_is_better: bool = True) -> float:
        """Record and print ``value / baseline`` (both measured in this process) against
        ``goal`` (a ratio: at most ``goal`` when lower is better, else at least)."""
        if not (baseline > 0 and value >= 0):
            raise ValueError(f"{self.name}: {name}: baseline {baseline!r} and value {value!r} "
                             f"must be positive numbers")
        ratio = value / baseline
        met = None if goal is None else (ratio <= goal if lower_is_better else ratio >= goal)
        self.comparisons.append(Comparison(name, float(value), float(baseline), baseline_name,
                                           unit, float(ratio), goal, lower_is_better, met))
        want = "" if goal is None else f" (goal {'<=' if lower_is_better else '>='} {goal:g}" \
            f"{'' if met else ', NOT MET'})"
        print(f"ratio {name} / {baseline_name}: {ratio:.2f}{want}"
              f"{'   [quick mode: not the benchmark figure]' if self.quick else ''}")
        return ratio

    def note(self, **values) -> None:
        """Extra figures for the results file (sizes, counts, versions)."""
        self.notes.update(values)

    def finish(self) -> Path:
        """Write the results file and return its path; in full mode a comparison whose goal
        is not met then exits with ``EXIT_ERROR`` (the file is written first)."""
        if not self.comparisons:
            raise RuntimeError(f"{self.name} measured nothing against a baseline")
        path = Path(self.args.out) if self.args.out else REPO / "bench" / "out" / f"{self.name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        body = {"benchmark": self.name, "quick": self.quick, "argv": sys.argv[1:],
                "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "seconds": round(time.perf_counter() - self._t0, 2),
                "comparisons": [asdict(c) for c in self.comparisons], "notes": self.notes}
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(body, indent=2, default=str))
        tmp.replace(path)
        print(f"results: {path}")
        missed = [c.name for c in self.comparisons if c.goal_met is False]
        if missed and not self.quick:
            # A full run is the benchmark's verdict: a missed goal fails the command, so a
            # regression stops whoever runs it (quick mode only checks that it runs).
            print(f"{self.name}: goal NOT MET: {', '.join(missed)}", file=sys.stderr)
            raise SystemExit(EXIT_ERROR)
        return path
