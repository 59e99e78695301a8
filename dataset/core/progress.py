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
from typing import Any, Callable, Iterator

_finished: dict[str, str] = {}
_stop = threading.Event()
_signal: list[int] = []       # the signal that asked to stop (SIGINT or SIGTERM), first one only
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


def request_stop(cut_short: bool = True, signum: int | None = None) -> None:
    """Ask the command to stop (Ctrl-C, SIGTERM: `signum`); `cut_short` every registered long
    call. Any thread."""
    if signum is not None and not _signal:
        _signal.append(signum)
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


def stop_signal() -> int:
    """The signal that stopped the command: SIGTERM if that came first, else SIGINT (Ctrl-C,
    or a KeyboardInterrupt raised some other way)."""
    import signal
    return _signal[0] if _signal else int(signal.SIGINT)


def interrupted_exit_code() -> int:
    """The exit code of an interrupted command: 128 + the signal's number, the shells' rule
    (130 for Ctrl-C, 143 for SIGTERM; ``dataset.core.errors``)."""
    from dataset.core.errors import EXIT_INTERRUPTED, EXIT_TERMINATED
    import signal
    return EXIT_TERMINATED if stop_signal() == signal.SIGTERM else EXIT_INTERRUPTED


def reset() -> None:
    """Forget everything (for a new command in the same process)."""
    _finished.clear()
    _stop.clear()
    _signal.clear()


@contextmanager
def deferred_interrupt() -> Iterator[None]:
    """Ctrl-C and SIGTERM wait until the block is done (then raise KeyboardInterrupt as usual):
    for a few renames that publish together, so an interrupt leaves all of them or none. Main
    thread only; elsewhere the block runs unchanged."""
    import signal
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list = []
    held = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.signal(s, lambda signum, frame: caught.append(signum)) for s in held}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if caught:
        if signal.SIGTERM in caught:
            request_stop(cut_short=False, signum=signal.SIGTERM)
        raise KeyboardInterrupt


# ----------------------------------------------------------------------------- long stages

def duration_text(seconds: float) -> str:
    """Seconds for people: 45s, 3m12s, 2h05m00s."""
    s = int(round(max(seconds, 0.0)))
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m{s:02d}s" if h else (f"{m}m{s:02d}s" if m else f"{s}s")


class Progress:
    """The progress of one long stage (epochs, sweeps, job items), shown as the output allows.

    On a terminal: one tqdm bar per stage. Otherwise (a log file, ``nohup``, CI, a cluster job)
    tqdm would show nothing at all for the whole stage, so plain lines are printed instead, at a
    bounded rate: when another ``every_fraction`` of the work is done or ``every_seconds`` have
    passed since the last line, whichever comes first, and once at the end::

        [couch] HBEONet all views: epoch 12/20 (60%), train 0.1234, dev 0.2345, elapsed 3m12s, ETA 2m08s

    ``values`` given to :meth:`update` (losses) appear in the line and the bar's postfix.
    ``clock`` and ``stream`` exist for tests (a fake clock, a StringIO); ``terminal`` overrides
    the detection (default: ``stream.isatty()``). ``enabled=False`` shows nothing.
    """

    def __init__(self, total: int | None, desc: str, unit: str = "step", *, enabled: bool = True,
                 stream=None, terminal: bool | None = None,
                 clock: Callable[[], float] | None = None, every_seconds: float = 30.0,
                 every_fraction: float = 0.1):
        import sys
        import time
        self.total, self.desc, self.unit, self.enabled = total, desc, unit, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock or time.monotonic
        self.every_seconds, self.every_fraction = every_seconds, every_fraction
        self.done, self.values, self.lines, self._printed = 0, {}, 0, None
        self.start = self.last = self.clock()
        self._next_fraction = every_fraction
        self.bar = None
        if terminal is None:
            isatty = getattr(self.stream, "isatty", None)
            terminal = bool(isatty and isatty())
        self.terminal = terminal
        if enabled and terminal:
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream)

    def update(self, n: int = 1, **values: Any) -> None:
        if not self.enabled:
            return
        self.done += n
        self.values.update(values)
        if self.bar is not None:
            if values:
                self.bar.set_postfix({k: _shown(v) for k, v in values.items()}, refresh=False)
            self.bar.update(n)
            return
        now = self.clock()
        fraction = self.done / self.total if self.total else None
        due = now - self.last >= self.every_seconds
        if fraction is not None and fraction + 1e-12 >= self._next_fraction:
            due = True
            while self._next_fraction <= fraction + 1e-12:
                self._next_fraction += self.every_fraction
        if due:
            self._line(now)

    def _line(self, now: float, note: str = "") -> None:
        elapsed = now - self.start
        count = f"{self.unit} {self.done}" + (f"/{self.total}" if self.total else "")
        parts = [count + (f" ({100 * self.done / self.total:.0f}%)" if self.total else "")]
        parts += [f"{k} {_shown(v)}" for k, v in self.values.items()]
        parts.append(f"elapsed {duration_text(elapsed)}")
        if self.total and 0 < self.done < self.total:
            parts.append(f"ETA {duration_text(elapsed / self.done * (self.total - self.done))}")
        if note:
            parts.append(note)
        print(f"{self.desc}: " + ", ".join(parts), file=self.stream, flush=True)
        self.last, self._printed = now, self.done
        self.lines += 1

    def close(self, note: str = "") -> None:
        """End of the stage (early stopping included): the bar closes, or a last line says
        where it ended, unless the previous line already did."""
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif note or self._printed != self.done:
            self._line(self.clock(), note)
        self.enabled = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _shown(value: Any) -> str:
    return f"{value:.4f}" if isinstance(value, float) else str(value)
