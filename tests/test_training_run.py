"""training.run on the tiny demo snapshot: metrics, saved models that load without retraining."""
from __future__ import annotations

import numpy as np
import pytest

from dataset import snapshot
from dataset.sql import run_sql
from training import run
from training.artifacts import load_beo
from training.data import load_class
from training.hbeonet import predict


@pytest.fixture(scope="module")
def trained(tiny_demo):
    store, _ = tiny_demo
    snap = snapshot.load("demo-v1", store)
    cfg = run.RunConfig("demo-v1", ("car",), n_components=4)
    cfg.hbeonet.max_epochs, cfg.hbeonet.progress = 3, False
    data = load_class(snap, "car")
    rows = run.run_class(cfg, snap, data, "test-run", log=lambda *_: None)
    return store, snap, data, rows


def test_class_data_shapes(trained):
    _, _, data, _ = trained
    n = len(data.object_ids)
    assert data.voxels.shape == (n, 32, 32, 32)
    assert data.depth.shape[0] == len(data.view_object) == len(data.view_label) == n * 8
    assert set(data.split) <= {"train", "dev", "test"} and (data.split == "train").any()


def test_metrics_cover_every_condition(trained):
    *_, rows = trained
    keys = {(r["condition"], r["method"], r["metric"]) for r in rows}
    for expected in [("subspace", "vbpca", "explained_variance_train"),
                     ("full-view", "vbpca", "iou"),
                     ("partial-view", "hbeonet", "iou"),
                     ("partial-view", "nearest-neighbour", "iou")]:
        assert expected in keys
    ev = next(r["value"] for r in rows if r["metric"] == "explained_variance_train")
    assert 0.5 < ev <= 1.0
    for r in rows:
        if r["metric"] == "iou":
            assert 0.0 <= r["value"] <= 1.0 and r["n"] > 0


def test_models_load_without_retraining(trained):
    store, snap, data, _ = trained
    beo, net, meta = load_beo(store, "demo-v1", "car", run_id="test-run")
    assert meta["snapshot"] == "demo-v1" and meta["class"] == "car"
    assert meta["config"]["n_components"] == 4
    X = data.X()
    coeffs = beo.transform(X)
    assert coeffs.shape == (len(X), beo.components_.shape[1])
    a = predict(net, data.depth[:4])
    b = predict(load_beo(store, "demo-v1", "car", run_id="test-run")[1], data.depth[:4])
    assert a.shape == (4, coeffs.shape[1]) and np.allclose(a, b)


def test_cli_end_to_end_and_sql(tiny_demo, tmp_path):
    import shutil
    from conftest import run_cli
    from dataset.store import Store
    src, _ = tiny_demo
    store = Store(tmp_path / "store")
    shutil.copytree(src.root, store.root)
    proc = run_cli("training.run", "--snapshot", "demo-v1", "--class", "airplane",
                   "--components", "3", "--max-epochs", "2", "--no-view-transfer",
                   store=store, env={"GBEO_STORE": str(store.root)})
    assert proc.returncode == 0, proc.stderr
    assert "partial-view" in proc.stdout and "nearest-neighbour" in proc.stdout
    df = run_sql(store, "SELECT DISTINCT class, method FROM results.beo_metrics ORDER BY 2")
    assert list(df.method) == ["hbeonet", "nearest-neighbour", "vbpca"]
    bad = run_cli("training.run", "--snapshot", "v404", store=store)
    assert bad.returncode == 1 and "not found" in bad.stderr


def test_snapshot_without_voxels_is_refused_clearly(tmp_path):
    from conftest import run_cli
    from dataset.amt_import import import_amt
    from dataset.store import Store
    from test_snapshot import _make_amt
    store = Store(tmp_path / "store")
    import_amt(_make_amt(tmp_path / "amt"), store)
    snapshot.create(store, "v1")
    proc = run_cli("training.run", "--snapshot", "v1", store=store)
    assert proc.returncode == 1 and "no car objects with both voxels and depth views" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_corrupt_voxel_blob_stops_training_with_its_digest_and_a_fix(tiny_demo, tmp_path):
    """A flipped byte in one grid: `error:` naming digest, object and the job that repairs it."""
    import shutil

    from conftest import run_cli
    from dataset.store import Store
    store = Store(tmp_path / "store")
    shutil.copytree(tiny_demo[0].root, store.root)
    snap = snapshot.load("demo-v1", store)
    voxels = snap.table("voxels")
    objects = snap.table("objects").set_index("object_id")["class"]
    oid, digest = next((o, b) for o, b in zip(voxels.object_id, voxels.blob) if objects[o] == "car")
    path = store.blob_path(digest)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    proc = run_cli("training.run", "--snapshot", "demo-v1", "--store", str(store.root),
                   "--class", "car", "--max-epochs", "1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    err = proc.stderr.strip()
    assert err.startswith("error: ") and digest in err and oid in err and "corrupt" in err
    assert "python -m dataset voxelize --resolution 32" in err
    # the hint is true: the job recomputes the grid, and the snapshot verifies again
    fix = run_cli("dataset", "voxelize", "--resolution", "32", "--workers", "1", store=store,
                  check=True)
    assert "1 of 1 objects done" in fix.stdout
    again = load_class(snapshot.load("demo-v1", store), "car")
    assert oid in again.object_ids and store.get_blob(digest, verify=True)
