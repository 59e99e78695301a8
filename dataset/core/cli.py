"""Shared command-line plumbing: the --store and executor options, and printing result rows.

Only the standard library and the store are imported here: every command's start-up pays for
this module, and `python -m dataset sql` should cost little more than DuckDB itself.
"""
from __future__ import annotations

import argparse
import csv
import datetime as dt
import decimal
import json
import math
import os
import re
import shlex
import signal
import socket
import sys
import threading
import time
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any, Callable, Iterator, Sequence

from dataset.core import progress
from dataset.core.errors import (EXIT_ERROR, EXIT_OK, EXIT_REFUSED,
                                  GroundingError, Refused)
from dataset.core.text import one_line_safe, spreadsheet_safe, terminal_safe
from dataset.core.store import STORE_ENV, Store, default_store_path

if TYPE_CHECKING:
    import pandas as pd

FORMATS = ("table", "csv", "json")


def add_store_argument(parser: argparse.ArgumentParser, dest: str = "store") -> None:
    """The one `--store` option (every command's; `dest` where a namespace needs another name)."""
    parser.add_argument("--store", dest=dest, default=None, metavar="DIR",
                        help=f"store folder (default: ${STORE_ENV} or ./store; now "
                             f"{default_store_path()})")


def open_store(args: argparse.Namespace) -> Store:
    return Store(args.store) if args.store else Store()


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--executor", choices=["local", "ray"], default="local",
                        help="local process pool (default) or Ray")
    parser.add_argument("--workers", type=int, default=None, help="worker processes / Ray CPUs")
    parser.add_argument("--ray-address", default=None, help="Ray cluster address (ray://…)")


def _plain(value: Any) -> Any:
    """A JSON-ready value: dates as ISO strings, decimals as floats, NaN as null."""
    if isinstance(value, (dt.datetime, dt.date, dt.time)):
        return value.isoformat()
    if isinstance(value, decimal.Decimal):
        return float(value)
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, (bytes, bytearray, memoryview)):
        return bytes(value).hex()
    if hasattr(value, "item"):  # numpy scalars
        return _plain(value.item())
    return value


def _cell(value: Any, floatfmt: str) -> str:
    if value is None:
        return "NULL"
    if isinstance(value, float):
        return "NaN" if math.isnan(value) else floatfmt.format(value)
    text = one_line_safe(str(value))
    return text if len(text) <= 80 else text[:77] + "..."


def _csv_cell(value: Any) -> Any:
    """A CSV cell a spreadsheet shows as text and a terminal as characters (issue 26.7)."""
    value = _plain(value)
    return spreadsheet_safe(terminal_safe(value)) if isinstance(value, str) else value


def print_rows(columns: Sequence[str], rows: Sequence[Sequence[Any]], fmt: str = "table",
               floatfmt: str = "{:.4f}", out=None) -> None:
    """Print query results as an aligned table, CSV or a JSON list of records.

    Stored text is someone's input: control and bidirectional characters are shown as escapes,
    never sent to the terminal (JSON escapes them itself), a table cell shows its tabs and
    newlines as `\\t` and `\\n` (so no value can draw rows of its own), and a CSV cell that a spreadsheet would run as a
    formula (`=`, `+`, `-`, `@`, tab, CR first) gets a leading `'`, headers included.
    """
    out = out or sys.stdout
    if fmt == "csv":
        w = csv.writer(out, lineterminator="\n")
        w.writerow([_csv_cell(str(c)) for c in columns])
        w.writerows([["" if v is None else _csv_cell(v) for v in r] for r in rows])
    elif fmt == "json":
        print(json.dumps([{c: _plain(v) for c, v in zip(columns, r)} for r in rows], indent=2,
                         default=str), file=out)
    elif not rows:
        print("(no rows)", file=out)
    else:
        cells = [[_cell(_plain(v), floatfmt) for v in r] for r in rows]
        numeric = [all(isinstance(_plain(r[i]), (int, float)) or r[i] is None for r in rows)
                   for i in range(len(columns))]
        widths = [max(len(one_line_safe(str(c))), *(len(r[i]) for r in cells))
                  for i, c in enumerate(columns)]
        def line(values):
            return "  ".join(v.rjust(w) if num else v.ljust(w)
                             for v, w, num in zip(values, widths, numeric)).rstrip()
        print(line([one_line_safe(str(c)) for c in columns]), file=out)
        for r in cells:
            print(line(r), file=out)


