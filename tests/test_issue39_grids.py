"""Issue 39.1: a binvox-only model reaches the store as its mesh would, placed the same way and
with the voxelizer's occupancy (``binvox_bounds``, ``binvox_to_grid``).

Bounds: on the shared mesh+binvox models the voxelizer run on binvox's *own* lattice agrees with
binvox pooled 2x2x2 only to IoU 0.942-0.964 (two voxelizations of one mesh, no resampling:
``evaluation.studies.binvox_grids``' ``ceiling`` rows), so the issue's 0.95 is beyond what a
resampler can reach on two of the three; the binvox path now reaches 0.921-0.942. The tests ask
IoU >= 0.91 (the ceiling less the 0.03 a sub-voxel lattice offset costs thin parts) and the
occupied volume within 5 % (measured: -4.2 % to +1.8 %), and the centroid within half a voxel
(measured <= 0.46; before, 24d7494c sat 3.18 voxels off). Known shapes (a box, a sphere) need no
../shared: their binvox is made as ShapeNet's is (the corner at the mesh's minimum, the side its
longest extent, 128^3) and must match the voxelizer to IoU 0.95 and 3 % volume (measured:
the box exact, the ellipsoid IoU 0.996, volume +0.0 %)."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from conftest import SHARED
from dataset.geometry.binvox import (BINVOX_METHOD, Binvox, binvox_bounds, binvox_to_canonical,
                                     binvox_to_grid, grid_agreement, model_extents)
from dataset.geometry.normalize import normalize
from dataset.geometry.voxelize import voxelize

REAL = SHARED / "real" / "shapenet"
NEEDS_SHARED = pytest.mark.skipif(not REAL.is_dir(),
                                  reason=f"shared real models not found at {REAL}")


def shapenet_binvox(vertices: np.ndarray, faces: np.ndarray, dim: int = 128) -> Binvox:
    """The binvox ShapeNet would ship for a mesh (source axes): its cube's corner at the
    mesh's minimum, its side the longest extent, the solid voxelized at ``dim``^3."""
    lo = vertices.min(0)
    side = float((vertices.max(0) - lo).max())
    grid = voxelize(vertices, faces, dim, 1, lo, side)
    return Binvox(grid=grid, translate=lo, scale=side)


