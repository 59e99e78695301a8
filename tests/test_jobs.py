"""Voxel and render jobs: resumable by content hash; Ray gives the same outputs as local."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from dataset.core.executor import LocalExecutor, RayExecutor
from dataset.sources.meshes import import_meshes
from dataset.core.codec import load_npz, unpack_voxels
from dataset.curation.jobs import RenderConfig, render_all, voxelize_all
from dataset.core.store import Store
from dataset.geometry.voxelize import VOXEL_METHOD

CFG = RenderConfig(n_views=6, width=32, height=32)


def _meshes(root, n=3):
    root.mkdir()
    shapes = [trimesh.creation.box((1, 0.5, 0.3)), trimesh.creation.icosphere(2),
              trimesh.creation.cylinder(0.3, 1.0), trimesh.creation.capsule(0.6, 0.2)]
    for i, m in enumerate(shapes[:n]):
        m.export(root / f"shape{i}.obj")
    return root


@pytest.fixture
def meshes_store(store, tmp_path):
    import_meshes(store, _meshes(tmp_path / "m"), "files", class_name="couch",
                  executor=LocalExecutor(1))
    return store


def _outputs(store):
    vox = {o: unpack_voxels(store.get_blob(b), 32) for o, b in
           store.df("SELECT object_id, blob FROM voxels").values}
    dep = {o: load_npz(store.get_blob(b))["depth"] for o, b in
           store.df("SELECT object_id, blob FROM renders WHERE kind='depth'").values}
    return vox, dep


def test_rerun_skips_finished_and_redoes_changed(meshes_store):
    s = voxelize_all(meshes_store, 32, LocalExecutor(1))
    assert (s["todo"], s["done"]) == (3, 3)
    assert voxelize_all(meshes_store, 32, LocalExecutor(1))["todo"] == 0
    r = render_all(meshes_store, CFG, LocalExecutor(1))
    assert r["done"] == 3 and render_all(meshes_store, CFG, LocalExecutor(1))["todo"] == 0
    # a different render configuration is a different job
    assert render_all(meshes_store, RenderConfig(n_views=4, width=32, height=32),
                      LocalExecutor(1))["todo"] == 3
    # a changed mesh is redone, the others are not
    with meshes_store.write() as con:
        con.execute("UPDATE voxels SET mesh_checksum = 'stale' WHERE object_id = 'shape1'")
    assert voxelize_all(meshes_store, 32, LocalExecutor(1))["todo"] == 1
    # grids from an older voxelizer (a store made before `method` existed has NULL) are redone
    with meshes_store.write() as con:
        con.execute("UPDATE voxels SET method = NULL WHERE object_id = 'shape2'")
    assert voxelize_all(meshes_store, 32, LocalExecutor(1))["todo"] == 1
    assert meshes_store.df("SELECT DISTINCT method FROM voxels").method.tolist() == [VOXEL_METHOD]
    # a store file from before the column existed is migrated on open, and its grids redone
    with meshes_store.write() as con:
        con.execute("ALTER TABLE voxels DROP COLUMN method")
    reopened = Store(meshes_store.root)
    assert voxelize_all(reopened, 32, LocalExecutor(1))["todo"] == 3
    assert len(reopened.df("SELECT * FROM voxels")) == 3
    views = meshes_store.df("SELECT object_id, count(*) AS n FROM views GROUP BY 1")
    assert set(views.n) == {4}


def test_interrupted_job_keeps_finished_items(meshes_store):
    class Stop(Exception):
        pass

    class Dies(LocalExecutor):
        def map(self, fn, items, total=None, desc=""):
            for i, out in enumerate(super().map(fn, items, total, desc)):
                if i == 2:
                    raise Stop
                yield out

    with pytest.raises(Stop):
        voxelize_all(meshes_store, 32, Dies(1), )
    # a batch of up to 64 objects (or 2 s) means nothing was committed yet: every item is redone, none duplicated
    assert voxelize_all(meshes_store, 32, LocalExecutor(1))["done"] == 3
    assert meshes_store.df("SELECT count(*) FROM voxels").iloc[0, 0] == 3


def test_voxels_are_solid_and_views_labelled(meshes_store):
    voxelize_all(meshes_store, 32, LocalExecutor(1))
    render_all(meshes_store, CFG, LocalExecutor(1))
    vox, dep = _outputs(meshes_store)
    sphere = vox["shape1"]
    assert sphere[16, 16, 16] and not sphere[0, 0, 0]  # filled inside, empty corner
    # a unit-diameter ball fills π/6 of the cube; surface voxels are conservative (any voxel a
    # triangle touches is solid), so at most a ball one voxel larger
    assert np.pi / 6 < sphere.mean() < 4 / 3 * np.pi * (0.5 + 1 / 32) ** 3
    for d in dep.values():
        assert d.shape == (6, 32, 32) and (d > 0).any() and (d == 0).any()
    labels = meshes_store.df("SELECT DISTINCT view_label FROM views").view_label
    assert set(labels) <= {"front", "front-side", "side", "side-rear", "rear"}


def test_process_pool_matches_in_process(meshes_store, tmp_path):
    voxelize_all(meshes_store, 32, LocalExecutor(2))
    render_all(meshes_store, CFG, LocalExecutor(2))
    a = _outputs(meshes_store)
    with meshes_store.write() as con:
        con.execute("DELETE FROM voxels")
        con.execute("DELETE FROM renders")
    voxelize_all(meshes_store, 32, LocalExecutor(1))
    render_all(meshes_store, CFG, LocalExecutor(1))
    b = _outputs(meshes_store)
    for x, y in zip(a, b):
        assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)


def test_ray_executor_matches_local(meshes_store):
    ray = pytest.importorskip("ray", reason="Ray is the optional extra [distributed]")
    voxelize_all(meshes_store, 32, LocalExecutor(1))
    render_all(meshes_store, CFG, LocalExecutor(1))
    local = _outputs(meshes_store)
    with meshes_store.write() as con:
        con.execute("DELETE FROM voxels")
        con.execute("DELETE FROM renders")
        con.execute("DELETE FROM views")
    try:
        ex = RayExecutor(num_cpus=2)
        assert voxelize_all(meshes_store, 32, ex)["done"] == 3
        assert render_all(meshes_store, CFG, ex)["done"] == 3
    finally:
        ray.shutdown()
    distributed = _outputs(meshes_store)
    for x, y in zip(local, distributed):
        assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k]) for k in x)
