"""Solid occupancy grids, by ray stabbing at twice the resolution and a flood fill
that shuts gaps up to two voxels wide.

Triangle soups (ShapeNet models are thousands of disconnected, intersecting,
non-watertight pieces) break ray-parity inside tests, so occupancy follows
binvox, which made ShapeNet's own voxels: rays along the three axes through a
``supersample``-times finer lattice of columns mark every voxel that holds a
surface hit, then everything the outside cannot reach by a 6-connected flood
from the grid border is solid. With the default ``supersample=2`` at 64^3 this
is binvox at 128^3 pooled 2x2x2, the reference the issue names.

Why it is sound: along each column the hits are the only places the inside can
change, so a 6-step between two voxels without hits never crosses the surface;
a leak needs a voxel all 12 of whose sub-segments miss the surface, i.e. a hole
about a voxel wide, not the hairline cracks of a soup. What it drops: features
thinner than the column spacing that no column meets (binvox drops them too).

Holes that wide are common, though: a car's window gaps and panel seams are
about a voxel wide, and whether the plain flood runs through one depends on how
the grid happens to meet it (on a held-out ShapeNet car it kept 8,199 of binvox's
14,186 voxels). So ``fill_solid`` floods through the shell thickened by one voxel,
which shuts every gap up to two voxels wide at any grid offset, then grows the
outside back by one voxel, which restores open concavities wider than that. What
this adds to the plain flood is kept where it reaches beyond the thickened shell
(an interior behind a shut gap), and where it is a thin region (a closed part
three or so voxels thick) that touches the outside at few of its voxels; thin
regions open along their length are crevices between parts and stay empty. What
it joins: two sheets one or two free voxels apart over ten or more voxels each
way, which look the same as a thin part whose rim is a seam.

Measured alternatives: the closing alone (everything it shuts kept) also fills
the crevices, which cost the ShapeNet fixture 0.02 IoU; a visibility vote from
every voxel centre (inside when rays escape the mesh in at most a few of 26
directions) fills open cups, whose bottoms see out through a small solid angle,
and empties much of an interior behind several seams; deciding only the thin
regions by such a vote did no better than the rule above on generated meshes
(it missed 3-voxel slabs behind seams) and cost up to 100 ms of rays on a bumpy
sphere. On the ShapeNet fixture the IoU with binvox is 0.93 on binvox's own
lattice and 0.875 on the centred grid, as with the plain flood (the exact
triangle/box overlap used before scored 0.87 and left some generated cars
hollow); and it is fast, since the hits come back from Embree as arrays
(10-30 ms for typical meshes at 64^3).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import open3d as o3d
from scipy import ndimage

from .render import build_scene

#: Stored with every grid; grids from another method are recomputed by the voxel job.
VOXEL_METHOD = "raystab2-flood6-close1"

#: A thin added region is kept (a closed thin part) when at most this share of its
#: voxels touch the outside. Measured on generated meshes with and without cut seams:
#: crevices between parts >= 0.5, thin parts behind a seam 0.002-0.12.
_OPEN_SHARE = 0.25


def surface_voxels(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int = 64,
    supersample: int = 2,
    lower: Sequence[float] = (-0.5, -0.5, -0.5),
    size: float = 1.0,
    nthreads: int = 0,
) -> np.ndarray:
    """Boolean (R, R, R) grid, [x, y, z], of voxels holding a ray/surface hit.

    The grid is the cube ``lower + [0, size]^3``; the default is the canonical
    unit cube. Hits up to one voxel outside it are clamped onto the border
    voxels (a normalized mesh's extremal faces lie exactly on the boundary);
    anything further out is ignored.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (N, 3) vertices and (M, 3) faces, got {v.shape}, {f.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or inf")
    r, ss = int(resolution), int(supersample)
    if r < 1 or ss < 1 or not size > 0:
        raise ValueError(f"need resolution >= 1, supersample >= 1 and size > 0, got {r}, {ss}, {size}")
    grid = np.zeros((r, r, r), dtype=bool)
    if len(f) == 0:
        return grid
    lower = np.asarray(lower, dtype=np.float64)
    # Work in grid units (one voxel = 1) so float32 rays keep sub-voxel precision.
    v = (v - lower) * (r / size)
    scene = build_scene(v, f, nthreads)
    n = r * ss
    cols = (np.arange(n) + 0.5) / ss  # column positions, in voxels
    # Only columns that meet the mesh's bounding box can hit (a car fills a quarter of the
    # square, on average): casting just those saves a quarter of the time.
    first = np.clip(np.ceil((v.min(0) - 1e-3) * ss - 0.5), 0, n).astype(int)
    last = np.clip(np.floor((v.max(0) + 1e-3) * ss - 0.5), -1, n - 1).astype(int)
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        u, w = (a.ravel() for a in np.meshgrid(*(np.arange(first[a], last[a] + 1) for a in others), indexing="ij"))
        if u.size == 0:
            continue
        rays = np.zeros((u.size, 6), dtype=np.float32)
        rays[:, others[0]], rays[:, others[1]] = cols[u], cols[w]
        rays[:, axis] = -(r + 1)  # start a grid's length before the grid, pointing in
        rays[:, 3 + axis] = 1.0
        hit = scene.list_intersections(o3d.core.Tensor(rays), nthreads=nthreads)
        ids = hit["ray_ids"].numpy()
        k = np.floor(hit["t_hit"].numpy().astype(np.float64) - (r + 1)).astype(np.int64)
        keep = (k >= -1) & (k <= r)
        idx = np.empty((int(keep.sum()), 3), dtype=np.int64)
        idx[:, others[0]] = u[ids[keep]] // ss
        idx[:, others[1]] = w[ids[keep]] // ss
        idx[:, axis] = np.clip(k[keep], 0, r - 1)
        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid


def voxelize(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int = 64,
    supersample: int = 2,
    lower: Sequence[float] = (-0.5, -0.5, -0.5),
    size: float = 1.0,
    nthreads: int = 0,
) -> np.ndarray:
    """Solid occupancy (R, R, R) bool, indexed [x, y, z], over ``lower + [0, size]^3``.

    Expects vertices already canonical and normalized (see ``normalize``); by
    default voxel (i, j, k) covers ``-0.5 + [i, i+1) / R`` along x, and so on.
    ``lower``/``size`` put the grid on another lattice, e.g. a reference
    voxelization's, so two grids can be compared without resampling either.
    """
    return fill_solid(surface_voxels(vertices, faces, resolution, supersample, lower, size, nthreads))


def fill_solid(shell: np.ndarray) -> np.ndarray:
    """``fill_enclosed``, plus what lies behind gaps in the shell up to two voxels wide.

    The outside is flooded through the free space the shell leaves when thickened
    by one voxel (3x3x3), which shuts those gaps, and grown back by one voxel short
    of the shell, which undoes the thickening wherever the outside is wider than
    the gap it came through. Of the regions this adds to the plain flood, those
    reaching beyond the thickened shell are kept, and so are thin ones of which at
    most ``_OPEN_SHARE`` of the voxels touch the outside. See the module docstring.
    """
    shell = np.asarray(shell, dtype=bool)
    solid = np.zeros(shell.shape, dtype=bool)
    if not shell.any():
        return solid
    # Beyond the shell's bounding box all is outside: work inside it, padded so that
    # the thickened shell never meets the border.
    box = tuple(slice(int(i[0]), int(i[-1]) + 1) for i in (
        np.flatnonzero(shell.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)))
    sub = np.pad(shell[box], 2)
    near = _dilate(sub)
    outside = _dilate(~fill_enclosed(near)) & ~sub
    free = ~outside & ~sub
    labels, count = ndimage.label(free)
    # The plain flood reaches exactly the regions the grown-back outside touches.
    reached = np.zeros(count + 1, dtype=bool)
    reached[labels[_dilate(outside, cross=True) & free]] = True
    keep = ~reached
    keep[labels[free & ~near]] = True  # beyond the thickened shell
    thin = free & ~keep[labels]
    if thin.any():
        size = np.bincount(labels[thin], minlength=count + 1)
        touching = np.bincount(labels[thin & _dilate(outside)], minlength=count + 1)
        keep |= (size > 0) & (touching <= _OPEN_SHARE * size)
    keep[0] = False
    solid[box] = (sub | keep[labels])[2:-2, 2:-2, 2:-2]
    return solid


def _dilate(grid: np.ndarray, cross: bool = False) -> np.ndarray:
    """3x3x3 (or, with ``cross``, 6-neighbour) dilation by shifted ORs; many times
    faster than ``ndimage.binary_dilation``. Nothing enters from beyond the border."""
    out = grid.copy()
    for axis in range(3):
        src = grid if cross else out.copy()
        lo = (slice(None),) * axis + (slice(None, -1),)
        hi = (slice(None),) * axis + (slice(1, None),)
        out[hi] |= src[lo]
        out[lo] |= src[hi]
    return out


def fill_enclosed(shell: np.ndarray) -> np.ndarray:
    """Shell plus every empty voxel the outside cannot reach (6-connected flood).

    One connected-component pass: the same result as
    ``ndimage.binary_fill_holes`` but 2-3x faster, since that one dilates
    iteratively until convergence.
    """
    labels, count = ndimage.label(~shell)  # default structure: 6-connectivity
    outside = np.zeros(count + 1, dtype=bool)
    for face in (labels[0], labels[-1], labels[:, 0], labels[:, -1], labels[:, :, 0], labels[:, :, -1]):
        outside[face] = True
    outside[0] = False  # label 0 is the shell itself
    return ~outside[labels]
