"""Run one SQL console query in a child process that cannot outgrow its time and memory limits.

Why a process (issue 37.1): DuckDB's interrupt and its `memory_limit` do not reach inside the
evaluation of one expression. `list_sum(range(150000000))` ran on at 13.9 GB past a 2 s, 200MB
limit; `regexp_replace` over a 100 MB string ignored the interrupt for 19 s. Only the operating
system stops such a query, so each query runs in a child process that it can stop:

* **Memory.** Once its DuckDB connection is open, and before the user's statement is even
  parsed, the child caps its own address space (RLIMIT_AS) at what it has mapped then, plus the
  memory limit, plus a margin for DuckDB's per-thread arenas (`cap_memory`). An allocation
  past it fails inside DuckDB, which reports an out-of-memory error; the child turns that into
  the limit's message. A child that dies of it instead is reported the same way.
* **Time.** The parent kills the child's whole process group at the deadline (SIGKILL: nothing
  in the child can delay it), counted from the child's start, so every query of the console
  ends within its time limit plus the time to start. The child also dies with its parent
  (PR_SET_PDEATHSIG, and a watchdog thread where that is missing): no query outlives its caller.
* **Results** come back through a pipe as length-prefixed pickles, at most the memory limit in
  bytes (the parent then holds no more than that). The parent unpickles with an allow-list of
  the classes DuckDB returns (numbers, text, bytes, dates and times, Decimal, UUID), so even a
  child gone wrong cannot make the parent run code.

How the child starts: by `fork` when this process has no thread but Python's own (the command
line: the parent has imported DuckDB but opened no connection, so no DuckDB or native pool lock
can be copied held; a fork costs a millisecond, so `python -m dataset sql` still starts as fast
as DuckDB itself); otherwise as a fresh interpreter, `python -m dataset.snapshot.sandbox`
(`spawn`, about a quarter of a second more), which is what the app's server gets: it runs many
threads and holds DuckDB connections, where a fork could deadlock.

A job is a function `module:name` called in the child as `job(emit, limit, **kwargs)`. It calls
`emit(frame)` for each piece of its result and `cap_memory(limit)` once its session is ready;
an exception it raises reaches the parent as an ("error", kind, message) frame. A job may end
with a ("done",) frame once its answer is complete: the parent then kills the child at once
instead of waiting for it to close its session (15-20 ms of every command's start-up).
"""
from __future__ import annotations

import io
import json
import os
import pickle
import select
import signal
import struct
import sys
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Generator, Iterator

from dataset.snapshot.sqllimits import Limits

if TYPE_CHECKING:
    import subprocess

START_METHODS = ("auto", "fork", "spawn")
HEADER = struct.Struct(">Q")
READ_CHUNK = 1 << 20
PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
# Address space a query may map beyond its limit: DuckDB's worker threads each map a stack and
# an allocator arena whether or not the query needs the memory (measured: about 36 MiB each).
MARGIN_BYTES = 64 << 20
PER_THREAD_BYTES = 48 << 20
# DuckDB's worker threads in a query's process. DuckDB's default is one per core, so the margin
# above (and the arenas its threads leave mapped) grew with the host: 64 cores let a 1GB limit
# map about 4.1 GB. A console query runs on at most this many, whatever the machine.
MAX_THREADS = 4
CHILD_THREADS = max(1, min(os.cpu_count() or 1, MAX_THREADS))
# Errors a job may raise that reach the caller as themselves (by class name); anything else is
# a bug in the child and comes back with its traceback.
KNOWN_ERRORS = ("WriteRefused", "QueryLimitError", "Refused", "GroundingError", "ValueError",
                "PermissionError", "FileNotFoundError", "KeyError")


class ChildFailed(RuntimeError):
    """The query's process failed in a way no error frame explains (a bug: its traceback)."""


def _only_python_threads() -> bool:
    """True when every OS thread of this process is a Python thread (Linux; else False)."""
    try:
        return len(os.listdir("/proc/self/task")) <= threading.active_count()
    except OSError:
        return False


def start_method(start: str = "auto") -> str:
    """`fork` or `spawn`: `auto` forks only a process whose threads are all Python's own."""
    if start not in START_METHODS:
        raise ValueError(f"start must be one of {START_METHODS}, got {start!r}")
    if start == "auto":
        return "fork" if hasattr(os, "fork") and _only_python_threads() else "spawn"
    return start