def placed(bounds: np.ndarray) -> np.ndarray:
    """The transform ``normalize`` gives a box (source axes = canonical: 'procedural')."""
    corners = np.array([[bounds[i, 0], bounds[j, 1], bounds[k, 2]]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return normalize(corners)[1]


def known_shapes() -> dict[str, trimesh.Trimesh]:
    box = trimesh.creation.box(extents=(0.9, 0.37, 0.553))
    box.apply_translation((0.11, -0.07, 0.3))
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    sphere.apply_scale((1.0, 0.61, 0.83))       # an ellipsoid: two axes off the 64^3 lattice
    sphere.apply_translation((-0.2, 0.05, 0.013))
    return {"box": box, "ellipsoid": sphere}


@pytest.mark.parametrize("name", ["box", "ellipsoid"])
def test_known_shapes_binvox_path_matches_the_voxelizer(name):
    mesh = known_shapes()[name]
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    normalized, transform = normalize(v)
    reference = voxelize(normalized, f)
    bv = shapenet_binvox(v, f)
    extents = v.max(0) - v.min(0)
    after = grid_agreement(reference, binvox_to_grid(bv, placed(binvox_bounds(bv, extents)),
                                                     "procedural"))
    assert after["iou"] >= 0.95 and abs(after["volume_ratio"] - 1) <= 0.03, after
    assert np.abs(after["centroid_offset"]).max() <= 0.5, after
    # The overlap max-pool (the store's grid before issue 39) is exact on the box, whose faces
    # lie on binvox's lattice, and a shell fatter on the curved ellipsoid (+3.1 %, IoU 0.97).
    before = grid_agreement(reference, binvox_to_canonical(bv, transform, "procedural"))
    if name == "ellipsoid":
        assert before["volume_ratio"] > after["volume_ratio"] + 0.02, (before, after)


def test_aligned_lattices_sample_as_plain_max_pooling():
    """Where binvox's lattice lines up with ours (a cube filling its binvox), sampling the 2x
    lattice's centres is 2x2x2 max-pooling, as the voxelizer at supersample 2 is binvox pooled."""
    rng = np.random.default_rng(3)
    grid = rng.random((16, 16, 16)) < 0.3
    grid[0, 0, 0] = grid[-1, -1, -1] = True       # occupied box = the whole cube
    bv = Binvox(grid=grid, translate=np.array([-0.5, -0.5, -0.5]), scale=1.0)
    out = binvox_to_grid(bv, np.eye(4), "procedural", resolution=8)
    assert np.array_equal(out, grid.reshape(8, 2, 8, 2, 8, 2).any(axis=(1, 3, 5)))


def test_placement_uses_the_models_bounds_not_its_voxels():
    """A part binvox dropped (24d7494c's top) leaves the occupied box short of the model's;
    the json's proportions restore the box the mesh path centres on."""
    grid = np.zeros((32, 32, 32), bool)
    grid[:, 0:10, 4:20] = True                     # the model reaches y = 16 voxels, z = 20
    bv = Binvox(grid=grid, translate=np.array([1.0, 2.0, 3.0]), scale=3.2)
    assert np.allclose(binvox_bounds(bv), [[1, 2, 3.4], [4.2, 3.0, 5.0]])
    extents = np.array([10.0, 5.0, 7.0])           # json units: only proportions carry over
    assert np.allclose(binvox_bounds(bv, extents), [[1, 2, 3], [4.2, 3.6, 5.24]])
    with pytest.raises(ValueError, match="does not hold the occupied voxels"):
        binvox_bounds(bv, np.array([10.0, 1.0, 7.0]))


@pytest.mark.parametrize("text, match", [
    (b"[1, 2]", "expected an object"),
    (b'{"min": [0, 0], "max": [1, 1, 1]}', "field 'min' must be a list of three numbers"),
    (b'{"min": [0, 0, 0], "max": [1, true, 1]}', "field 'max'"),
    (b'{"min": [0, 0, 0], "max": [-1, 1, 1]}', "is not a box"),
    (b"\xff", "not JSON"),
])
def test_model_extents_refuses_what_is_not_a_box(text, match):
    with pytest.raises(ValueError, match=match):
        model_extents(text, "m.json")


@NEEDS_SHARED
def test_shared_models_agree_within_the_bound():
    from evaluation.studies.binvox_grids import compare_model, paired_models, table
    folders = paired_models(SHARED.resolve())
    assert len(folders) == 3
    rows = [r for d in folders for r in compare_model(d, SHARED.resolve())]
    print(table(rows))
    for r in rows:
        if r.path == "after":
            a = r.agreement
            assert a["iou"] >= 0.91 and abs(a["volume_ratio"] - 1) <= 0.05, (r.model, a)
            assert np.abs(a["centroid_offset"]).max() <= 0.5, (r.model, a)
    before = {r.model: r.agreement for r in rows if r.path == "before"}
    assert before["24d7494c"]["iou"] < 0.7            # the 3-voxel offset the issue found
    assert before["2cbe6850"]["volume_ratio"] > 1.05  # the max-pooled shell


@NEEDS_SHARED
def test_binvox_only_import_matches_the_mesh_import(tmp_path):
    """24d7494c imported from its binvox and json alone is stored (placement and grid) as its
    mesh imports and voxelizes; a stored grid of an older method is imported again."""
    from dataset.core.codec import unpack_voxels
    from dataset.core.executor import LocalExecutor
    from dataset.core.store import Store
    from dataset.geometry.frames import SOURCE_ROTATIONS
    from dataset.sources.mesh_io import load_mesh
    from dataset.sources.meshes import import_meshes
    oid = "24d7494c6b92c6e7c1bbb501b1d87871"
    src = REAL / "02958343" / oid / "models"
    models = tmp_path / "in" / "02958343" / oid / "models"
    models.mkdir(parents=True)
    for name in ("model_normalized.solid.binvox", "model_normalized.json"):
        shutil.copy(src / name, models / name)
    store = Store(tmp_path / "store")
    report = import_meshes(store, tmp_path / "in", "shapenet", executor=LocalExecutor(1))
    assert report.ingested == 1, report.errors
    blob, method = store.df("SELECT blob, method FROM voxels WHERE object_id = ?", [oid]).iloc[0]
    assert method == BINVOX_METHOD
    stored = unpack_voxels(store.get_blob(blob))
    mesh = load_mesh(src / "model_normalized.obj", REAL.resolve())
    normalized, _ = normalize(np.asarray(mesh.vertices) @ SOURCE_ROTATIONS["shapenet"].T)
    a = grid_agreement(voxelize(normalized, mesh.faces), stored)
    assert a["iou"] >= 0.91 and abs(a["volume_ratio"] - 1) <= 0.05, a
    # same bytes, current grid: unchanged; an older method's grid: imported again
    assert import_meshes(store, tmp_path / "in", "shapenet", executor=LocalExecutor(1)).unchanged == 1
    with store.write() as con:
        con.execute("UPDATE voxels SET method = 'binvox-resampled' WHERE object_id = ?", [oid])
    import_meshes(store, tmp_path / "in", "shapenet", executor=LocalExecutor(1))
    assert set(store.df("SELECT method FROM voxels WHERE object_id = ?", [oid]).method) == \
        {BINVOX_METHOD}


def test_a_malformed_json_beside_a_binvox_is_refused_naming_it(tmp_path):
    from dataset.core.executor import LocalExecutor
    from dataset.core.store import Store
    from dataset.sources.meshes import import_meshes
    from test_binvox_import import binvox_bytes, toy_car
    models = tmp_path / "in" / "02958343" / "abc123" / "models"
    models.mkdir(parents=True)
    (models / "model_normalized.solid.binvox").write_bytes(binvox_bytes(toy_car()))
    (models / "model_normalized.json").write_text(json.dumps({"min": [0, 0, 0], "max": "big"}))
    report = import_meshes(Store(tmp_path / "store"), tmp_path / "in", "shapenet",
                           executor=LocalExecutor(1))
    assert report.ingested == 0
    assert any("model_normalized.json: field 'max'" in r for _, r in report.errors), \
        report.errors
