"""A job's cost, stated before it starts: what it will make, the disk it needs, how long it takes.

Every long command (`build-demo`, `render`, `voxelize`, `training.run`) builds a :class:`Plan`
from per-step estimators that live next to each job (``dataset.curation.jobs.plan_*``,
``dataset.demo.plan_demo``, ``training.plan``) and hands it to :func:`announce`, which prints
it, refuses the job when the disk is short (exit 2, nothing written) and ends a ``--dry-run``
(exit 0). Bytes come from the store's own blobs where it has some of the same kind, else from
constants measured on this machine; seconds come from measured rates, so they are estimates
and say so. Reading the store for a plan never writes it: :func:`peek` opens the database
read-only and not at all when it is absent (a dry run leaves no folder behind).

Standard library and DuckDB only: the commands that plan are heavy anyway, but this module is
imported before any of their work starts.
"""
from __future__ import annotations

import math
import os
import shutil
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

from dataset.core.errors import Refused
from dataset.core.progress import duration_text

if TYPE_CHECKING:
    import duckdb

    from dataset.core.store import Store

#: Free disk asked for beyond the estimate: the estimate is a mean over measured blobs (a class
#: of bigger shapes compresses worse: 2,080 B per 128² car view, 2,853 B per couch view), and a
#: full disk half-way through a job is worse than a refusal before it.
HEADROOM = 1.25
RESERVE_BYTES = 64 * 2**20

#: The rates in the estimators were measured with this many workers on this 2-core machine
#: (shared with other jobs); a run with N workers on N or more cores is taken to be N/2 times
#: faster, which holds for the per-object jobs (they share nothing) and not beyond the cores.
MEASURED_WORKERS = 2


class DiskShort(Refused):
    """The disk has less free space than the plan needs (exit 2, before anything is written)."""


@dataclass(frozen=True)
class Step:
    """One step of a job: how much is left to do, what it will store and how long it takes."""
    name: str
    items: int                 # left to do (objects, responses, views)
    unit: str = "objects"
    images: int = 0            # images the step makes (depth or shaded views)
    bytes: int = 0             # expected on disk when it is done
    seconds: float = 0.0       # expected wall time (an estimate)
    basis: str = ""            # where the bytes figure comes from
    verb: str = "to do"        # "24 objects to do"


@dataclass(frozen=True)
class Plan:
    """What a job will do, before it does it (see the module's docstring)."""
    job: str
    target: Path               # the folder it writes into: its disk is the one checked
    objects: int               # objects the job covers (done or not)
    steps: tuple[Step, ...]
    rates: str = ""            # where the seconds come from
    notes: tuple[str, ...] = ()

    @property
    def bytes(self) -> int:
        return sum(s.bytes for s in self.steps)

    @property
    def seconds(self) -> float:
        return sum(s.seconds for s in self.steps)

    @property
    def images(self) -> int:
        return sum(s.images for s in self.steps)

    @property
    def need_bytes(self) -> int:
        """Free disk asked for: the estimate with headroom, nothing when nothing is written."""
        return math.ceil(self.bytes * HEADROOM) + RESERVE_BYTES if self.bytes else 0

    def lines(self) -> list[str]:
        out = [f"plan: {self.job} (writes {self.target})",
               f"  objects: {self.objects:,}"]
        width = max([len(s.name) for s in self.steps] or [0])
        for s in self.steps:
            what = f"{s.items:,} {s.unit} {s.verb}"
            if s.images:
                what += f", {s.images:,} images"
            line = (f"  {s.name.ljust(width)}  {what}; {size_text(s.bytes)}, "
                    f"{duration_text(s.seconds)}")
            out.append(line + (f"  [{s.basis}]" if s.basis else ""))
        out.append(f"  total: {self.images:,} images, {size_text(self.bytes)} on disk, about "
                   f"{duration_text(self.seconds)} (estimate{'; ' + self.rates if self.rates else ''})")
        out += [f"  note: {n}" for n in self.notes]
        return out


def size_text(n: float) -> str:
    """Bytes for people: 1.2 MB, 9.8 GB (decimal units, as `df -H`)."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} B"


def speedup(workers: int | None) -> float:
    """How much faster than the measured rates `workers` run here (at most the cores)."""
    cores = os.cpu_count() or 1
    return max(1, min(workers or cores, cores)) / MEASURED_WORKERS


def free_bytes(path: str | Path) -> int:
    """Free bytes on the file system that holds `path`, or would hold it (nearest existing folder)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return shutil.disk_usage(p).free


def check_disk(path: str | Path, need: int, job: str = "the job") -> int:
    """Refuse (``DiskShort``, exit 2) unless `path`'s disk has `need` bytes free; returns the free bytes."""
    free = free_bytes(path)
    if need and free < need:
        raise DiskShort(f"{job} needs about {size_text(need)} free on the disk of {path} (the "
                        f"estimate plus {HEADROOM - 1:.0%} headroom and {size_text(RESERVE_BYTES)}), "
                        f"but only {size_text(free)} is free; nothing was written. Free some space "
                        f"or choose another folder (--store)")
    return free


def announce(plan: Plan, dry_run: bool, out=None) -> bool:
    """Print the plan and check the disk; True when the command should stop here (a dry run).

    A short disk refuses the job (``DiskShort``); a dry run only says that it would."""
    out = out or sys.stdout
    for line in plan.lines():
        print(line, file=out)
    free = free_bytes(plan.target)
    if plan.need_bytes:
        print(f"  disk: needs {size_text(plan.need_bytes)} free, {size_text(free)} free", file=out)
    if dry_run:
        if plan.need_bytes > free:
            print("  the disk is short: without --dry-run this job would be refused", file=out)
        print("dry run: nothing was written", file=out)
        out.flush()
        return True
    out.flush()
    check_disk(plan.target, plan.need_bytes, plan.job)
    return False


# ----------------------------------------------------------------------------- reading for a plan

@contextmanager
def peek(store: "Store") -> Iterator["duckdb.DuckDBPyConnection | None"]:
    """A read-only connection to the store's database, or None when it has none yet.

    Unlike ``Store.read`` it creates nothing (no folder, no schema): a plan and a dry run
    leave the store as they found it."""
    if not store.db_path.is_file():
        yield None
        return
    import duckdb
    con = store.retry_on_lock(lambda: duckdb.connect(str(store.db_path), read_only=True))
    try:
        yield con
    finally:
        con.close()


def query(con: "duckdb.DuckDBPyConnection | None", sql: str,
          params: Sequence[Any] = ()) -> list[tuple]:
    """Rows of `sql`, or none when there is no database or it lacks the table (an older or
    empty store: everything is still to do)."""
    if con is None:
        return []
    import duckdb
    try:
        return con.execute(sql, list(params)).fetchall()
    except duckdb.CatalogException:
        return []


def blob_bytes(store: "Store", rows: Sequence[tuple[str, int]]) -> float | None:
    """Mean bytes per unit of the blobs `(digest, units)` (e.g. a render and its views), from
    their files; None when none of them is on disk."""
    size = units = 0
    for digest, n in rows:
        try:
            size += store.blob_path(digest).stat().st_size
        except OSError:
            continue
        units += int(n)
    return size / units if units else None
