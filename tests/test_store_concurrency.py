"""Two processes writing the store at once: the second waits and nothing is lost."""
from __future__ import annotations

import subprocess
import sys
import time

from conftest import REPO
from dataset.core.store import Store, StoreLockedError

HOLDER = """
import sys, time
from dataset.core.store import Store
s = Store(sys.argv[1])
with s.write() as con:
    con.execute("INSERT INTO annotators (annotator_id, role) VALUES ('holder', 'curator')")
    print('locked', flush=True)
    time.sleep(float(sys.argv[2]))
"""


def test_second_writer_waits_then_succeeds(tmp_path, capfd):
    store = Store(tmp_path / "store", lock_timeout=60)
    store.ensure_schema()
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(store.root), "2"], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    t0 = time.monotonic()
    with store.write() as con:
        con.execute("INSERT INTO annotators (annotator_id, role) VALUES ('second', 'annotator')")
    waited = time.monotonic() - t0
    holder.wait(timeout=30)
    assert holder.returncode == 0
    assert waited > 0.5  # it really had to wait for the other process
    assert "busy (another process holds it)" in capfd.readouterr().err
    ids = set(store.df("SELECT annotator_id FROM annotators")["annotator_id"])
    assert ids == {"holder", "second"}


def test_gives_up_with_clear_error(tmp_path):
    store = Store(tmp_path / "store", lock_timeout=0.5)
    store.ensure_schema()
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(store.root), "4"], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    try:
        try:
            with store.read():
                pass
        except StoreLockedError as exc:
            assert "still locked by another process" in str(exc)
        else:
            raise AssertionError("expected StoreLockedError")
    finally:
        holder.wait(timeout=30)
