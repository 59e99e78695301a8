"""Snapshots: immutable, atomic, verified on load; diff and list."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO, run_cli
from dataset import snapshot
from dataset.amt_import import import_amt
from dataset.store import ChecksumError, Store

ROWS = {
    "car_train.csv": [f"car{i},{1 + i % 5},2,{1 + (i * 7) % 5},4,5,{1 + (i * 3) % 5},a car {i}"
                      for i in range(12) for _ in range(3)],
    "couch_dev.csv": [f"couch{i},{1 + i % 5},3,{1 + (i * 2) % 5},4,2,1,sofa number {i}"
                      for i in range(6) for _ in range(4)],
}


def _make_amt(d, rows=ROWS):
    d.mkdir(parents=True, exist_ok=True)
    for name, lines in rows.items():
        (d / name).write_text("\n".join(lines) + "\n")
    return d


@pytest.fixture
def filled(tmp_path):
    store = Store(tmp_path / "store")
    import_amt(_make_amt(tmp_path / "amt"), store)
    return store


def test_create_load_and_contents(filled):
    m = snapshot.create(filled, "v1", note="first", tie_rule="drop")
    assert m["counts"]["objects_by_class"] == {"car": 12, "couch": 6}
    assert m["rules"]["tie_rule"] == "drop" and m["parent"] is None
    snap = snapshot.load("v1", filled)
    assert len(snap.table("ratings")) == (36 + 24) * 6
    assert set(snap.table("splits")["split"]) <= {"train", "dev", "test"}
    labels = snap.table("labels")
    assert not labels["tie"].any()  # dropped
    for name, meta in m["files"].items():
        assert meta["rows"] == len(snap.table(name.removesuffix(".parquet")))
        assert len(meta["sha256"]) == 64
    assert set(snap.table("agreement")["class"]) == {"car", "couch"}


def test_existing_version_cannot_be_overwritten(filled):
    snapshot.create(filled, "v1")
    with pytest.raises(snapshot.SnapshotError, match="already exists"):
        snapshot.create(filled, "v1")
    proc = run_cli("dataset", "snapshot", "create", "v1", store=filled)
    assert proc.returncode == 1 and "already exists" in proc.stderr


def test_invalid_version_name(filled):
    with pytest.raises(snapshot.SnapshotError, match="invalid snapshot version"):
        snapshot.create(filled, "../evil")


def test_corrupted_parquet_fails_with_checksum_error_naming_file(filled):
    snapshot.create(filled, "v1")
    target = filled.snapshots_dir / "v1" / "ratings.parquet"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match=r"ratings\.parquet"):
        snapshot.load("v1", filled)
    proc = run_cli("dataset", "snapshot", "show", "v1", store=filled)
    assert proc.returncode == 1 and "checksum mismatch" in proc.stderr
    assert "ratings.parquet" in proc.stderr


def test_sigkill_mid_create_leaves_no_version(filled):
    env = {**os.environ, "GBEO_STORE": str(filled.root), snapshot.FAULT_SLEEP_ENV: "2"}
    proc = subprocess.Popen([sys.executable, "-m", "dataset", "snapshot", "create", "v3"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        tmps = list(filled.snapshots_dir.glob(".tmp-v3-*")) if filled.snapshots_dir.exists() else []
        if tmps and any(p.suffix == ".parquet" for p in tmps[0].iterdir()):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("snapshot create never started writing")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert snapshot.list_versions(filled) == []
    with pytest.raises(snapshot.SnapshotError, match="not found"):
        snapshot.load("v3", filled)
    m = snapshot.create(filled, "v3")
    assert m["version"] == "v3" and [v["version"] for v in snapshot.list_versions(filled)] == ["v3"]
    assert not list(filled.snapshots_dir.glob(".tmp-*"))


def test_diff_list_and_parent(tmp_path, filled):
    snapshot.create(filled, "v1")
    more = {"car_train.csv": [f"car{i},{1 + i % 5},2,1,4,5,2,car {i}"
                              for i in range(12, 15) for _ in range(3)]}
    import_amt(_make_amt(tmp_path / "amt2", more), filled)
    filled_obj = "car0"
    with filled.write() as con:
        con.execute("UPDATE objects SET status='rejected', status_reason='broken mesh' "
                    "WHERE object_id=?", [filled_obj])
    m2 = snapshot.create(filled, "v2")
    assert m2["parent"] == "v1"
    d = snapshot.diff(filled, "v1", "v2")
    assert d["objects"] == {"added": 3, "removed": 1}
    assert d["sentences"] == {"added": 9, "removed": 3}
    assert d["ratings"] == {"added": 54, "removed": 18}
    assert d["objects_removed_ids"] == ["car0"]
    out = run_cli("dataset", "snapshot", "list", store=filled, check=True).stdout
    assert "v1" in out and "v2" in out
    out = run_cli("dataset", "snapshot", "diff", "v1", "v2", store=filled, check=True).stdout
    assert '"added": 3' in out
    # snapshots are frozen: v1 still has car0 though the store rejected it
    assert "car0" in set(snapshot.load("v1", filled).table("objects")["object_id"])
