"""Welding: merge vertices at bit-identical positions (indexing changes, geometry does not).

OBJ and STL exporters duplicate a vertex per face, group or normal, so every hard edge becomes a
seam; topology checks and the mesh readers weld first.
"""
from __future__ import annotations

import numpy as np


def weld(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices at bit-identical positions and drop unreferenced ones; faces unchanged.

    Geometry-preserving, unlike a tolerance merge: only the indexing changes.
    """
    return weld_corners(np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
                 .reshape(-1, 3))


def weld_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bit-identical corner positions; vertices keep their order of first use."""
    corners = np.ascontiguousarray(corners, dtype="<f8") + 0.0  # -0.0 -> 0.0
    keys = corners.view(np.dtype((np.void, 24))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return corners[first[order]], rank[inverse.ravel()].reshape(-1, 3).astype(np.int64)
