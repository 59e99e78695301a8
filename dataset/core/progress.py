"""The running command's progress: what it has finished, and how to stop what it is doing.

Jobs commit their work in small transactions; each commit records here what is now stored
(`record("voxelize 64³", "120 of 360 objects stored")`). When Ctrl-C stops the command, the
CLI prints these lines, so the user knows what survived and that rerunning resumes from it.

A long call into native code (a DuckDB query) does not see Python's KeyboardInterrupt until it
returns, so it registers how to cut it short (`with stoppable(con.interrupt): …`); the CLI's
Ctrl-C handling calls `request_stop()` from another thread, which calls those.
Standard library only: every layer that commits work may use it.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Callable, Iterator

_finished: dict[str, str] = {}
_stop = threading.Event()
_stoppers: list[Callable[[], None]] = []
_lock = threading.Lock()


def record(step: str, what: str) -> None:
    """Set (or update) what `step` has finished so far."""
    _finished[step] = what


def finished() -> list[str]:
    """`step: what` lines, in the order the steps started."""
    return [f"{step}: {what}" for step, what in _finished.items()]


@contextmanager
def stoppable(stop: Callable[[], None]) -> Iterator[None]:
    """While the block runs, `request_stop()` calls `stop` (e.g. a DuckDB connection's interrupt)."""
    with _lock:
        _stoppers.append(stop)
    try:
        yield
    finally:
        with _lock:
            _stoppers.remove(stop)


def request_stop(cut_short: bool = True) -> None:
    """Ask the command to stop (Ctrl-C); `cut_short` every registered long call. Any thread."""
    _stop.set()
    if not cut_short:
        return
    with _lock:
        stoppers = list(_stoppers)
    for stop in stoppers:
        try:
            stop()
        except Exception:  # a call that just finished may refuse; stopping goes on
            pass


def stop_requested() -> bool:
    return _stop.is_set()


def reset() -> None:
    """Forget everything (for a new command in the same process)."""
    _finished.clear()
    _stop.clear()