def run(job: str, kwargs: dict, limit: Limits, start: str = "auto") -> Iterator[tuple]:
    """The frames `job` emits in a child process under `limit`, in order.

    QueryLimitError when the child runs past the deadline, sends more than the memory limit or
    dies without an answer; ChildFailed for a bug in it. Leaving the loop early (or any error)
    kills the child; it never outlives this generator.
    """
    method = start_method(start)
    read_fd, write_fd = os.pipe()
    started = time.monotonic()
    request = {"job": job, "kwargs": kwargs, "limit": limit.as_dict()}
    proc: subprocess.Popen | None = None
    pid = 0
    try:
        if method == "fork":
            pid = _fork(request, read_fd, write_fd)
        else:
            proc = _spawn(request, write_fd)
            pid = proc.pid
        os.close(write_fd)
        write_fd = -1
        complete = yield from _read_frames(read_fd, started + limit.seconds, limit)
        if complete == "done":
            return  # the answer is whole; `finally` kills the child still closing its session
        status = _reap(pid, started + limit.seconds)
        if status is not None:
            pid = 0
            if status != 0:
                raise _died(status, limit)
        if not complete:
            raise ChildFailed("the query's process ended in the middle of its answer")
    finally:
        if write_fd >= 0:
            os.close(write_fd)
        os.close(read_fd)
        if pid:
            _kill(pid)
        if proc is not None:
            proc.returncode = 0  # reaped here, so that Popen never waits for it again
            if proc.stdin is not None:
                proc.stdin.close()


def _fork(request: dict, read_fd: int, write_fd: int) -> int:
    parent = os.getpid()
    pid = os.fork()
    if pid == 0:  # the child: never return into the parent's stack
        code = 1
        try:
            os.setpgid(0, 0)
            os.close(read_fd)
            try:  # the parent's Ctrl-C and SIGTERM handling is not ours: default, no wakeup fd
                signal.set_wakeup_fd(-1)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
            except ValueError:  # not the main thread
                pass
            code = _child(request, write_fd, parent)
        finally:
            os._exit(code)
    try:
        os.setpgid(pid, pid)  # also here: the parent may kill before the child got to it
    except OSError:
        pass
    return pid


def _spawn(request: dict, write_fd: int) -> subprocess.Popen:
    import subprocess
    # The child imports this package from where this process found it, installed or not.
    here = str(Path(__file__).resolve().parents[2])
    path = os.pathsep.join([here, *filter(None, [os.environ.get("PYTHONPATH")])])
    proc = subprocess.Popen([sys.executable, "-m", "dataset.snapshot.sandbox", str(write_fd),
                             str(os.getpid())], stdin=subprocess.PIPE, pass_fds=(write_fd,),
                            start_new_session=True, close_fds=True,
                            env={**os.environ, "PYTHONPATH": path})
    try:
        proc.stdin.write(json.dumps(request).encode())
        proc.stdin.close()
    except BrokenPipeError:  # it died at once; the empty pipe and its status say why
        pass
    return proc


def _read_frames(fd: int, deadline: float, limit: Limits) -> Generator[tuple, None, bool | str]:
    """Yield each frame the child sends until it closes the pipe (return True, or False when it
    closed it in the middle of a frame) or sends ("done",) (return "done")."""
    buf = bytearray()
    total = 0
    budget = limit.memory_bytes + HEADER.size
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise limit.time_exceeded()
        ready, _, _ = select.select([fd], [], [], left)
        if not ready:
            continue
        chunk = os.read(fd, READ_CHUNK)
        if not chunk:
            return not buf  # a truncated frame: the child died mid-write; its status says why
        total += len(chunk)
        if total > budget:
            raise limit.result_exceeded()
        buf += chunk
        while len(buf) >= HEADER.size:
            (size,) = HEADER.unpack_from(buf)
            if len(buf) < HEADER.size + size:
                break
            frame = _loads(bytes(buf[HEADER.size:HEADER.size + size]))
            del buf[:HEADER.size + size]
            if frame == ("done",):
                return "done"
            yield frame


def _reap(pid: int, deadline: float) -> int | None:
    """The child's wait status once it exits (it closed its pipe, so it is ending)."""
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return status
        if time.monotonic() > deadline:
            return None  # the caller kills it; its answer was complete
        time.sleep(0.005)


