import numpy as np
import open3d as o3d
import pytest
import trimesh

from dataset.geometry.render import build_scene
from dataset.geometry.voxelize import surface_voxels, voxelize
from evaluation.metrics import iou

R = 64
H = 1.0 / R
CENTRES = -0.5 + (np.arange(R) + 0.5) * H


def _centre_grid() -> np.ndarray:
    return np.stack(np.meshgrid(CENTRES, CENTRES, CENTRES, indexing="ij"), axis=-1)


def _soup(mesh: trimesh.Trimesh, shrink: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Every face its own piece, shuffled, optionally shrunk toward its centroid (gaps)."""
    tri = mesh.triangles.copy()
    if shrink:
        c = tri.mean(axis=1, keepdims=True)
        tri = c + (tri - c) * (1.0 - shrink)
    tri = tri[np.random.default_rng(seed).permutation(len(tri))]
    return tri.reshape(-1, 3), np.arange(len(tri) * 3).reshape(-1, 3)


def test_sphere_is_solid_and_tight():
    r = 0.4
    s = trimesh.creation.icosphere(subdivisions=4, radius=r)
    vox = voxelize(s.vertices, s.faces, R)
    assert vox.shape == (R, R, R) and vox.dtype == bool
    dist = np.linalg.norm(_centre_grid(), axis=-1)
    inscribed = r * np.cos(np.radians(5))  # the icosphere's faces dip slightly inside r
    assert vox[dist < inscribed - H].all()  # no holes inside
    assert not vox[dist > r + H * np.sqrt(3) / 2].any()  # nothing beyond the shell
    expected = 4 / 3 * np.pi * r**3 / H**3
    assert 0.95 * expected < vox.sum() < 1.25 * expected


def test_box_fills_whole_cube_up_to_the_border():
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))  # faces exactly on ±0.5
    assert voxelize(b.vertices, b.faces, R).all()


def test_box_index_order_is_xyz():
    b = trimesh.creation.box(extents=(0.5, 0.25, 0.125))
    vox = voxelize(b.vertices, b.faces, R)
    ext = [np.flatnonzero(vox.any(axis=tuple(j for j in range(3) if j != a))).size for a in range(3)]
    # 0.5 / H = 32 voxels; a face exactly on a voxel boundary may add one layer.
    assert [32 <= ext[0] <= 33, 16 <= ext[1] <= 17, 8 <= ext[2] <= 9] == [True] * 3


def test_triangle_soup_with_gaps_matches_connected_mesh():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    ref = voxelize(s.vertices, s.faces, R)
    v, f = _soup(s)
    assert np.array_equal(voxelize(v, f, R), ref)
    # Cracks far smaller than a voxel (as in ShapeNet soups) must not let the outside in.
    v, f = _soup(s, shrink=0.02)
    assert iou(voxelize(v, f, R), ref) > 0.97
    # Parity-based inside tests fail on overlapping pieces; flood fill does not.
    doubled = voxelize(np.concatenate([s.vertices, s.vertices * 0.9]),
                       np.concatenate([s.faces, s.faces + len(s.vertices)]), R)
    assert np.array_equal(doubled, ref)


def test_open_mesh_with_small_hole_still_filled():
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    keep = np.ones(len(s.faces), bool)
    keep[:3] = False  # a hole much smaller than a voxel
    assert not trimesh.Trimesh(s.vertices, s.faces[keep]).is_watertight
    ref = voxelize(s.vertices, s.faces, R)
    assert np.array_equal(voxelize(s.vertices, s.faces[keep], R), ref)


def test_thin_sheet_survives():
    # A single square sheet (zero thickness) still occupies one voxel layer.
    v = np.array([[-0.3, -0.3, 0.01], [0.3, -0.3, 0.01], [0.3, 0.3, 0.01], [-0.3, 0.3, 0.01]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    vox = voxelize(v, f, R)
    layers = np.flatnonzero(vox.any(axis=(0, 1)))
    assert layers.tolist() == [int((0.01 + 0.5) * R)]
    assert np.array_equal(vox, surface_voxels(v, f, R))


def test_empty_and_invalid_input():
    assert not voxelize(np.zeros((0, 3)), np.zeros((0, 3), int), 16).any()
    with pytest.raises(ValueError):
        voxelize(np.zeros((3, 2)), np.zeros((1, 3), int))
    with pytest.raises(ValueError, match="NaN"):
        voxelize(np.full((3, 3), np.nan), np.array([[0, 1, 2]]))


def test_fill_matches_scipy_fill_holes():
    from scipy import ndimage

    from dataset.geometry.voxelize import fill_enclosed

    rng = np.random.default_rng(5)
    cavities = 0
    for _ in range(3):
        shell = ndimage.binary_dilation(rng.random((24, 24, 24)) < 0.02, iterations=2)
        shell ^= ndimage.binary_erosion(shell)  # hollow blobs with cavities
        ref = ndimage.binary_fill_holes(shell)
        cavities += int((ref & ~shell).sum())
        assert np.array_equal(fill_enclosed(shell), ref)
    assert cavities > 0


@pytest.mark.parametrize("cls", ["couch", "car", "airplane"])
def test_generated_meshes_are_solid_not_hollow(cls):
    """Every voxel whose centre is inside is solid; a leak would leave only the shell.

    (The earlier triangle/box-overlap shell let the flood into 2 of 40 generated cars, car 8 among them.)
    """
    from dataset.geometry.normalize import normalize
    from dataset.synthetic.shapes import generate

    for seed in ([8, 9] if cls == "car" else [0, 1]):
        m = generate(cls, seed).mesh
        v, _ = normalize(np.asarray(m.vertices))
        vox = voxelize(v, m.faces, R)
        assert m.is_watertight  # so ray parity (Open3D's occupancy) is a valid inside test here
        centres = o3d.core.Tensor(_centre_grid().reshape(-1, 3).astype(np.float32))
        inside = build_scene(v, m.faces).compute_occupancy(centres).numpy().reshape(vox.shape) > 0.5
        assert inside.sum() > 1000
        assert vox[inside].all(), f"{cls} seed {seed}: {(inside & ~vox).sum()} inside voxels left empty"
