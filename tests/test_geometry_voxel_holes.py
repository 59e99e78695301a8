"""The solid fill across holes (issue 13): gaps up to two voxels wide at any grid offset are
shut, while open shapes, crevices between parts and thin sheets are left as they are.

The bodies are built from single-sheet panels with seams cut in, like ShapeNet's car bodies;
"inside" is every voxel whose centre lies inside the closed body the panels outline.
"""

import numpy as np
import open3d as o3d
import pytest
import trimesh
from trimesh.intersections import slice_faces_plane

from dataset.geometry.normalize import normalize
from dataset.geometry.render import build_scene
from dataset.geometry.voxelize import fill_enclosed, fill_solid, surface_voxels, voxelize

R = 64
H = 1.0 / R
CENTRES = np.stack(np.meshgrid(*[-0.5 + (np.arange(R) + 0.5) * H] * 3, indexing="ij"), axis=-1)
OFFSETS = (0.0, 0.25, 0.5, 0.75)  # sub-voxel shifts of the body against the grid


def _shift(offset: float) -> np.ndarray:
    """A different phase along each axis, so every axis sees several offsets."""
    return np.array([offset, (offset + 0.3) % 1, (offset + 0.6) % 1]) * H


def _panel(axis, coord, lo, hi, cuts=()):
    """A rectangle at x[axis] = coord spanning lo..hi in the other two axes (in order), minus
    bands cut right across it: (0 or 1 for which of those axes, centre, width)."""
    others = [a for a in range(3) if a != axis]
    edges = [{lo[0], hi[0]}, {lo[1], hi[1]}]
    for which, c, w in cuts:
        edges[which] |= {c - w / 2, c + w / 2}
    edges = [np.array(sorted(e)) for e in edges]
    quads = []
    for a0, a1 in zip(edges[0][:-1], edges[0][1:]):
        for b0, b1 in zip(edges[1][:-1], edges[1][1:]):
            mid = ((a0 + a1) / 2, (b0 + b1) / 2)
            if any(abs(mid[which] - c) < w / 2 for which, c, w in cuts):
                continue
            q = np.full((4, 3), float(coord))
            q[:, others[0]], q[:, others[1]] = [a0, a1, a1, a0], [b0, b0, b1, b1]
            quads.append(q)
    v = np.concatenate(quads)
    f = np.array([[0, 1, 2], [0, 2, 3]]) + 4 * np.arange(len(quads))[:, None, None]
    return v, f.reshape(-1, 3)


def _join(parts):
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return np.concatenate([v for v, _ in parts]), np.concatenate([f + o for (_, f), o in zip(parts, offsets)])


