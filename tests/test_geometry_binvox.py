import itertools
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dataset.geometry.binvox import Binvox, binvox_in_frame, binvox_to_canonical, read_binvox
from dataset.geometry.frames import to_canonical
from dataset.geometry.normalize import normalize
from dataset.geometry.voxelize import voxelize
from evaluation.metrics import iou

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MODEL = SHARED / "fixtures/shapenet/v2/02691156/a0d3a490ee1b74762a4947824596dce3/models"


def _write_binvox(path: Path, grid: np.ndarray, translate, scale) -> None:
    """Minimal encoder straight from the format description (x-z-y order, RLE)."""
    flat = grid.transpose(0, 2, 1).ravel().astype(np.uint8)
    runs = []
    i = 0
    while i < flat.size:
        j = i
        while j < flat.size and flat[j] == flat[i] and j - i < 255:
            j += 1
        runs += [flat[i], j - i]
        i = j
    header = (
        f"#binvox 1\ndim {' '.join(str(d) for d in grid.shape)}\n"
        f"translate {' '.join(str(t) for t in translate)}\nscale {scale}\ndata\n"
    )
    path.write_bytes(header.encode() + bytes(runs))


def test_reader_roundtrip_and_axis_order(tmp_path):
    g = np.zeros((8, 8, 8), bool)
    g[7, 0, 0] = True  # far along x only
    g[0, 5, 0] = True  # along y only
    g[0, 0, 3] = True  # along z only
    g[2:6, 1:3, 4:8] = True
    p = tmp_path / "a.binvox"
    _write_binvox(p, g, (-1.0, 0.5, 2.0), 3.0)
    bv = read_binvox(p)
    assert bv.dims == (8, 8, 8)
    assert np.array_equal(bv.grid, g)
    np.testing.assert_allclose(bv.translate, [-1.0, 0.5, 2.0])
    assert bv.scale == 3.0


def test_reader_rejects_corrupt_files(tmp_path):
    p = tmp_path / "bad.binvox"
    p.write_bytes(b"#binvox 1\ndim 2 2 2\ntranslate 0 0 0\nscale 1\ndata\n" + bytes([1, 7]))
    with pytest.raises(ValueError, match="runs cover 7"):
        read_binvox(p)
    p.write_bytes(b"P6\n")
    with pytest.raises(ValueError, match="not a binvox"):
        read_binvox(p)



@pytest.mark.parametrize("header, message", [
    (b"#binvox 1", "header ended before 'data' (no line after '#binvox')"),
    (b"#binvox 1\ndim 2 2 2\ntranslate 0 0\nscale 1\ndata\n", "translate has 2 numbers, expected 3"),
    (b"#binvox 1\ndim 2 2\ntranslate 0 0 0\nscale 1\ndata\n", "dim (2, 2) is not three sizes"),
    (b"#binvox 1\ndim 2 2 2\nscale 1\ndata\n", "header lacks translate"),
    (b"#binvox 1\ndim 2 2 2\ntranslate 0 0 0\nscale 1e308\ndata\n", "scale 1e+308 out of range"),
    (b"#binvox 1\ndim 2 2 2\ntranslate 0 0 0\nscale 1e-9\ndata\n", "scale 1e-09 out of range"),
    (b"#binvox 1\ndim 2 2 2\ntranslate 1e300 0 0\nscale 1\ndata\n", "translate (1e+300, 0.0, 0.0) out of range"),
])
def test_reader_names_the_bad_field(tmp_path, header, message):
    """Regression: no newline after the magic raised Python's bare 'subsection not found'; a
    short translate was blamed on dim; scale 1e308 was stored and overflowed the mesh's
    features to Infinity. Each now names the file and the field."""
    p = tmp_path / "m.binvox"
    p.write_bytes(header + bytes([1, 8]))
    with pytest.raises(ValueError) as err:
        read_binvox(p)
    assert str(err.value).startswith(f"{p}: {message}"), err.value


def test_reader_refuses_a_fifo_unread(tmp_path):
    import os
    os.mkfifo(tmp_path / "pipe.binvox")
    with pytest.raises(ValueError, match="is a FIFO"):
        read_binvox(tmp_path / "pipe.binvox")


def test_aligned_grid_resamples_to_plain_max_pool():
    rng = np.random.default_rng(0)
    g = rng.random((32, 32, 32)) < 0.05
    bv = Binvox(grid=g, translate=np.full(3, -0.5), scale=1.0)
    out = binvox_to_canonical(bv, np.eye(4), source="procedural", resolution=16)
    assert np.array_equal(out, g.reshape(16, 2, 16, 2, 16, 2).any(axis=(1, 3, 5)))


def test_resampling_follows_the_frame_rotation():
    # One voxel at source (+x end, low y, high z) must land at canonical
    # (x = -z_s high->low, y = -x_s -> low, z = y_s -> low) under the ShapeNet mapping.
    g = np.zeros((4, 4, 4), bool)
    g[3, 0, 3] = True
    bv = Binvox(grid=g, translate=np.full(3, -0.5), scale=1.0)
    out = binvox_to_canonical(bv, np.eye(4), source="shapenet", resolution=4)
    assert np.argwhere(out).tolist() == [[0, 0, 0]]


def _fixture():
    obj = MODEL / "model_normalized.obj"
    solid = MODEL / "model_normalized.solid.binvox"
    if not (obj.exists() and solid.exists()):
        pytest.skip(f"ShapeNet fixture not found under {MODEL} (../shared is absent in a fresh clone)")
    mesh = trimesh.load(obj, force="mesh", process=False)
    return mesh, read_binvox(solid)