def print_table(df: "pd.DataFrame", fmt: str = "table", floatfmt: str = "{:.4f}") -> None:
    """`print_rows` for a DataFrame (commands that computed one anyway)."""
    print_rows([str(c) for c in df.columns], list(df.itertuples(index=False, name=None)), fmt,
               floatfmt)


class CtrlC:
    """Ctrl-C as one KeyboardInterrupt that always reaches the command's handler, promptly.

    Two things get in the way. Python drops an exception raised where it cannot propagate (an
    at-fork hook while a pool starts its workers, a `__del__`), printing "Exception ignored" and
    carrying on; and a DuckDB query runs in native code that never sees the interrupt. So a
    watcher thread learns of each SIGINT through Python's wakeup fd, asks registered long calls
    to stop (`dataset.core.progress.request_stop`), and repeats the signal every second until the
    command says it has `handled()` it; dropped KeyboardInterrupts are not printed. Only the
    process that installed it raises: forked workers leave Ctrl-C to their parent.

    SIGTERM (`kill`, `timeout`, a batch scheduler) is handled the same way, so a job stopped
    by one also says what it kept and exits 143 instead of dying mid-report; a forked worker
    that inherited the handler dies of it as before (its parent reports).
    """

    def __init__(self, repeat_every: float = 1.0):
        self.repeat_every = repeat_every
        self._handled = threading.Event()
        self._read, self._write = socket.socketpair()
        self._write.setblocking(False)
        # Held while a repeat is sent and until it has landed: `handled` and `uninstall` take
        # it before changing the handlers, so no repeat reaches the handler restored after
        # the command (Python's default one, which made a process that had reported "interrupted
        # (SIGTERM)" and returned 143 die of that SIGINT instead: exit -2).
        self._repeating = threading.Lock()

    def install(self) -> None:
        self._pid = os.getpid()
        self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        self._previous_term = signal.signal(signal.SIGTERM, self._on_sigterm)
        self._previous_fd = signal.set_wakeup_fd(self._write.fileno(), warn_on_full_buffer=False)
        self._previous_hook = sys.unraisablehook
        sys.unraisablehook = self._unraisable
        threading.Thread(target=self._watch, daemon=True, name="ctrl-c").start()

    def uninstall(self) -> None:
        self._quiet()
        signal.signal(signal.SIGINT, self._previous)
        signal.signal(signal.SIGTERM, self._previous_term)
        signal.set_wakeup_fd(self._previous_fd)
        sys.unraisablehook = self._previous_hook
        self._write.close()  # ends the watcher

    def _on_sigint(self, signum, frame) -> None:
        # A forked pool worker inherits this handler until its initializer ignores SIGINT; a
        # Ctrl-C landing in between must not make it unwind the parent's stack it was forked on.
        if os.getpid() == self._pid and not self._handled.is_set():
            progress.request_stop(cut_short=False, signum=signal.SIGINT)  # before any error
            raise KeyboardInterrupt

    def _on_sigterm(self, signum, frame) -> None:
        if os.getpid() != self._pid:  # a forked worker: die of it, as without this handler
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        if not self._handled.is_set():
            progress.request_stop(cut_short=False, signum=signal.SIGTERM)
            raise KeyboardInterrupt

    def _unraisable(self, unraisable) -> None:
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            self._previous_hook(unraisable)

    def _watch(self) -> None:
        try:
            while True:
                data = self._read.recv(64)
                if not data:
                    return  # uninstalled
                if signal.SIGINT in data or signal.SIGTERM in data:
                    break
        except OSError:
            return
        while not self._handled.is_set():
            progress.request_stop()
            if self._handled.wait(self.repeat_every):
                break
            with self._repeating:   # `handled` may have come since the wait timed out
                if self._handled.is_set():
                    break
                os.kill(os.getpid(), signal.SIGINT)
                self._landed(signal.SIGINT)

    def _landed(self, signum: int, timeout: float = 0.25) -> None:
        """Wait until the signal just sent has reached Python's handler (it writes the
        signal's number to the wakeup fd after marking it pending): a signal still on its way
        when the lock is let go could meet the handler restored after the command. Bounded by
        ``timeout``: a SIGINT someone set to be ignored writes nothing."""
        deadline = time.monotonic() + timeout
        try:
            while (left := deadline - time.monotonic()) > 0:
                self._read.settimeout(left)
                data = self._read.recv(64)
                if not data or signum in data:   # landed, or uninstalled
                    return
        except OSError:   # timed out, or uninstalled
            return
        finally:
            try:
                self._read.settimeout(None)
            except OSError:
                pass

    def _quiet(self) -> None:
        """No more repeats from here on: the flag is set first (a repeat that lands now
        raises nothing), then the lock waits out one being sent."""
        self._handled.set()
        with self._repeating:
            pass

    def handled(self) -> None:
        """The command caught it: no more repeats, and a second Ctrl-C cannot cut the report."""
        self._quiet()
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)


