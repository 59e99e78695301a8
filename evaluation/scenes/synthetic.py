"""Analytic test frames: boxes standing on a floor, ray-cast exactly, with their true masks.

The scene tests and the scene benchmark need frames whose right answer is known without a
renderer or a trained run: a pinhole camera ``height`` metres above a floor (tilted down by
``pitch``), and boxes of given size, position and yaw standing on it. Each pixel's depth is
the z of the nearest hit; ``labels`` says which box (0 = floor or nothing).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from evaluation.scenes.segment import Intrinsics


@dataclass(frozen=True)
class Box:
    """A box standing on the floor: its centre's x (right) and distance ahead, in metres,
    its size (width across, height, depth ahead) and its yaw about the vertical, radians."""
    x: float
    ahead: float
    size: tuple[float, float, float]
    yaw: float = 0.0


def camera(shape: tuple[int, int] = (480, 640), fov_deg: float = 62.7) -> Intrinsics:
    """Square pixels, principal point at the centre, horizontal field of view ``fov_deg``."""
    h, w = shape
    f = (w / 2) / np.tan(np.radians(fov_deg) / 2)
    return Intrinsics(float(f), float(f), (w - 1) / 2, (h - 1) / 2)


def frame(boxes: list[Box], shape: tuple[int, int] = (480, 640), intr: Intrinsics | None = None,
          height: float = 1.0, pitch_deg: float = 20.0, floor: bool = True,
          max_range: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
    """(depth in metres float32 with 0 = no hit, labels int: k+1 where box k is nearest);
    nothing is read beyond ``max_range`` metres (a Kinect's reach)."""
    intr = intr or camera(shape)
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    p = np.radians(pitch_deg)   # world: x right, y up, z ahead; the camera looks down by pitch
    rot = _camera_to_world(p)
    d = d_cam @ rot.T                          # world direction of each pixel's ray (z_cam = 1)
    origin = np.array([0.0, height, 0.0])
    t_best = np.full((h, w), np.inf)
    labels = np.zeros((h, w), np.int64)
    if floor:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -origin[1] / d[..., 1]
        hit = np.isfinite(t) & (t > 0)
        t_best = np.where(hit, t, t_best)
    for k, b in enumerate(boxes):
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        to_box = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])    # world -> box axes
        centre = np.array([b.x, b.size[1] / 2, b.ahead])
        o = to_box @ (origin - centre)
        dd = d @ to_box.T
        half = np.array(b.size) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / dd, (half - o) / dd
        tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
        hit = (tmax >= tmin) & (tmin > 0) & (tmin < t_best)
        t_best = np.where(hit, tmin, t_best)
        labels = np.where(hit, k + 1, labels)
    seen = np.isfinite(t_best) & (t_best <= max_range)
    depth = np.where(seen, t_best, 0.0).astype(np.float32)   # z_cam = t
    labels = np.where(seen, labels, 0)
    return depth, labels


def _camera_to_world(pitch: float) -> np.ndarray:
    """Rotation of camera axes (x right, y down, z forward) into world axes (x right, y up,
    z ahead) for a camera looking down by ``pitch`` radians."""
    c, s = np.cos(pitch), np.sin(pitch)
    # camera z (forward) -> world (0, -s, c); camera y (down) -> world (0, -c, -s)
    return np.array([[1, 0, 0], [0, -c, -s], [0, -s, c]], dtype=np.float64)
