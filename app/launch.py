"""The app served on a store, for as long as a block runs: what browser tests and benchmarks use.

    with serve(root, log_path) as url:   # http://127.0.0.1:PORT, answering /_stcore/health
        ...

``streamlit run app/Home.py -- --store ROOT`` in its own process group on a free local port;
at the end of the block the whole group is stopped (SIGTERM, SIGKILL after 15 s), so no server
or child of it is left behind.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(proc: subprocess.Popen) -> None:
    """Stop a process started with ``start_new_session=True``, and its whole group."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=15)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=15)


@contextmanager
def serve(root: str | Path, log_path: str | Path, start_timeout: float = 90.0) -> Iterator[str]:
    """The app on the store at ``root`` until the block ends, its output in ``log_path``;
    yields the base URL. RuntimeError, with the log's end, when it does not answer in time."""
    port = free_port()
    cmd = [sys.executable, "-m", "streamlit", "run", str(REPO / "app" / "Home.py"),
           "--server.headless", "true", "--server.port", str(port),
           "--server.address", "127.0.0.1", "--browser.gatherUsageStats", "false",
           "--server.fileWatcherType", "none", "--", "--store", str(root)]
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                env={**os.environ, "GBEO_STORE": str(root)},
                                start_new_session=True)
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + start_timeout
            while True:
                try:
                    if urllib.request.urlopen(f"{url}/_stcore/health", timeout=2).read() == b"ok":
                        break
                except OSError:
                    pass
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"streamlit did not start (log {log_path}):\n"
                                       f"{Path(log_path).read_text()[-3000:]}")
                time.sleep(0.25)
            yield url
        finally:
            stop(proc)
