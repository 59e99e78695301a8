"""Scale/centre normalisation into the unit cube shared by voxels and renders."""

from __future__ import annotations

import numpy as np

#: The largest coordinate a source shape (mesh vertex, binvox corner) may have, in its own
#: units (ShapeNet's are about 1, a model in millimetres 1e4): beyond it the measures taken
#: from the raw shape (extents, areas, the curation checks' features) overflow.
MAX_EXTENT = 1e9


def normalize(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre on the bounding-box centre and scale the longest extent to 1.

    The bounding box (not the centroid) is used so that the object always fits
    [-0.5, 0.5]^3 exactly, which is the cube the voxel grid and cameras assume;
    the scale is uniform so shapes keep their proportions (a real attribute signal).
    Returns the new vertices and the 4x4 transform that produced them
    (homogeneous, ``new = T @ [v, 1]``), so other data in the source frame
    (e.g. a binvox grid) can be brought along.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (N, 3), got {v.shape}")
    if len(v) == 0:
        raise ValueError("cannot normalize an empty vertex array")
    if not np.isfinite(v).all():
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise ValueError(f"vertices contain NaN or inf ({bad} bad vertices)")
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = float((hi - lo).max())
    if not extent > 0.0:
        raise ValueError("vertices have zero extent (all points coincide)")
    centre = (lo + hi) / 2.0
    s = 1.0 / extent
    transform = np.eye(4)
    transform[:3, :3] *= s
    transform[:3, 3] = -centre * s
    return (v - centre) * s, transform


def apply_transform(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """Apply a 4x4 affine transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ transform[:3, :3].T + transform[:3, 3]