def _kill(pid: int) -> None:
    """SIGKILL the child's process group (the child and anything it started), then reap it."""
    for target in (lambda: os.killpg(pid, signal.SIGKILL), lambda: os.kill(pid, signal.SIGKILL)):
        try:
            target()
            break
        except (ProcessLookupError, PermissionError):
            continue
    try:
        os.waitpid(pid, 0)
    except ChildProcessError:
        pass


def _died(status: int, limit: Limits) -> Exception:
    if os.WIFSIGNALED(status):
        name = signal.Signals(os.WTERMSIG(status)).name
        exc = limit.memory_exceeded()
        exc.args = (f"{exc.args[0]} (the query's process ended by {name})",)
        return exc
    return ChildFailed(f"the query's process exited with status {os.waitstatus_to_exitcode(status)} "
                       f"without an answer")


# --------------------------------------------------------------------------- what comes back

_ALLOWED = {("datetime", n) for n in ("datetime", "date", "time", "timedelta", "timezone")} | {
    ("decimal", "Decimal"), ("uuid", "UUID"), ("zoneinfo", "ZoneInfo"),
    ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
    ("builtins", "bytearray")}


def _zoneinfo_getattr(obj: Any, name: str) -> Any:
    """The one `getattr` a result needs: how ZoneInfo pickles itself (`ZoneInfo._unpickle`)."""
    import zoneinfo
    if obj is zoneinfo.ZoneInfo and name == "_unpickle":
        return zoneinfo.ZoneInfo._unpickle
    raise pickle.UnpicklingError(f"refused in a query result: getattr(.., {name!r})")


class _ResultUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) == ("builtins", "getattr"):
            return _zoneinfo_getattr
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused in a query result: {module}.{name}")


def _loads(data: bytes) -> tuple:
    return _ResultUnpickler(io.BytesIO(data)).load()


# --------------------------------------------------------------------------- the child's side

def cap_memory(limit: Limits, threads: int = 1) -> None:
    """Cap this process's address space at what it maps now plus `limit`'s memory and a margin
    for `threads` allocator arenas (at most `MAX_THREADS`: the margin never grows with the
    host's cores; a job first sets its session to `CHILD_THREADS`). Called by a job once its
    connection is open."""
    import resource
    with open("/proc/self/statm") as f:
        mapped = int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    arenas = min(max(1, threads), MAX_THREADS)
    cap = mapped + limit.memory_bytes + MARGIN_BYTES + PER_THREAD_BYTES * arenas
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))


def _emitter(fd: int) -> Callable[[tuple], None]:
    def emit(frame: tuple) -> None:
        data = pickle.dumps(frame, protocol=pickle.HIGHEST_PROTOCOL)
        view = memoryview(HEADER.pack(len(data)) + data)
        while view:
            try:
                view = view[os.write(fd, view):]
            except BrokenPipeError:  # the parent gave up on us
                os._exit(1)
    return emit


def _die_with_parent(parent: int) -> None:
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's; it kills us
    except ValueError:  # not the main thread (cannot happen in a fresh or forked child)
        pass
    if sys.platform.startswith("linux"):
        import ctypes
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)
    threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _error_kind(exc: BaseException) -> str | None:
    import duckdb
    if isinstance(exc, duckdb.Error):
        return "duckdb." + type(exc).__name__
    for cls in type(exc).__mro__:
        if cls.__name__ in KNOWN_ERRORS:
            return cls.__name__
    return None


def _child(request: dict, fd: int, parent: int) -> int:
    """Run the request's job, sending its frames and then its error, if any, on `fd`."""
    import importlib
    import traceback
    _die_with_parent(parent)
    emit = _emitter(fd)
    try:
        limit = Limits(**request["limit"])
        module, name = request["job"].split(":")
        job = getattr(importlib.import_module(module), name)
        job(emit, limit, **request["kwargs"])
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
        kind = _error_kind(exc)
        message = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)
        try:
            emit(("error", kind or "bug", message if kind else traceback.format_exc()))
        except MemoryError:
            emit(("error", "QueryLimitError", str(Limits(**request["limit"]).memory_exceeded())))
        return 0
    return 0


def _main(argv: list[str]) -> int:
    """`python -m dataset.snapshot.sandbox FD PARENT_PID`, the request as JSON on stdin."""
    fd, parent = int(argv[0]), int(argv[1])
    request = json.loads(sys.stdin.buffer.read())
    return _child(request, fd, parent)


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
