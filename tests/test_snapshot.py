"""Snapshots: immutable, atomic, verified on load; diff and list."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from conftest import REPO, run_cli
from dataset import snapshot
from dataset.sources.amt import import_amt
from dataset.core.store import ChecksumError, Store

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
    assert proc.returncode == 2 and "already exists" in proc.stderr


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


@pytest.mark.parametrize("name", ["store", "memory", "main", "temp", "system", "results",
                                  "STORE", "Results"])
def test_catalog_names_are_refused_at_create(filled, name):
    with pytest.raises(snapshot.SnapshotError, match="reserved"):
        snapshot.create(filled, name)
    assert snapshot.list_versions(filled) == []


def test_name_differing_only_in_case_is_refused(filled):
    snapshot.create(filled, "v1")
    with pytest.raises(snapshot.SnapshotError, match="only in case"):
        snapshot.create(filled, "V1")
    proc = run_cli("dataset", "snapshot", "create", "V1", store=filled)
    assert proc.returncode == 2 and "'v1'" in proc.stderr and "case" in proc.stderr
    assert [m["version"] for m in snapshot.list_versions(filled)] == ["v1"]


def test_corrupt_manifest_is_skipped_by_name_and_the_rest_works(filled):
    snapshot.create(filled, "v1")
    snapshot.create(filled, "v2")
    bad = filled.snapshots_dir / "v1" / "manifest.json"
    bad.write_text("")
    proc = run_cli("dataset", "snapshot", "list", store=filled)
    assert proc.returncode == 0
    assert [ln.split()[0] for ln in proc.stdout.splitlines()[1:]] == ["v2"]
    assert "'v1' is broken" in proc.stderr and str(bad) in proc.stderr
    m = snapshot.create(filled, "v3")
    assert m["parent"] == "v2"
    proc = run_cli("dataset", "sql", "SELECT count(*) AS n FROM v3.ratings", store=filled)
    assert proc.returncode == 0 and proc.stdout.split() == ["n", "360"], proc.stderr
    assert len(snapshot.load("v2", filled).table("ratings")) == 360
    with pytest.raises(snapshot.SnapshotError, match=f"'v1' is broken: {bad}"):
        snapshot.load("v1", filled)
    proc = run_cli("dataset", "snapshot", "show", "v1", store=filled)
    assert proc.returncode == 1 and str(bad) in proc.stderr and "Traceback" not in proc.stderr
    with pytest.raises(snapshot.SnapshotError, match="already exists"):
        snapshot.create(filled, "v1")  # a broken version's name is still taken


def test_manifest_pointing_outside_its_folder_is_broken(filled):
    snapshot.create(filled, "v1")
    path = filled.snapshots_dir / "v1" / "manifest.json"
    path.write_text(path.read_text().replace('"labels.parquet"', '"../../../../etc/passwd.parquet"'))
    assert snapshot.list_versions(filled) == []
    with pytest.raises(snapshot.SnapshotError, match="not a plain .parquet file name"):
        snapshot.load("v1", filled)


def test_concurrent_creates_of_one_name_lose_cleanly(filled):
    env = {**os.environ, "GBEO_STORE": str(filled.root), snapshot.FAULT_SLEEP_ENV: "0.3"}
    procs = [subprocess.Popen([sys.executable, "-m", "dataset", "snapshot", "create", "same"],
                              cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(3)]
    results = [(p.wait(timeout=120), *p.communicate()) for p in procs]
    codes = sorted(rc for rc, _, _ in results)
    assert codes == [0, 1, 1], results
    for rc, out, err in results:
        if rc:
            assert "already exists" in err and "Traceback" not in err and "OSError" not in err, err
    assert [m["version"] for m in snapshot.list_versions(filled)] == ["same"]
    assert not list(filled.snapshots_dir.glob(".tmp-*"))
    assert snapshot.load("same", filled).version == "same"


def test_kill_between_publish_and_row_is_recovered_on_open(filled):
    env = {**os.environ, "GBEO_STORE": str(filled.root), snapshot.FAULT_SLEEP_PUBLISHED_ENV: "30"}
    proc = subprocess.Popen([sys.executable, "-m", "dataset", "snapshot", "create", "v4"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not (filled.snapshots_dir / "v4" / "manifest.json").exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail(f"snapshot create never published: {proc.communicate()}")
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert [m["version"] for m in snapshot.list_versions(filled)] == ["v4"]  # it is published
    reopened = Store(filled.root)
    rows = reopened.df("SELECT version, parent, manifest FROM snapshots")
    assert list(rows.version) == ["v4"]
    assert json.loads(rows.manifest[0]) == snapshot.load("v4", reopened).manifest
    out = run_cli("dataset", "sql", "SELECT version FROM snapshots", "--csv", store=filled,
                  check=True).stdout
    assert out.split() == ["version", "v4"]


# ------------------------------------------- issue 37.14: one rating per object (one worker)

ONE_EACH = {"car_train.csv": [f"car{i},{1 + i % 5},2,{1 + (i * 7) % 5},4,5,{1 + (i * 3) % 5},"
                              f"a car {i}" for i in range(12)]}


@pytest.fixture
def one_rating_each(tmp_path):
    """Twelve cars with one response each, all from one named worker (the app's early days)."""
    store = Store(tmp_path / "store")
    import_amt(_make_amt(tmp_path / "amt", ONE_EACH), store)
    with store.write() as con:
        con.execute("INSERT OR IGNORE INTO annotators (annotator_id, role, note) VALUES "
                    "('w1', 'annotator', 'the only worker')")
        con.execute("UPDATE ratings SET annotator_id = 'w1'")
        con.execute("UPDATE sentences SET annotator_id = 'w1'")
    return store


@pytest.mark.parametrize("labels", ["mean", "model"])
def test_one_rating_per_object_snapshots_with_agreement_not_computable(one_rating_each, labels):
    """Regression: both label modes failed with krippendorff's "at least one unit with values
    assigned by at least two coders"; now the snapshot is made, alpha is NaN with the reason in
    the agreement table and the manifest, and the command says so."""
    from annotation.agreement import NO_PAIRS
    store = one_rating_each
    proc = run_cli("dataset", "snapshot", "create", "v1", "--labels", labels, store=store)
    assert proc.returncode == 0, proc.stderr
    assert "created snapshot v1" in proc.stdout and "Traceback" not in proc.stderr
    assert "not computable: no object has two or more ratings" in proc.stdout
    assert "agreement (Krippendorff's alpha) for car (long_short" in proc.stdout
    snap = snapshot.load("v1", store)
    agr = snap.table("agreement")
    assert len(agr) == 6 and agr["alpha_ordinal"].isna().all() and agr["alpha_interval"].isna().all()
    assert (agr["alpha_note"] == NO_PAIRS).all()
    assert (agr["n_ratings"] == 12).all() and agr["mean"].notna().all()  # the rest still computed
    gone = snap.manifest["agreement"]["not_computable"]
    assert sorted(g["attribute"] for g in gone) == sorted(agr["attribute"])
    assert {g["class"] for g in gone} == {"car"} and {g["reason"] for g in gone} == {NO_PAIRS}
    assert len(snap.table("labels")) == 12 * 6  # labels are still made from the single ratings
    if labels == "model":
        assert snap.table("worker_estimates")["worker_id"].tolist() == ["w1"]


def test_every_nan_alpha_has_its_reason_and_only_those(filled):
    """In ``filled`` some questions got one constant answer (alpha 0/0) and the others vary."""
    from annotation.agreement import NO_VARIATION
    m = snapshot.create(filled, "v1")
    agr = snapshot.load("v1", filled).table("agreement")
    nan = agr["alpha_ordinal"].isna()
    assert 0 < nan.sum() < len(agr)
    assert (agr.loc[nan, "alpha_note"] == NO_VARIATION).all() and agr.loc[~nan, "alpha_note"].isna().all()
    assert sorted((g["class"], g["attribute"]) for g in m["agreement"]["not_computable"]) == \
        sorted(zip(agr.loc[nan, "class"], agr.loc[nan, "attribute"]))


def test_agreement_command_with_one_rating_per_object(one_rating_each):
    """The live store's agreement table takes the NaNs too (its schema has no note column)."""
    proc = run_cli("annotation", "agreement", store=one_rating_each)
    assert proc.returncode == 0, proc.stderr
    assert "not computable" in proc.stdout
    stored = one_rating_each.df("SELECT alpha_ordinal FROM agreement")
    assert len(stored) == 6 and stored["alpha_ordinal"].isna().all()