@contextmanager
def ctrl_c() -> Iterator[CtrlC | None]:
    """`CtrlC` for the duration of a command (main thread only; elsewhere None)."""
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    state = CtrlC()
    state.install()
    try:
        yield state
    finally:
        state.uninstall()


# ----------------------------------------------------------------------------- one convention

# What every command reports as `error: …` (exit 1, or the error's own code) instead of a traceback.
USER_ERRORS = (GroundingError, FileNotFoundError, KeyError, ValueError, PermissionError)


@contextmanager
def refusing(kinds: tuple[type[BaseException], ...] = (GroundingError, ValueError,
                                                      FileNotFoundError)) -> Iterator[None]:
    """Around the checks a command makes on its request before any work: what they raise is a
    refusal (``Refused``, exit 2), with the same message (``dataset.core.errors``' one rule)."""
    try:
        yield
    except Refused:
        raise
    except kinds as exc:
        raise Refused(str(exc)) from None


class CommandParser(argparse.ArgumentParser):
    """argparse with the project's exit codes: a usage error is a refusal before any work, so it
    exits 2 (``EXIT_REFUSED``, ``dataset.core.errors``), as every other such refusal does."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        self.print_usage(sys.stderr)
        self.exit(EXIT_REFUSED, f"{self.prog}: error: {terminal_safe(message)}\n")


# ----------------------------------------------------------------------------- argument types
# Each is an argparse ``type=``: a bad value is a usage error at parse time (exit 2, the option
# named by argparse), before any store is opened or any work done.

#: A number as a value, not an option: argparse's own test takes ``-5`` and ``-.5`` but not
#: ``-1e3``, ``-inf`` or ``-nan``, so ``--cx -inf`` failed with "expected one argument" while
#: ``--cx=-inf`` parsed. Non-finite values then meet the command's own finite check.
NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$|^-(inf|infinity|nan)$",
                             re.IGNORECASE)


def allow_negative_numbers(parser: argparse.ArgumentParser) -> None:
    """Read every negative number (``-1e3``, ``-inf``) after an option as its value.

    Safe while the parser has no option that looks like a number (``-1``), which argparse
    checks itself: it then goes back to reading such words as options."""
    parser._negative_number_matcher = NEGATIVE_NUMBER   # argparse's hook for this test


def nonempty_text(what: str) -> Callable[[str], str]:
    """A ``type=`` for a name that must not be empty or blank (``--run ''`` is no run)."""
    def parse(text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"{what} must not be empty")
        return text
    return parse


def int_in(lo: int, hi: int) -> Callable[[str], int]:
    """A ``type=`` for an integer ``lo..hi``."""
    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer {lo:,}..{hi:,}, got "
                                             f"{text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value:,} is out of range: an integer "
                                             f"{lo:,}..{hi:,}")
        return value
    return parse


def int_list(lo: int, hi: int, least: int = 1, most: int = 100,
             why_least: str = "") -> Callable[[str], list[int]]:
    """A ``type=`` for comma-separated integers, each ``lo..hi``, ``least..most`` of them
    (``why_least`` says why fewer will not do, e.g. "a spread needs two")."""
    one = int_in(lo, hi)

    def parse(text: str) -> list[int]:
        values = [one(v) for v in text.split(",") if v.strip()]
        if not least <= len(values) <= most:
            raise argparse.ArgumentTypeError(
                f"give {least} to {most} comma-separated integers, got {len(values)}"
                + (f" ({why_least})" if why_least and len(values) < least else ""))
        return values
    return parse


def text_list(what: str, most: int = 100) -> Callable[[str], list[str]]:
    """A ``type=`` for comma-separated values, 1..``most`` non-empty ones."""
    def parse(text: str) -> list[str]:
        values = [v.strip() for v in text.split(",") if v.strip()]
        if not values:
            raise argparse.ArgumentTypeError(f"{what}: give at least one comma-separated value, "
                                             f"got {text!r}")
        if len(values) > most:
            raise argparse.ArgumentTypeError(f"{what}: at most {most} values, got {len(values)}")
        return values
    return parse


def existing_folder(text: str) -> str:
    """A ``type=`` for a folder that is read: it must exist and be a folder (not a file, a
    device such as /dev/zero, or a FIFO)."""
    import stat
    try:
        st = os.stat(text)
    except FileNotFoundError:
        raise argparse.ArgumentTypeError(f"no such folder {text!r}") from None
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} cannot be examined ({exc.strerror})") from None
    if not stat.S_ISDIR(st.st_mode):
        from dataset.core.safefile import kind_of
        kind = "a regular file" if stat.S_ISREG(st.st_mode) else kind_of(st.st_mode)
        raise argparse.ArgumentTypeError(f"{text!r} is {kind}, not a folder")
    return text


def command_parser(prog: str, description: str | None = None, store: bool = True) -> CommandParser:
    """The top-level parser of a `python -m …` command: the project's exit codes, and `--store`."""
    p = CommandParser(prog=prog, description=description)
    if store:
        add_store_argument(p)
    return p


