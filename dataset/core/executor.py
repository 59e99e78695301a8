"""One interface for running per-item work: a local process pool by default, Ray for clusters.

Workers only compute; they never touch the store. Results stream back to the calling process,
which writes them in small committed batches, so stopping a job (Ctrl-C, a crash, a killed node)
loses only the items in flight, and a rerun skips what is already stored.

Local workers never outlive the job: Ctrl-C is the parent's alone (workers ignore SIGINT), a
stopped job kills its workers instead of waiting for them, and a worker whose parent dies (even
by SIGKILL) is killed by the kernel (`PR_SET_PDEATHSIG` on Linux) or, failing that, exits
within a second by noticing it has been re-parented.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

from threadpoolctl import ThreadpoolController

from dataset.core.progress import Progress


@dataclass
class Outcome:
    key: Any
    result: Any = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


THREADS_ENV = "GBEO_WORKER_THREADS"
_POOLS = ThreadpoolController()  # inspecting the loaded libraries once; limits are then cheap


def worker_threads() -> int:
    """Threads one work item may use: 0 (all cores) in-process, a share of them in a worker.

    Native code (Embree's BVH builds and ray casts) takes every core by default; two pool
    workers doing that on two cores spend their time preempting each other.
    """
    return int(os.environ.get(THREADS_ENV, "0"))


def _set_worker_threads(n: int) -> None:
    """Give a worker process its share of the cores, for Embree and for BLAS/OpenMP alike.

    Idle OpenBLAS threads spin for a while after every small numpy call; in two workers on
    two cores that spinning took ~30% of the CPU from the ray casts (50 vs 37 ms per object).
    """
    os.environ[THREADS_ENV] = str(max(1, n))
    _POOLS.limit(limits=max(1, n))


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _init_worker(threads: int, parent_pid: int) -> None:
    """Pool worker set-up: its share of the cores, no Ctrl-C of its own, death with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent_pid)
    _set_worker_threads(threads)


def _die_with_parent(parent_pid: int) -> None:
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass  # the watchdog below still ends us
    if os.getppid() != parent_pid:  # the parent died before the kernel was told to tell us
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True,
                     name="parent-watchdog").start()


def _watch_parent(parent_pid: int, interval: float = 1.0) -> None:
    while os.getppid() == parent_pid:
        time.sleep(interval)
    os._exit(1)


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """End a pool now: drop queued items and kill the workers (their results would be lost)."""
    kill = getattr(pool, "kill_workers", None)  # Python >= 3.14
    if kill is not None:
        kill()
    else:
        for proc in list((getattr(pool, "_processes", None) or {}).values()):
            try:
                proc.kill()
            except (OSError, ValueError):
                pass
    try:
        pool.shutdown(wait=True, cancel_futures=True)
    except RuntimeError:  # interrupted while starting its manager thread: nothing to join
        pass


def _call(fn: Callable, key: Any, arg: Any) -> Outcome:
    try:
        return Outcome(key, fn(arg))
    except Exception as exc:  # a bad item is reported, the job goes on
        return Outcome(key, error=f"{type(exc).__name__}: {exc}")


def _bounded(items: Iterable[tuple[Any, Any]], submit: Callable, wait_some: Callable,
             max_in_flight: int, cancel: Callable = lambda handle: None
             ) -> Iterator[tuple[Any, Any]]:
    """Keep at most `max_in_flight` tasks submitted; yield (key, finished handle) as they end.

    Bounding what is in flight keeps memory flat on huge jobs and means an interrupted job
    loses only those tasks.
    """
    pending: dict = {}
    it = iter(items)
    exhausted = False
    try:
        while pending or not exhausted:
            while not exhausted and len(pending) < max_in_flight:
                try:
                    key, arg = next(it)
                except StopIteration:
                    exhausted = True
                    break
                pending[submit(key, arg)] = key
            if not pending:
                break
            for handle in wait_some(list(pending)):
                yield pending.pop(handle), handle
    finally:  # stopped early (Ctrl-C, an error downstream): drop what is still in flight
        for handle in pending:
            cancel(handle)


class LocalExecutor:
    """A process pool (or in-process when workers == 1, which is easiest to debug)."""

    name = "local"

    def __init__(self, workers: int | None = None, max_in_flight: int | None = None):
        self.workers = workers or max(1, min(os.cpu_count() or 1, 8))
        self.max_in_flight = max_in_flight or self.workers * 4

    def map(self, fn: Callable, items: Iterable[tuple[Any, Any]], total: int | None = None,
            desc: str = "") -> Iterator[Outcome]:
        with Progress(total, desc or "items", "item") as bar:
            if self.workers == 1:
                for key, arg in items:
                    with _POOLS.limit(limits=1, user_api="blas"):  # items are small numpy work
                        out = _call(fn, key, arg)
                    yield out
                    bar.update()
                return
            share = (os.cpu_count() or 1) // self.workers
            pool = ProcessPoolExecutor(self.workers, initializer=_init_worker,
                                       initargs=(share, os.getpid()))
            submit = lambda key, arg: pool.submit(_call, fn, key, arg)  # noqa: E731
            wait_some = lambda fs: wait(fs, return_when=FIRST_COMPLETED)[0]  # noqa: E731
            try:
                for _, future in _bounded(items, submit, wait_some, self.max_in_flight,
                                          cancel=lambda f: f.cancel()):
                    yield future.result()
                    bar.update()
            except BaseException:  # Ctrl-C, an error, or the caller stopped iterating
                _stop_pool(pool)
                raise
            pool.shutdown(wait=True)


def _ray_call(fn: Callable, key: Any, arg: Any) -> Outcome:
    _set_worker_threads(1)
    return _call(fn, key, arg)


class RayExecutor:
    """Ray tasks; `address=None` starts (or joins) a local Ray, e.g. `ray.init(num_cpus=2)`."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None,
                 max_in_flight: int = 64):
        try:
            import ray
        except ImportError as exc:
            raise RuntimeError("the Ray executor needs the optional extra: "
                               "pip install -e '.[distributed]'") from exc
        self.ray = ray
        if not ray.is_initialized():
            kwargs = {"address": address} if address else {"num_cpus": num_cpus}
            ray.init(include_dashboard=False, ignore_reinit_error=True,
                     log_to_driver=False, **kwargs)
        self.max_in_flight = max_in_flight
        self._remote = ray.remote(_ray_call)  # a Ray task holds one CPU

    def map(self, fn: Callable, items: Iterable[tuple[Any, Any]], total: int | None = None,
            desc: str = "") -> Iterator[Outcome]:
        ray = self.ray
        fn_ref = ray.put(fn)
        submit = lambda key, arg: self._remote.remote(fn_ref, key, arg)  # noqa: E731
        wait_some = lambda refs: ray.wait(refs, num_returns=1)[0]  # noqa: E731
        with Progress(total, desc or "items", "item") as bar:
            for key, ref in _bounded(items, submit, wait_some, self.max_in_flight,
                                     cancel=lambda r: ray.cancel(r, force=True)):
                try:
                    yield ray.get(ref)
                except Exception:  # the worker itself died
                    yield Outcome(key, error=f"ray task failed: {traceback.format_exc(limit=1)}")
                bar.update()


def make_executor(name: str = "local", workers: int | None = None,
                  ray_address: str | None = None) -> LocalExecutor | RayExecutor:
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(ray_address, num_cpus=workers)
    raise ValueError(f"unknown executor {name!r}; expected 'local' or 'ray'")
