"""Solid occupancy grids over the canonical unit cube.

Triangle soups (ShapeNet models are thousands of disconnected, intersecting,
non-watertight pieces) break ray-parity inside tests, so occupancy is computed
the way binvox does it: mark every voxel whose cube intersects a triangle
(exact triangle/box overlap, Open3D C++), then flood-fill the outside from the
grid border (6-connected) and call everything the flood cannot reach solid.
Gaps narrower than a voxel are sealed by the surface shell, which is exactly the
robustness a soup needs. At 64^3 this takes ~10-30 ms per mesh, most of it
spent pulling Open3D's sparse voxel list into numpy.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy import ndimage


def surface_voxels(vertices: np.ndarray, faces: np.ndarray, resolution: int = 64) -> np.ndarray:
    """Boolean (R, R, R) grid, [x, y, z], of voxels whose cube intersects a triangle.

    Geometry up to one voxel outside [-0.5, 0.5]^3 is clamped onto the border
    voxels (Open3D assigns a face lying exactly on +0.5 to voxel R, which would
    otherwise drop the extremal faces of every normalized mesh); anything
    further out is ignored.
    """
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (N, 3) vertices and (M, 3) faces, got {v.shape}, {f.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain NaN or inf")
    r = int(resolution)
    grid = np.zeros((r, r, r), dtype=bool)
    if len(f) == 0:
        return grid
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    vg = o3d.geometry.VoxelGrid.create_from_triangle_mesh_within_bounds(
        mesh, 1.0 / r, np.full(3, -0.5), np.full(3, 0.5)
    )
    voxels = vg.get_voxels()
    if not voxels:
        return grid
    idx = np.array([vox.grid_index for vox in voxels], dtype=np.int64)
    idx = idx[((idx >= -1) & (idx <= r)).all(axis=1)]
    idx = np.clip(idx, 0, r - 1)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid


def voxelize(vertices: np.ndarray, faces: np.ndarray, resolution: int = 64) -> np.ndarray:
    """Solid occupancy (R, R, R) bool, indexed [x, y, z] over [-0.5, 0.5]^3.

    Expects vertices already canonical and normalized (see ``normalize``).
    Voxel (i, j, k) covers ``-0.5 + [i, i+1) / R`` along x, and so on.
    """
    return fill_enclosed(surface_voxels(vertices, faces, resolution))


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


def pack(vox: np.ndarray) -> bytes:
    """Bit-pack a boolean grid (C order) for storage: 64^3 → 32 KiB."""
    return np.packbits(np.asarray(vox, dtype=bool).ravel()).tobytes()


def unpack(data: bytes, resolution: int = 64) -> np.ndarray:
    """Inverse of ``pack`` for a cubic grid of the given resolution."""
    n = int(resolution) ** 3
    if len(data) != (n + 7) // 8:
        raise ValueError(f"{len(data)} bytes is not a packed {resolution}^3 grid ({(n + 7) // 8} expected)")
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), count=n)
    return bits.astype(bool).reshape((resolution,) * 3)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean grids (1.0 when both are empty)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"shape mismatch {a.shape} vs {b.shape}")
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)