def _report_interrupt(command: Sequence[str]) -> int:
    """One message for Ctrl-C or SIGTERM wherever it lands: what is kept, and how to go on.
    The exit code is 128 + the signal's number (130, 143: ``dataset.core.errors``)."""
    done = progress.finished()
    how = "SIGTERM" if progress.stop_signal() == signal.SIGTERM else "Ctrl-C"
    print(f"\ninterrupted ({how}).", file=sys.stderr)
    if done:
        print("Finished and kept:", file=sys.stderr)
        for line in done:
            print(f"  {line}", file=sys.stderr)
    else:
        print("Nothing was finished yet.", file=sys.stderr)
    print("Work in progress was rolled back; nothing is half-written. To resume, run the same "
          "command again (finished work is skipped):", file=sys.stderr)
    print("  " + shlex.join(["python", "-m", *command]), file=sys.stderr)
    return progress.interrupted_exit_code()


def run_command(main: Callable[[list[str]], int], argv: Sequence[str] | None, module: str) -> int:
    """Run one command the way every entry point does.

    Ctrl-C becomes exit 130 (SIGTERM 143) with what was kept and the line to resume with; a `USER_ERRORS`
    exception becomes `error: <message>` (control characters shown, not run) and its exit code;
    a closed pipe (`… | head`) ends quietly. Anything else is a bug and keeps its traceback.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    progress.reset()
    with ctrl_c() as interrupt:
        try:
            try:
                return main(argv)
            except BrokenPipeError:
                sys.stderr.close()
                return EXIT_OK
            except USER_ERRORS as exc:
                if progress.stop_requested():
                    raise
                message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
                print(f"error: {terminal_safe(str(message))}", file=sys.stderr)
                return getattr(exc, "exit_code", EXIT_ERROR)
        except BaseException as exc:
            # After Ctrl-C, whatever surfaces (KeyboardInterrupt, DuckDB's "Query interrupted",
            # a pool torn down mid-call) is the interruption, reported once.
            import duckdb
            if not (isinstance(exc, (KeyboardInterrupt, duckdb.InterruptException))
                    or (progress.stop_requested() and isinstance(exc, Exception))):
                raise
            if interrupt is not None:
                interrupt.handled()
            return _report_interrupt([module, *argv])
