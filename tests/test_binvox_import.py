"""Issue 27.1: real ShapeNet goes in cleanly - binvox-only models (ShapeNet's solid.binvox,
ShapeNetVox32's model.binvox), outlier statistics per source, snapshot diff of geometry."""
from __future__ import annotations

import shutil
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.ndimage import binary_dilation

from conftest import SHARED, require_shared
from dataset import snapshot
from dataset.core.codec import unpack_voxels
from dataset.core.executor import LocalExecutor
from dataset.core.codec import load_npz
from dataset.curation.jobs import RenderConfig, render_all, voxelize_all
from dataset.geometry.binvox import BINVOX_METHOD, Binvox, parse_binvox, solid_surface
from dataset.geometry.frames import SOURCE_ROTATIONS
from dataset.sources.amt import import_amt
from dataset.sources.meshes import import_meshes, prepare_mesh, store_prepared

ONE = LocalExecutor(1)
CAR = "02958343"
REAL = SHARED / "real" / "shapenet"
BINVOX_ONLY = ("d6b7bb6c6203fd9590f0aa5ae25c9b7e", "2cd119ce9ec61f1af63ee8a34069b7c5")


def binvox_bytes(grid: np.ndarray, translate=(-0.5, -0.2, -0.3), scale=1.0) -> bytes:
    """A binvox file of `grid` (indexed [x, y, z]); binvox runs go x slowest, z, y fastest."""
    flat = np.asarray(grid, np.uint8).transpose(0, 2, 1).ravel()
    runs, i = [], 0
    while i < len(flat):
        j = i
        while j < len(flat) and flat[j] == flat[i] and j - i < 255:
            j += 1
        runs += [flat[i], j - i]
        i = j
    dims = " ".join(map(str, grid.shape))
    head = (f"#binvox 1\ndim {dims}\ntranslate {' '.join(map(str, translate))}\n"
            f"scale {scale}\ndata\n").encode()
    return head + bytes(runs)


def toy_car() -> np.ndarray:
    """32^3, ShapeNet axes (+Y up, front -Z): a long low body and a cabin towards the back."""
    g = np.zeros((32, 32, 32), bool)
    g[8:24, 2:10, 1:31] = True  # body: 16 wide (x), 8 high (y), 30 long (z)
    g[10:22, 10:15, 14:28] = True  # cabin on top, towards +z (the back)
    return g


def nearest_reference(bv: Binvox, transform: np.ndarray, resolution: int) -> np.ndarray:
    """ShapeNet's grid looked up at each of our voxel centres: an independent resampling."""
    centres = -0.5 + (np.arange(resolution) + 0.5) / resolution
    pts = np.stack(np.meshgrid(centres, centres, centres, indexing="ij"), -1).reshape(-1, 3)
    canonical = (pts - transform[:3, 3]) / transform[0, 0]  # uniform scale + offset
    source = canonical @ SOURCE_ROTATIONS["shapenet"]  # inverse of the rotation (orthonormal)
    idx = np.floor((source - bv.translate) / bv.scale * np.array(bv.dims)).astype(int)
    ok = ((idx >= 0) & (idx < np.array(bv.dims))).all(axis=1)
    out = np.zeros(len(pts), bool)
    out[ok] = bv.grid[tuple(idx[ok].T)]
    return out.reshape((resolution,) * 3)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def stored_grid(store, object_id: str, resolution: int = 64) -> tuple[np.ndarray, np.ndarray]:
    row = store.df("SELECT v.blob, v.method, m.checksum FROM voxels v JOIN objects o "
                   "USING (object_id) JOIN meshes m ON m.checksum = o.mesh_checksum "
                   f"WHERE object_id = '{object_id}' AND resolution = {resolution}").iloc[0]
    assert row.method == BINVOX_METHOD
    return unpack_voxels(store.get_blob(row.blob), resolution), row.checksum


def _transform_of(bv: Binvox) -> np.ndarray:
    v, f = solid_surface(bv)
    return np.asarray(prepare_mesh(v, f, SOURCE_ROTATIONS["shapenet"])["transform"])


