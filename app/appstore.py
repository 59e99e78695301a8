"""The app's handle on the store: one shared, briefly held DuckDB connection per process.

Streamlit serves every session from a thread of one process, and two things about DuckDB shape
how those threads reach the store:

* In one process, a read-only and a read-write connection to the same file cannot be open at
  once ("different configuration"), so the app opens read-write only, and a process-wide lock
  per store file serialises the threads (each gets a fresh cursor, and a write is one
  transaction on it).
* Opening the file costs 25-35 ms, more than a whole submission. So the connection *lingers*:
  it stays open while requests keep coming and is closed `linger` seconds after the last one.
  The file is exclusive to one process while open, so to keep the command line (a snapshot, an
  import) from starving behind a busy app, a connection held for `max_hold` seconds is closed
  and the app leaves the file alone for `yield_for` seconds, longer than the store's 0.2 s
  retry interval, so a waiting process gets its turn. While the app holds the file nobody else
  can write to it, so what the lingering connection sees is never stale.

Code that opens its own connection (`dataset.snapshot.sql.run_sql` attaches the file read-only) runs
inside `released()`, which closes the lingering connection and keeps the lock meanwhile.
"""
from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import duckdb

from dataset.core.store import Store, StoreLockedError


class _Lease:
    """The lock and the lingering connection of one store file in this process."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.con: duckdb.DuckDBPyConnection | None = None
        self.opened_at = 0.0
        self.last_used = 0.0
        self.quiet_until = 0.0
        self.closer: threading.Thread | None = None

    def close(self) -> None:
        with self.lock:
            if self.con is not None:
                try:
                    self.con.close()
                finally:
                    self.con = None


_LEASES: dict[str, _Lease] = {}
_LEASES_GUARD = threading.Lock()


def _lease_for(path: Path) -> _Lease:
    key = str(path.resolve())
    with _LEASES_GUARD:
        return _LEASES.setdefault(key, _Lease())


class AppStore(Store):
    """A `Store` for a multi-threaded server process (see the module doc)."""

    linger = 0.1      # close this long after the last use
    max_hold = 0.5    # ... or after holding the file this long under constant use
    yield_for = 0.25  # then leave the file to other processes this long (> their 0.2 s retry)

    def __init__(self, root: str | Path | None = None, **kwargs):
        super().__init__(root, **kwargs)
        self.root.mkdir(parents=True, exist_ok=True)
        self._lease = _lease_for(self.db_path)

    @property
    def lock(self) -> threading.RLock:
        return self._lease.lock

    # -- the lingering connection ---------------------------------------------------------
    def _cursor(self) -> duckdb.DuckDBPyConnection:
        """A cursor on the lingering connection, opening it if needed; call with the lock."""
        lease = self._lease
        now = time.monotonic()
        if lease.con is not None and now - lease.opened_at > self.max_hold:
            lease.close()
            lease.quiet_until = now + self.yield_for
        if lease.con is None:
            wait = lease.quiet_until - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # with the lock held on purpose: the whole process yields
            self.ensure_schema()  # a second read-write connection here would share the instance
            lease.con = self._connect(read_only=False)
            lease.opened_at = time.monotonic()
            if lease.closer is None or not lease.closer.is_alive():
                lease.closer = threading.Thread(target=self._close_when_idle, daemon=True,
                                                name=f"appstore-closer {self.root}")
                lease.closer.start()
        return lease.con.cursor()

    def _close_when_idle(self) -> None:
        lease = self._lease
        while True:
            time.sleep(self.linger / 2)
            with lease.lock:
                if lease.con is None:
                    return
                if time.monotonic() - lease.last_used >= self.linger:
                    lease.close()
                    return

    @contextmanager
    def _use(self) -> Iterator[duckdb.DuckDBPyConnection]:
        with self.lock:
            cur = self._cursor()
            try:
                yield cur
            except (duckdb.FatalException, duckdb.InternalException):
                self._lease.close()  # the database instance is unusable: reopen next time
                raise
            finally:
                try:
                    cur.close()
                except duckdb.Error:
                    pass
                self._lease.last_used = time.monotonic()

    @contextmanager
    def read(self) -> Iterator[duckdb.DuckDBPyConnection]:
        with self._use() as con:
            yield con

    @contextmanager
    def write(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """One transaction on the shared connection: all of the block commits, or nothing."""
        with self._use() as con:
            con.execute("BEGIN TRANSACTION")
            try:
                yield con
            except BaseException:
                con.execute("ROLLBACK")
                raise
            con.execute("COMMIT")

    @contextmanager
    def without_waiting(self, write: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:
        """The shared connection now, or `dataset.core.live.StoreBusy` at once (issue 38).

        For work the app may leave for later (moving answers from the live store, refreshing
        its view of the tables): another thread holding the lock, the file held by another
        process, or the app's yield to other processes all give up instead of waiting.
        """
        from dataset.core.live import StoreBusy
        from dataset.core.store import _is_lock_error
        lease = self._lease
        if not lease.lock.acquire(blocking=False):
            raise StoreBusy(f"store {self.db_path} is in use by another request")
        try:
            now = time.monotonic()
            if lease.con is not None and now - lease.opened_at > self.max_hold:
                lease.close()
                lease.quiet_until = now + self.yield_for
            if lease.con is None and time.monotonic() < lease.quiet_until:
                raise StoreBusy(f"store {self.db_path} is left to other processes for a moment")
            if lease.con is None:
                quick = AppStore(self.root, lock_timeout=0.0)
                quick._initialized = self._initialized
                try:
                    quick._cursor().close()
                except duckdb.IOException as exc:
                    if not _is_lock_error(exc):
                        raise
                    raise StoreBusy(str(exc)) from None
                except StoreLockedError as exc:
                    raise StoreBusy(str(exc)) from None
            with (self.write() if write else self.read()) as con:
                yield con
        finally:
            lease.lock.release()

    @contextmanager
    def released(self) -> Iterator[None]:
        """The lock without the lingering connection, for code that opens the file itself."""
        with self.lock:
            self._lease.close()
            try:
                yield
            finally:
                self._lease.last_used = time.monotonic()