def _box(lo, hi, seam=0.0, lid=True, window=0.0):
    """A closed box of six panels. ``seam`` > 0 cuts seams that wide: a window line round the
    sides, front and back, two door seams a side, one seam each way across the roof, one
    across the floor. ``lid=False`` leaves the top off; ``window`` cuts a square that wide
    out of the lid's centre."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    z = lo[2] + 0.6 * (hi[2] - lo[2])
    s = [seam] if seam else []
    yz, xz, xy = (lo[[1, 2]], hi[[1, 2]]), (lo[[0, 2]], hi[[0, 2]]), (lo[[0, 1]], hi[[0, 1]])
    parts = [_panel(0, c, *yz, [(1, z, w) for w in s] + [(0, 0.03, w) for w in s]) for c in (lo[0], hi[0])]
    parts += [_panel(1, c, *xz, [(1, z, w) for w in s] + [(0, x, w) for w in s for x in (-0.1, 0.17)])
              for c in (lo[1], hi[1])]
    parts.append(_panel(2, lo[2], *xy, [(0, -0.2, w) for w in s]))
    if lid and window:
        c, h = (lo + hi) / 2, window / 2
        parts += [_panel(2, hi[2], (lo[0], lo[1]), (c[0] - h, hi[1])), _panel(2, hi[2], (c[0] + h, lo[1]), hi[[0, 1]]),
                  _panel(2, hi[2], (c[0] - h, lo[1]), (c[0] + h, c[1] - h)),
                  _panel(2, hi[2], (c[0] - h, c[1] + h), (c[0] + h, hi[1]))]
    elif lid:
        parts.append(_panel(2, hi[2], *xy, [(0, 0.05, w) for w in s] + [(1, -0.02, w) for w in s]))
    return _join(parts)


def _inside_box(lo, hi) -> np.ndarray:
    return np.all((CENTRES > lo) & (CENTRES < hi), axis=-1)


CAR_BODY = (np.array([-0.4, -0.18, -0.15]), np.array([0.4, 0.18, 0.15]))


@pytest.mark.parametrize("offset", OFFSETS)
@pytest.mark.parametrize("seam", [1, 2])
def test_seamed_body_stays_solid(seam, offset):
    """Panel seams one and two voxels wide, wherever the grid meets them."""
    lo, hi = (b + _shift(offset) for b in CAR_BODY)
    v, f = _box(lo, hi, seam=seam * H)
    inside = _inside_box(lo, hi)
    shell = surface_voxels(v, f)
    assert fill_enclosed(shell)[inside & ~shell].mean() < 0.05  # the plain flood runs through the seams
    vox = voxelize(v, f)
    assert vox[inside].mean() >= 0.99
    assert not vox[~_inside_box(lo - H, hi + H)].any()  # nothing beyond the body's own voxels


@pytest.mark.parametrize("offset", OFFSETS)
@pytest.mark.parametrize("seam", [1, 2])
def test_thin_closed_part_with_seams_stays_solid(seam, offset):
    """A slab three voxels thick (a wing, a door panel): everything in it is within a voxel of
    the surface, yet it is a closed part, not a crevice."""
    lo = np.array([-0.4, -0.18, -1.5 * H]) + _shift(offset)
    hi = np.array([0.4, 0.18, 1.5 * H]) + _shift(offset)
    v, f = _box(lo, hi, seam=seam * H)
    inside = _inside_box(lo, hi)
    shell = surface_voxels(v, f)
    assert (inside & ~shell).sum() > 1000
    assert fill_enclosed(shell)[inside & ~shell].mean() < 0.05
    assert voxelize(v, f)[inside].mean() >= 0.99


@pytest.mark.parametrize("offset", OFFSETS)
def test_open_shapes_stay_open(offset):
    """A lidless box (cup), a box with a four-voxel window in its lid and an open bowl: the
    bottom of each sees out only through a small solid angle, but none is closed."""
    lo, hi = np.full(3, -0.3) + _shift(offset), np.full(3, 0.3) + _shift(offset)
    bowl = trimesh.creation.icosphere(subdivisions=4, radius=0.4)
    bowl.apply_translation(_shift(offset))
    shapes = {"cup": _box(lo, hi, lid=False), "window": _box(lo, hi, window=4 * H),
              "bowl": (bowl.vertices, bowl.faces[bowl.triangles_center[:, 2] < 0.05 + _shift(offset)[2]])}
    for name, (v, f) in shapes.items():
        assert np.array_equal(voxelize(v, f), surface_voxels(v, f)), name


def _two_sheets(wx: float, wy: float, gap: float):
    """Two parallel wx x wy rectangles ``gap`` voxels apart (z), open all round."""
    rect = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * [wx / 2, wy / 2, 0]
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    return np.concatenate([rect + [0, 0, 0.01], rect + [0, 0, 0.01 + gap * H]]), np.concatenate([quad, quad + 4])


def test_parallel_sheets_stay_sheets_unless_as_close_as_a_shut_gap():
    # Three free voxel layers apart: the middle one lies beyond the thickened shell, so the
    # outside runs in between.
    for gap in (3.5, 4, 6):
        v, f = _two_sheets(0.6, 0.6, gap)
        assert np.array_equal(voxelize(v, f), surface_voxels(v, f)), gap
    # One or two layers apart but narrow (5 or 10 voxels across): open along its length, a crevice.
    for wx, wy in ((0.6, 0.08), (0.16, 0.16)):
        for gap in (1.5, 2, 3):
            v, f = _two_sheets(wx, wy, gap)
            assert np.array_equal(voxelize(v, f), surface_voxels(v, f)), (wx, wy, gap)
    # One or two layers apart and wide: locally the same as a thin closed part whose rim is a
    # seam up to two voxels wide (a wing with open leading and trailing edges), so it is filled.
    # Pinned here because a plain flood, or binvox, would leave it empty.
    v, f = _two_sheets(0.6, 0.6, 2)
    shell = surface_voxels(v, f)
    assert (voxelize(v, f) & ~shell).sum() == 38 * 38


@pytest.mark.parametrize("cls", ["couch", "car", "airplane"])
def test_crevices_of_generated_meshes_stay_empty(cls):
    """Watertight meshes, so the plain flood is exact: the gaps between a couch's cushions and
    arms, a car's wheel arches, the space under a wing must come out exactly the same."""
    from dataset.synthetic.shapes import generate

    for seed in range(4):
        m = generate(cls, seed).mesh
        v, _ = normalize(np.asarray(m.vertices))
        assert np.array_equal(voxelize(v, m.faces), fill_enclosed(surface_voxels(v, m.faces))), seed