@pytest.mark.parametrize("layout", ["v2", "vox32"])
def test_27_1_binvox_only_model_is_imported_with_its_own_voxels(store, tmp_path, layout):
    data = binvox_bytes(toy_car())
    model = tmp_path / "ShapeNet" / CAR / "toycar"
    path = model / ("models/model_normalized.solid.binvox" if layout == "v2" else "model.binvox")
    path.parent.mkdir(parents=True)
    path.write_bytes(data)
    report = import_meshes(store, tmp_path / "ShapeNet", "shapenet", executor=ONE)
    assert report.ingested == 1 and not report.errors, report.summary()
    obj = store.df("SELECT source, status FROM objects WHERE object_id = 'toycar'").iloc[0]
    assert obj.source == "shapenet" and obj.status == "accepted"
    grid, _ = stored_grid(store, "toycar")
    bv = parse_binvox(data)
    reference = nearest_reference(bv, _transform_of(bv), 64)
    assert iou(grid, reference) > 0.9
    # Canonical frame: long along x (front-back), up is z; the cabin sits at the back (-x).
    extent = [np.flatnonzero(grid.any(axis=tuple(a for a in range(3) if a != k))) for k in range(3)]
    sizes = [e.max() - e.min() + 1 for e in extent]
    assert sizes[0] == 64 and sizes[2] < sizes[1] < sizes[0]
    top = grid[:, :, extent[2].max()]
    assert np.flatnonzero(top.any(axis=1)).mean() < 32  # cabin towards -x (the rear)
    # The voxelize job keeps the model's own grid; nothing is re-voxelized.
    assert voxelize_all(store, resolution=64, executor=ONE)["todo"] == 0
    # The surface made from the grid renders: depth views see the object.
    stats = render_all(store, RenderConfig(n_views=2, width=32, height=32), executor=ONE)
    assert stats["done"] == 1 and not stats["errors"]
    blob = store.df("SELECT blob FROM renders WHERE object_id = 'toycar'").iloc[0, 0]
    depth = load_npz(store.get_blob(blob))["depth"]
    assert (depth > 0).mean() > 0.05


def test_27_1_corrupt_binvox_is_refused_by_name(store, tmp_path):
    model = tmp_path / "ShapeNet" / CAR
    for name, data in (("bomb", b"#binvox 1\ndim 100000 100000 100000\ntranslate 0 0 0\n"
                                b"scale 1\ndata\n\x01\xff"),
                       ("short", binvox_bytes(toy_car())[:-10]),
                       ("emptygrid", binvox_bytes(np.zeros((8, 8, 8), bool))),
                       # regression: scale 1e308 was ingested, its features stored as Infinity
                       ("hugescale", binvox_bytes(toy_car(), scale=1e308)),
                       ("nonewline", b"#binvox 1")):
        (model / name).mkdir(parents=True)
        (model / name / "model.binvox").write_bytes(data)
    report = import_meshes(store, tmp_path / "ShapeNet", "shapenet", executor=ONE)
    reasons = {Path(p).parent.name: r for p, r in report.errors}
    assert "dim (100000, 100000, 100000) is not three sizes" in reasons["bomb"]
    assert "runs cover" in reasons["short"]
    assert "no occupied voxel" in reasons["emptygrid"]
    assert "scale 1e+308 out of range" in reasons["hugescale"]
    assert "header ended before 'data'" in reasons["nonewline"]
    assert store.df("SELECT count(*) FROM objects").iloc[0, 0] == 0


def test_27_1_surface_of_a_grid_is_closed_and_encloses_its_volume():
    bv = parse_binvox(binvox_bytes(toy_car(), scale=2.0))
    v, f = solid_surface(bv)
    mesh = trimesh.Trimesh(v, f, process=False)
    voxel = (2.0 / 32) ** 3
    assert mesh.volume == pytest.approx(toy_car().sum() * voxel)  # outward-wound and closed


def test_27_1_real_binvox_only_cars_match_shapenets_solid_grid(store, tmp_path):
    require_shared(REAL)
    root = tmp_path / "ShapeNetCore.v2" / CAR
    for mid in BINVOX_ONLY:
        shutil.copytree(REAL / CAR / mid, root / mid)
    report = import_meshes(store, root.parent, "shapenet", executor=ONE)
    assert report.ingested == 2 and not report.errors, report.summary()
    for mid in BINVOX_ONLY:
        from dataset.geometry.binvox import read_binvox
        bv = read_binvox(root / mid / "models/model_normalized.solid.binvox")
        grid, _ = stored_grid(store, mid)
        reference = nearest_reference(bv, _transform_of(bv), 64)
        # Within resampling: max-pooling (any covered sub-voxel) holds every voxel whose centre
        # ShapeNet's grid fills, and adds at most a one-voxel shell (IoU 0.90 and 0.86 here).
        assert (reference & ~grid).sum() == 0, mid
        shell = binary_dilation(reference, np.ones((3, 3, 3), bool))
        assert (grid & ~shell).sum() < 1e-3 * grid.sum(), mid
        assert iou(grid, reference) > 0.8, mid


# ------------------------------------------------------------ outliers compare like with like

