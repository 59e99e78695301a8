"""Canonical object frame and the axis mappings into it.

Every mesh in the platform is expressed in one frame so that voxel grids, depth
views and view labels mean the same thing for every source:

* right-handed, +Z up;
* the object's front faces +X;
* the object's left side is toward +Y (forward × left = up, as in ROS).

Azimuth is measured counter-clockwise seen from above (about +Z), starting at
+X, so a camera at azimuth 0 and elevation 0 sits on the +X axis and looks at
the object's front; azimuth 90 looks at its left side.

ShapeNetCore (v1 and v2) models are stored +Y up with their front toward -Z.
This was determined on the fixture airplane
(02691156/a0d3a490ee1b74762a4947824596dce3): the vertical tail fin (the only
geometry above y = 0.06) and the horizontal stabiliser sit at z ≈ +0.21, the
nose tapers to a point at z ≈ -0.24 and the wings sweep back toward +z, so the
nose points to -Z. The mapping is therefore ``axes_matrix(up="+y", front="-z")``,
i.e. canonical (x, y, z) = (-z_s, -x_s, y_s); tests/test_geometry_frames.py checks
the nose lands at +X and the fin at +Z on the real fixture.
"""

from __future__ import annotations

import numpy as np

_AXES = {"x": 0, "y": 1, "z": 2}


def _axis_vector(spec: str) -> np.ndarray:
    """Parse '+y', '-z' or 'x' into a unit vector of the source frame."""
    s = spec.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    name = s.lstrip("+-")
    if name not in _AXES or len(s) - len(name) > 1:
        raise ValueError(f"axis spec must look like '+x', '-y' or 'z', got {spec!r}")
    v = np.zeros(3)
    v[_AXES[name]] = sign
    return v


def axes_matrix(up: str, front: str) -> np.ndarray:
    """Rotation taking a source frame with the given up/front axes to the canonical one.

    Loose files come with whatever convention their tool used; naming the source's
    up and front axes is enough to fix a proper rotation (det +1), so a mirrored
    object can never be produced by mistake.
    Returns R (3x3) with ``canonical = R @ source``.
    """
    u, f = _axis_vector(up), _axis_vector(front)
    if abs(float(u @ f)) > 0:
        raise ValueError(f"up {up!r} and front {front!r} must be perpendicular")
    left = np.cross(u, f)  # canonical +Y = up × front
    return np.stack([f, left, u])


SOURCE_ROTATIONS: dict[str, np.ndarray] = {
    "shapenet": axes_matrix(up="+y", front="-z"),
    "procedural": np.eye(3),  # generators build directly in the canonical frame
}


def to_canonical(vertices: np.ndarray, source: str) -> np.ndarray:
    """Rotate (N, 3) vertices of a known source into the canonical frame."""
    try:
        rot = SOURCE_ROTATIONS[source]
    except KeyError:
        raise ValueError(
            f"unknown source {source!r}; known: {sorted(SOURCE_ROTATIONS)} "
            "(use axes_matrix(up, front) for loose files)"
        ) from None
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape (N, 3), got {v.shape}")
    return v @ rot.T
