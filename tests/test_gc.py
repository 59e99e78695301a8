"""`python -m dataset gc` (issue 35.5): blobs no live table or snapshot references are listed
and, with --delete, removed; a blob a snapshot still points at is never touched, nor is a young
one (a job writes blobs before its rows), and the scan holds the store's writer lock."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time

import pytest

from conftest import REPO, run_cli
from dataset import snapshot
from dataset.core.store import Store
from dataset.snapshot import gc

OLD = time.time() - 2 * gc.MIN_AGE_S


def _renders(store: Store) -> set[str]:
    return {r[0] for r in store.rows("SELECT blob FROM renders")[1]}


def _age(store: Store, digests) -> None:
    for d in digests:
        os.utime(store.blob_path(d), (OLD, OLD))


@pytest.fixture(scope="module")
def rerendered_template(tiny_demo, tmp_path_factory):
    """The tiny demo copied, its depth views rendered twice more with other settings: the
    first renders are referenced by snapshot demo-v1 only, the second by nothing, the third
    by the live table; plus one stray blob of nothing. Built once (two render jobs); each test
    gets its own copy (``rerendered``), since gc deletes from it."""
    src, _ = tiny_demo
    store = Store(tmp_path_factory.mktemp("gc-template") / "store")
    shutil.copytree(src.root, store.root)
    first = _renders(store)
    run_cli("dataset", "render", "--views", "3", "--turntable", "0", store=store, check=True)
    second = _renders(store) - first
    run_cli("dataset", "render", "--views", "2", "--turntable", "0", store=store, check=True)
    third = _renders(store) - first - second
    stray = store.put_blob(b"nothing points at me")
    assert first and second and third and not (first & second) and not (second & third)
    return store.root, first, second, third, stray


@pytest.fixture
def rerendered(rerendered_template, tmp_path):
    """A private copy of ``rerendered_template``, every blob in it old enough to collect."""
    root, first, second, third, stray = rerendered_template
    store = Store(tmp_path / "store")
    shutil.copytree(root, store.root)
    everything = [p.name for p in store.blobs_dir.glob("??/*")]
    _age(store, everything)
    return store, first, second, third, stray


def test_gc_lists_then_deletes_only_unreferenced_blobs(rerendered):
    store, first, second, third, stray = rerendered
    before = {p.name for p in store.blobs_dir.glob("??/*")}
    proc = run_cli("dataset", "gc", store=store, check=True)
    listed = {line.split()[0] for line in proc.stdout.splitlines()[:-1]}
    assert listed == second | {stray}
    size = sum(store.blob_path(d).stat().st_size for d in listed)
    assert f"{len(listed)} blobs, {size} bytes unreferenced" in proc.stdout
    assert {p.name for p in store.blobs_dir.glob("??/*")} == before   # a listing deletes nothing

    proc = run_cli("dataset", "gc", "--delete", store=store, check=True)
    assert f"{len(listed)} blobs, {size} bytes deleted" in proc.stdout
    left = {p.name for p in store.blobs_dir.glob("??/*")}
    assert left == before - listed and first <= left and third <= left
    # the snapshot that still points at the first renders loads and verifies every view
    snap = snapshot.load("demo-v1", store)
    for oid in snap.table("objects")["object_id"]:
        assert snap.depth_views(oid)["depth"].shape[0] > 0
    assert run_cli("dataset", "gc", store=store, check=True).stdout.startswith("0 blobs, 0 bytes")


def test_young_blobs_and_non_blob_files_are_kept(rerendered):
    store, _, second, _, stray = rerendered
    os.utime(store.blob_path(stray), None)                     # just written: a job may own it
    corrupt = store.blob_path(next(iter(second))).with_suffix(".corrupt")
    corrupt.write_bytes(b"moved aside")
    found = gc.collect(store, delete=True)
    assert found.young == 1 and {d for d, _ in found.orphans} == second
    assert store.blob_path(stray).exists() and corrupt.exists()
    assert gc.collect(store, min_age=0).orphans == [(stray, len(b"nothing points at me"))]


def test_a_snapshot_being_written_keeps_its_blobs(rerendered):
    """A snapshot folder still being staged (``.tmp-*``) counts as a reference."""
    store, first, second, _, _ = rerendered
    staging = store.snapshots_dir / ".tmp-v9-1"
    staging.mkdir()
    shutil.copy(store.snapshots_dir / "demo-v1" / "renders.parquet", staging / "renders.parquet")
    orphans = {d for d, _ in gc.collect(store).orphans}
    assert not (orphans & first) and second <= orphans


def test_gc_waits_for_the_writer_lock(rerendered):
    """While another process holds the store's writer lock, gc neither lists nor deletes: it
    waits its turn (DuckDB's lock is per process, so the holder is a child process)."""
    store, _, second, _, _ = rerendered
    hold = ("import sys, time\nfrom dataset.core.store import Store\n"
            "with Store(sys.argv[1]).write():\n    print('held', flush=True)\n    time.sleep(4)\n")
    child = subprocess.Popen([sys.executable, "-c", hold, str(store.root)], cwd=REPO,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "held"
        t0 = time.monotonic()
        found = gc.collect(Store(store.root, lock_timeout=60), delete=True)
        waited = time.monotonic() - t0
    finally:
        child.wait(30)
    assert waited > 2.0 and child.returncode == 0
    assert {d for d, _ in found.orphans} >= second
    assert not any(store.blob_path(d).exists() for d in second)


def test_a_bad_min_age_is_refused_before_anything_runs(rerendered):
    store = rerendered[0]
    proc = run_cli("dataset", "gc", "--min-age", "nan", store=store)
    assert proc.returncode == 2 and "--min-age" in proc.stderr
    with pytest.raises(gc.GcRefused, match="min-age"):
        gc.collect(store, min_age=float("inf"))


def test_a_version_folder_that_is_a_link_keeps_its_blobs(rerendered, tmp_path):
    """Regression (review): gc skipped a symlinked version folder that the catalog and
    snapshot.load accept, and deleted the blobs that snapshot reads."""
    store, first, second, _, _ = rerendered
    moved = tmp_path / "elsewhere" / "demo-v1"
    moved.parent.mkdir()
    shutil.move(store.snapshots_dir / "demo-v1", moved)
    (store.snapshots_dir / "demo-v1").symlink_to(moved, target_is_directory=True)
    found = gc.collect(store, delete=True)
    assert not ({d for d, _ in found.orphans} & first) and second <= {d for d, _ in found.orphans}
    snap = snapshot.load("demo-v1", store)
    for oid in snap.table("objects")["object_id"]:
        assert snap.depth_views(oid)["depth"].shape[0] > 0


def test_a_table_that_cannot_be_read_stops_gc_before_it_deletes(rerendered):
    store, _, second, _, _ = rerendered
    os.mkfifo(store.snapshots_dir / "demo-v1" / "extra.parquet")
    with pytest.raises(gc.GcRefused, match="a FIFO"):
        gc.collect(store, delete=True)
    assert all(store.blob_path(d).exists() for d in second)


def test_delete_waits_for_a_snapshot_being_written(rerendered):
    """A snapshot whose writer still runs has read the live tables but may not have written
    its own: --delete is refused (listing goes on), and goes ahead once the writer is gone."""
    store, _, second, _, _ = rerendered
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (store.snapshots_dir / f".tmp-v9-{child.pid}").mkdir()
        with pytest.raises(gc.GcRefused, match="being created"):
            gc.collect(store, delete=True)
        assert second <= {d for d, _ in gc.collect(store).orphans}
        assert all(store.blob_path(d).exists() for d in second)
    finally:
        child.kill()
        child.wait()
    assert second <= {d for d, _ in gc.collect(store, delete=True).orphans}


def test_a_blob_written_again_is_young_again(rerendered):
    """Regression (review): put_blob left an existing file's time alone, so a job producing
    the bytes of an old orphan had its blob collected before its rows committed."""
    store, _, second, _, _ = rerendered
    again = next(iter(second))
    store.put_blob(store.get_blob(again))
    found = gc.collect(store, delete=True)
    assert again not in {d for d, _ in found.orphans} and store.blob_path(again).exists()


def test_gc_of_a_folder_that_is_no_store_is_refused(tmp_path):
    proc = run_cli("dataset", "--store", str(tmp_path / "typo"), "gc")
    assert proc.returncode == 2 and "is not a store" in proc.stderr
    assert not (tmp_path / "typo").exists()
