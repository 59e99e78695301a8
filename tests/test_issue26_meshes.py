"""Issue 26 points 5, 9 and 11 on the mesh and snapshot side: nothing broken is stored or frozen,
reports say what happened, failures give one line."""
from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh

from conftest import run_cli
from dataset import snapshot
from dataset.core.executor import LocalExecutor
from dataset.curation.jobs import voxelize_all
from dataset.sources.amt import import_amt
from dataset.sources.meshes import import_meshes

ONE = LocalExecutor(1)


def _obj(path, vertices, faces):
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in vertices] + \
            [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def test_26_5_mesh_that_normalizes_to_nan_or_zeros_is_refused(store, tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    box = trimesh.creation.box(extents=(2, 2, 2))
    _obj(root / "tiny.obj", np.asarray(box.vertices) * 5e-324, box.faces)
    huge = np.asarray(box.vertices).copy()
    huge[:, 0] *= 1.7e308
    _obj(root / "huge.obj", huge, box.faces)
    _obj(root / "good.obj", np.asarray(box.vertices), box.faces)
    report = import_meshes(store, root, "files", class_name="car", executor=ONE)
    reasons = {os.path.basename(p): r for p, r in report.errors}
    assert set(reasons) == {"tiny.obj", "huge.obj"}, report.summary()
    assert "NaN or infinite coordinates" in reasons["tiny.obj"]
    # refused before normalizing now (it normalized to a longest side of 0), by the bound on
    # coordinates that keeps every measure of a raw shape finite
    assert "coordinates reach 1.7e+308; at most 1e+09 model units" in reasons["huge.obj"]
    assert list(store.df("SELECT object_id FROM objects").object_id) == ["good"]
    assert store.df("SELECT count(*) FROM meshes").iloc[0, 0] == 1


def _cars(store, tmp_path, n):
    amt = tmp_path / "amt"
    amt.mkdir()
    rows = [f"car{i},3,2,{1 + i % 5},3,3,3,a car {i}\n" for i in range(n) for _ in range(3)]
    (amt / "car_train.csv").write_text("".join(rows))
    import_amt(amt, store)
    root = tmp_path / "meshes"
    root.mkdir()
    for i in range(n):  # closed, 320 faces: passes every blocking check
        sphere = trimesh.creation.icosphere(subdivisions=2)
        sphere.apply_scale((4 + i * 0.1, 1.5, 1.2))
        sphere.export(root / f"car{i}.obj")
    return root


def test_26_5_snapshot_leaves_out_accepted_objects_without_valid_voxels(store, tmp_path):
    root = _cars(store, tmp_path, 4)
    late = tmp_path / "later"
    late.mkdir()
    (root / "car3.obj").rename(late / "car3.obj")
    import_meshes(store, root, "files", class_name="car", executor=ONE)
    voxelize_all(store, resolution=16, executor=ONE)
    import_meshes(store, late, "files", class_name="car", executor=ONE)  # car3: not voxelized
    with store.write() as con:  # car2's grid came out empty
        con.execute("UPDATE voxels SET occupied = 0 WHERE object_id = 'car2'")
    accepted = set(store.df("SELECT object_id FROM objects WHERE status = 'accepted'").object_id)
    assert {"car2", "car3"} <= accepted
    m = snapshot.create(store, "v1")
    why = {e["object_id"]: e["reason"] for e in m["excluded"]}
    assert set(why) == {"car2", "car3"}
    assert "no 16³ voxel grid for its current mesh" in why["car3"]
    assert "16³ voxel grid is empty" in why["car2"]
    snap = snapshot.load("v1", store)
    assert set(snap.table("objects").object_id) == {"car0", "car1"}
    assert set(snap.table("ratings").object_id) == {"car0", "car1"}
    assert snapshot.load("v1", store).manifest["excluded"] == m["excluded"]
    proc = run_cli("dataset", "snapshot", "create", "v2", store=store)
    assert proc.returncode == 0, proc.stderr
    assert "left out 2 accepted objects without valid derived data" in proc.stdout
    assert "car3 (car): no 16³ voxel grid" in proc.stdout


def test_26_5_annotation_only_snapshot_requires_nothing(store, tmp_path):
    _cars(store, tmp_path, 3)
    m = snapshot.create(store, "v1")
    assert m["excluded"] == [] and m["counts"]["objects_by_class"] == {"car": 3}


def test_26_11_disk_full_during_snapshot_create_is_one_line(store, tmp_path, monkeypatch, capsys):
    import pandas as pd
    from dataset.__main__ import main
    if not os.path.exists("/dev/full"):
        pytest.skip("/dev/full (a device that is always full) is absent on this system")
    _cars(store, tmp_path, 3)
    real = pd.DataFrame.to_parquet

    def to_full_disk(self, path, *args, **kwargs):  # pyarrow's own ENOSPC, from /dev/full
        if str(path).endswith("ratings.parquet"):
            path = "/dev/full"
        return real(self, path, *args, **kwargs)

    monkeypatch.setattr(pd.DataFrame, "to_parquet", to_full_disk)
    monkeypatch.setenv("GBEO_STORE", str(store.root))
    assert main(["snapshot", "create", "v1"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("error: snapshot 'v1' was not created: the disk holding ")
    assert "is full (No space left on device)" in err
    assert not list(store.snapshots_dir.iterdir())  # no temporary folder, no version
    monkeypatch.setattr(pd.DataFrame, "to_parquet", real)
    assert snapshot.create(store, "v1")["version"] == "v1"