def test_shapenet_binvox_header_matches_the_mesh_bounds():
    mesh, bv = _fixture()
    assert bv.dims == (128, 128, 128)
    # ShapeNet's binvox cube starts at the bbox minimum and spans the longest extent.
    np.testing.assert_allclose(bv.translate, mesh.vertices.min(0), atol=1e-5)
    assert bv.scale == pytest.approx((mesh.vertices.max(0) - mesh.vertices.min(0)).max(), abs=1e-5)


def _canonical_fixture():
    mesh, bv = _fixture()
    verts, transform = normalize(to_canonical(mesh.vertices, "shapenet"))
    return verts, mesh.faces, bv, transform


def test_voxelization_matches_shapenet_binvox_on_its_lattice():
    """The issue's acceptance: binvox 128^3, pooled to 64^3, in our frame, >= 0.90."""
    verts, faces, bv, transform = _canonical_fixture()
    ref, lower, size = binvox_in_frame(bv, transform, "shapenet", pool=2)
    assert ref.shape == (64, 64, 64) and size == pytest.approx(1.0)
    ours = voxelize(verts, faces, 64, lower=lower, size=size)
    score = iou(ours, ref)
    print(f"IoU(voxelize, ShapeNet solid.binvox pooled to 64^3, same lattice, canonical frame) = {score:.4f}")
    assert score >= 0.90  # measured 0.9305 (exact triangle/box overlap scored 0.8668)
    # Issue 13: shutting gaps in the shell must cost nothing here. 1634 / 1756 voxels; one voxel
    # more or less already fails, which is the point.
    assert score >= 0.93
    assert (ref & ~ours).sum() < 0.01 * ref.sum()  # almost nothing of binvox is missed
    # The alignment is a genuine optimum: a one-voxel shift of the lattice or a flip is far worse.
    for axis, step in itertools.product(range(3), (-1, 1)):
        shifted = np.array(lower, dtype=float)
        shifted[axis] += step * size / 64
        assert iou(voxelize(verts, faces, 64, lower=shifted, size=size), ref) < score - 0.1
    for axis in (0, 2):  # nose/tail and up/down flips; the plane is mirror-symmetric in y
        assert iou(np.flip(ours, axis=axis), ref) < score - 0.1


def test_voxelization_matches_shapenet_binvox_resampled_onto_our_grid():
    """The grid the store holds is centred, so here the reference must be resampled."""
    verts, faces, bv, transform = _canonical_fixture()
    ours = voxelize(verts, faces, 64)
    score = iou(ours, binvox_to_canonical(bv, transform, "shapenet", 64))
    print(f"IoU(voxelize, ShapeNet solid.binvox resampled onto the centred 64^3 grid) = {score:.4f}")
    # Measured 0.875. The lattices are offset by 0.27 voxel in x and z; resampling that offset
    # costs more than the voxelizer's own error: our voxels computed on binvox's lattice and
    # resampled the same way agree with ours on the centred grid only to 0.835.
    assert score >= 0.85
    assert score >= 0.875  # issue 13: no worse than the plain flood (1856 / 2121; one voxel fails)
    # Binvox-like 128^3 (one column per voxel) on binvox's lattice, resampled like binvox:
    own = voxelize(verts, faces, 128, supersample=1, lower=binvox_in_frame(bv, transform)[1], size=1.0)
    assert iou(ours, _resample_like(own, bv, transform)) < score  # the ceiling is resampling


def _resample_like(grid128: np.ndarray, bv: Binvox, transform: np.ndarray) -> np.ndarray:
    """Put a 128^3 grid on binvox's lattice (canonical axes) back into source axes and resample."""
    back = Binvox(grid=_to_source_axes(grid128, transform), translate=bv.translate, scale=bv.scale)
    return binvox_to_canonical(back, transform, "shapenet", 64)


def _to_source_axes(grid: np.ndarray, transform: np.ndarray) -> np.ndarray:
    from dataset.geometry.frames import SOURCE_ROTATIONS

    affine = transform[:3, :3] @ SOURCE_ROTATIONS["shapenet"]
    src = [int(np.flatnonzero(np.abs(affine[a]) > 1e-9)[0]) for a in range(3)]
    for a in range(3):
        if affine[a, src[a]] < 0:
            grid = np.flip(grid, axis=a)
    return np.ascontiguousarray(grid.transpose(np.argsort(src)))


def test_lattice_and_resampling_agree_when_the_grids_coincide():
    rng = np.random.default_rng(1)
    g = rng.random((32, 32, 32)) < 0.05
    bv = Binvox(grid=g, translate=np.full(3, -0.5), scale=1.0)
    grid, lower, size = binvox_in_frame(bv, np.eye(4), "shapenet", pool=2)
    np.testing.assert_allclose(lower, -0.5)
    assert size == pytest.approx(1.0)
    assert np.array_equal(grid, binvox_to_canonical(bv, np.eye(4), "shapenet", 16))
    with pytest.raises(ValueError, match="divisible"):
        binvox_in_frame(bv, np.eye(4), "shapenet", pool=3)


def test_reader_follows_a_link_within_the_given_root(tmp_path):
    """Review: read_binvox took the file's own folder as the root, so a link to a sibling
    folder inside the caller's root was refused as "outside the import root"."""
    g = np.zeros((4, 4, 4), bool)
    g[1:3, 1:3, 1:3] = True
    (tmp_path / "b").mkdir()
    (tmp_path / "a").mkdir()
    _write_binvox(tmp_path / "b" / "real.binvox", g, (0.0, 0.0, 0.0), 1.0)
    (tmp_path / "a" / "model.binvox").symlink_to(tmp_path / "b" / "real.binvox")
    assert np.array_equal(read_binvox(tmp_path / "a" / "model.binvox", tmp_path).grid, g)
    with pytest.raises(ValueError, match="outside the import root"):
        read_binvox(tmp_path / "a" / "model.binvox")