def _seamed(mesh: trimesh.Trimesh, cuts) -> trimesh.Trimesh:
    """Seams (axis, position, width) through a mesh: the faces in the slab
    |x[axis] - position| < width / 2 are removed where they cross it steeply (normal within
    60 degrees of the slab's plane), so each gap is 1-1.15 widths wide, as a panel seam is."""
    for axis, pos, width in cuts:
        n = np.eye(3)[axis]
        lo, hi = n * (pos - width / 2), n * (pos + width / 2)
        below = slice_faces_plane(mesh.vertices, mesh.faces, -n, lo)[:2]
        above = slice_faces_plane(mesh.vertices, mesh.faces, n, hi)[:2]
        slab = trimesh.Trimesh(*slice_faces_plane(*slice_faces_plane(mesh.vertices, mesh.faces, n, lo)[:2], -n, hi)[:2],
                               process=False)
        flat = (slab.vertices, slab.faces[np.abs(slab.face_normals[:, axis]) >= 0.5])
        v, f = _join([below, above, flat])
        mesh = trimesh.Trimesh(v, f, process=False)
    return mesh


@pytest.mark.parametrize("seam", [1, 2])
def test_generated_car_with_seams_stays_solid(seam):
    """Door seams, a window line and a roof seam cut into generated cars."""
    from dataset.synthetic.shapes import generate

    for seed in (0, 1, 2):
        m = generate("car", seed).mesh
        v, _ = normalize(np.asarray(m.vertices))
        centres = o3d.core.Tensor(CENTRES.reshape(-1, 3).astype(np.float32))
        inside = build_scene(v, m.faces).compute_occupancy(centres).numpy().reshape((R,) * 3) > 0.5
        whole = voxelize(v, m.faces)
        cut = _seamed(trimesh.Trimesh(v, m.faces, process=False),
                      [(0, -0.2, seam * H), (0, 0.13, seam * H), (2, 0.02, seam * H), (1, 0.011, seam * H)])
        shell = surface_voxels(cut.vertices, cut.faces)
        assert fill_enclosed(shell)[inside & ~shell].mean() < 0.5
        vox = voxelize(cut.vertices, cut.faces)
        assert vox[inside].mean() >= 0.99, seed
        assert (vox & ~whole).sum() <= 0.005 * whole.sum(), seed  # no more than the uncut car's own grid


def test_fill_solid_adds_to_the_plain_flood_only():
    from scipy import ndimage

    rng = np.random.default_rng(7)
    for _ in range(3):
        shell = ndimage.binary_dilation(rng.random((32, 32, 32)) < 0.01, iterations=2)
        shell ^= ndimage.binary_erosion(shell)
        shell &= rng.random(shell.shape) < 0.9  # pinholes
        plain = fill_enclosed(shell)
        assert not (plain & ~fill_solid(shell)).any()
    assert not fill_solid(np.zeros((8, 8, 8), bool)).any()
    assert fill_solid(np.ones((8, 8, 8), bool)).all()
