"""The result tables: one Parquet file per run and table, queryable with SQL.

``STORE/tables/results/<table>/<run_id>.parquet`` appears as ``results.<table>`` in
``python -m dataset sql``. Tables:

* ``runs``: run_id, snapshot, config (JSON), code_version, started, wall_seconds
* ``metrics``: run_id, class, condition, model, metric, attribute, value, ci_low, ci_high, n
* ``trials``: run_id, class, condition, model, response_id, text, candidates, target_index,
  scores, chosen, correct (one row per retrieval trial and model)

Writing a run's tables again (the same run evaluated twice) replaces its files atomically.
"""
from __future__ import annotations

import fcntl
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pandas as pd

TABLES = ("runs", "metrics", "trials")
METRIC_COLUMNS = ["run_id", "class", "condition", "model", "metric", "attribute", "value",
                  "ci_low", "ci_high", "n"]


def table_dir(store, table: str) -> Path:
    from training.runs import results_dir
    return results_dir(store, table)


@contextmanager
def publishing(store, run_id: str) -> Iterator[None]:
    """Held while one evaluation reads a run's published rows and replaces them (an exclusive
    ``flock`` on ``results/.<run_id>.lock``): two evaluations of one run (two scene layouts at
    once) publish one after the other, so neither drops the rows the other just wrote."""
    folder = table_dir(store, "runs")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder.parent / f".{run_id}.lock"
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o600)
    except OSError as exc:
        raise ValueError(f"{path}: cannot be opened as the run's results lock ({exc.strerror}: "
                         f"a link or not a plain file?); remove it, it holds nothing") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)   # releases the lock


def write(store, table: str, run_id: str, frame: pd.DataFrame) -> Path:
    """One run's rows of one result table, replaced whole (``write_all`` for several)."""
    return write_all(store, run_id, {table: frame})[table]


def write_all(store, run_id: str, frames: dict[str, pd.DataFrame]) -> dict[str, Path]:
    """Publish a run's result tables together: every file is written to a temporary name
    first, and only when all are written are they renamed into place, ``runs`` last (a run
    listed there has its rows). A failed write (a full disk, a bad
    frame) removes the temporary files and leaves the published tables as they were."""
    unknown = [t for t in frames if t not in TABLES]
    if unknown:
        raise ValueError(f"unknown result table(s) {unknown}; expected one of {TABLES}")
    order = sorted(frames, key=lambda t: t == "runs")      # runs last, whatever the caller's order
    staged: dict[str, tuple[Path, Path]] = {}
    try:
        for table in order:
            frame = frames[table]
            path = table_dir(store, table) / f"{run_id}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            staged[table] = (tmp, path)
            frame.to_parquet(tmp, index=False)
        for tmp, path in staged.values():
            os.replace(tmp, path)
    finally:   # what was not renamed (a failed write or rename) leaves no temporary file
        for tmp, _ in staged.values():
            tmp.unlink(missing_ok=True)
    return {t: path for t, (_, path) in staged.items()}


def published(store, table: str) -> pd.DataFrame | None:
    """``results.<table>`` as the SQL console shows it (every run's file, columns matched by
    name), or None when no run has published it: what the app and the reports display."""
    from dataset.snapshot.sql import run_sql
    if not re.fullmatch(r"[a-z_][a-z0-9_]*", table):
        raise ValueError(f"invalid result table name {table!r}")
    folder = table_dir(store, table)
    if not folder.is_dir() or not any(folder.glob("*.parquet")):
        return None
    return run_sql(store, f"SELECT * FROM results.{table}")


def read(store, table: str, run_id: str | None = None) -> pd.DataFrame:
    """One run's rows (or every run's) of a result table; empty if none were written."""
    folder = table_dir(store, table)
    files = [folder / f"{run_id}.parquet"] if run_id else sorted(folder.glob("*.parquet"))
    frames = [pd.read_parquet(f) for f in files if f.exists()]
    return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def resolve_run(store, run: str) -> str:
    """A run id from ``latest`` (the newest evaluated run) or a unique id prefix; decided by the
    run API's one rule (``training.runs.resolve``)."""
    from training.runs import resolve
    runs = read(store, "runs")
    if runs.empty:
        raise ValueError(f"no evaluated runs in {store.root}; run `python -m training.run "
                         f"--snapshot NAME` first")
    try:
        return resolve(list(zip(runs["started"], runs["run_id"].astype(str))), run, "evaluated")
    except FileNotFoundError as exc:
        raise ValueError(str(exc)) from None