def _proxies(store, n: int = 35) -> None:
    """`n` proxy cars in metres (about 4.5 m long), as build-amt-proxy stores them."""
    now = datetime(2026, 1, 1)
    rng = np.random.default_rng(0)
    prepared = []
    for i in range(n):
        m = trimesh.creation.icosphere(subdivisions=2)
        m.apply_scale((0.9 + 0.05 * rng.random(), 0.7 + 0.05 * rng.random(), 2.2 + 0.1 * rng.random()))
        prepared.append((f"proxy{i}", prepare_mesh(np.asarray(m.vertices), np.asarray(m.faces),
                                                   SOURCE_ROTATIONS["shapenet"])))
    blobs = [store.put_blob(p["packed"]) for _, p in prepared]
    with store.write() as con:
        for (oid, p), blob in zip(prepared, blobs):
            store_prepared(con, oid, "car", "proxy", f"proxy:{oid}", p, blob, now)


def _flagged_outliers(store) -> set[str]:
    return set(store.df("SELECT object_id FROM curation_checks WHERE flagged AND check_name IN "
                        "('scale_outlier', 'aspect_outlier')").object_id)


def test_27_1_shapenet_cars_in_a_store_of_proxies_are_not_scale_outliers(store, tmp_path):
    _proxies(store)
    root = tmp_path / "ShapeNetCore.v2" / CAR
    for i in range(3):  # ShapeNet v2 scale: unit diagonal
        m = trimesh.creation.icosphere(subdivisions=2)
        m.apply_scale(np.array((0.4, 0.3, 0.85)) / np.linalg.norm((0.8, 0.6, 1.7)) * (1 + i / 50))
        (root / f"real{i}" / "models").mkdir(parents=True)
        m.export(root / f"real{i}" / "models" / "model_normalized.obj")
    report = import_meshes(store, root.parent, "shapenet", executor=ONE)
    assert report.ingested == 3 and report.flagged == 0, report.summary()
    assert not _flagged_outliers(store)
    status = dict(store.df("SELECT object_id, status FROM objects").values)
    assert all(status[f"real{i}"] == "accepted" for i in range(3))


def test_27_1_real_shapenet_cars_into_proxies_none_flagged(store, tmp_path):
    require_shared(REAL)
    _proxies(store)
    root = tmp_path / "ShapeNetCore.v2"
    shutil.copytree(REAL / CAR, root / CAR)
    report = import_meshes(store, root, "shapenet", executor=ONE)
    assert report.ingested == 4 and not report.errors, report.summary()
    real = set(store.df("SELECT object_id FROM objects WHERE source = 'shapenet'").object_id)
    assert len(real) == 4 and not (_flagged_outliers(store) & real)
    assert report.flagged == 0 and report.outliers_elsewhere == 0


# ---------------------------------------------------------------- snapshot diff of geometry

def test_27_1_snapshot_diff_reports_changed_geometry(store, tmp_path):
    amt = tmp_path / "amt"
    amt.mkdir()
    (amt / "car_train.csv").write_text("".join(f"car{i},3,2,1,3,3,3,a car\n" for i in range(3)
                                               for _ in range(2)))
    import_amt(amt, store)
    root = tmp_path / "meshes"
    root.mkdir()
    for i in range(3):
        m = trimesh.creation.icosphere(subdivisions=2)
        m.apply_scale((4, 1.5 + i / 10, 1.2))
        m.export(root / f"car{i}.obj")
    import_meshes(store, root, "files", class_name="car", executor=ONE)
    voxelize_all(store, resolution=16, executor=ONE)
    snapshot.create(store, "v1")
    m = trimesh.creation.icosphere(subdivisions=2)
    m.apply_scale((4, 1.5, 2.5))  # car1 gets a new, taller mesh: same labels, new geometry
    m.export(root / "car1.obj")
    import_meshes(store, root, "files", class_name="car", executor=ONE)
    voxelize_all(store, resolution=16, executor=ONE)
    snapshot.create(store, "v2")
    d = snapshot.diff(store, "v1", "v2")
    assert d["labels_changed"] == 0 and d["objects"] == {"added": 0, "removed": 0}
    assert d["geometry_changed"] == {"meshes": 1, "voxels": 1, "renders": 0}
    assert d["geometry_changed_ids"] == ["car1"]


def test_27_1_snapshot_diff_of_annotation_only_versions_has_no_geometry_change(store, tmp_path):
    amt = tmp_path / "amt"
    amt.mkdir()
    (amt / "car_train.csv").write_text("".join(f"car{i},3,2,1,3,3,3,a car\n" for i in range(3)))
    import_amt(amt, store)
    snapshot.create(store, "v1")
    snapshot.create(store, "v2")
    d = snapshot.diff(store, "v1", "v2")
    assert d["geometry_changed"] == {"meshes": 0, "voxels": 0, "renders": 0}
