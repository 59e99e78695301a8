"""Headless depth and shaded rendering with Open3D's ray-casting scene (Embree).

Conventions (shared with the voxel grids, see ``frames``):

* Cameras orbit the origin of the canonical frame. A camera at azimuth ``a``,
  elevation ``e`` and distance ``d`` sits at ``d (cos e cos a, cos e sin a, sin e)``
  and looks at the origin; azimuth 0 sees the object's front (+X), 90 its left.
  Positive roll turns the image content counter-clockwise on screen (the
  camera rolls clockwise about its optical axis).
* Camera axes follow OpenCV / Open3D: +x right, +y down, +z forward. ``extrinsic()``
  is the 4x4 world→camera transform; pixel (u, v) covers [u, u+1) x [v, v+1) and
  its centre is at (u + 0.5, v + 0.5), so the principal point (W/2, H/2) is the
  image centre. This is exactly what ``RaycastingScene.create_rays_pinhole`` uses.
* Depth is the z-depth along the optical axis (not the ray length) in scene
  units — the object is normalized into [-0.5, 0.5]^3 — so a pixel back-projects
  as ``depth * K^-1 [u + 0.5, v + 0.5, 1]``. Background (no hit) is 0.0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import open3d as o3d
from threadpoolctl import ThreadpoolController

_GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# Ray generation is a matmul; a multi-threaded OpenBLAS leaves its workers
# spinning afterwards, which slowed the following Embree cast by up to 50%.
_BLAS = ThreadpoolController()


@dataclass(frozen=True)
class Camera:
    """A pinhole camera orbiting the origin, looking at it."""

    azimuth_deg: float
    elevation_deg: float = 0.0
    distance: float = 2.5
    roll_deg: float = 0.0
    width: int = 224
    height: int = 224
    fov_deg: float = 40.0  # horizontal field of view; pixels are square

    def intrinsics(self) -> np.ndarray:
        """3x3 K with square pixels and the principal point at the image centre."""
        return camera_matrices([self])[1][0].copy()

    def position(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return camera_matrices([self])[2][0].copy()

    def extrinsic(self) -> np.ndarray:
        """4x4 world→camera transform (OpenCV axes: x right, y down, z forward).

        The image's right axis is built from the azimuth alone, so the pose stays
        well defined straight above or below the object (elevation ±90).
        """
        return camera_matrices([self])[0][0].copy()


def camera_matrices(cameras: list[Camera]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 4, 4) extrinsics, (N, 3, 3) intrinsics and (N, 3) centres, for all cameras at once.

    One vectorized pass: per-camera numpy calls cost more than the rays of a small image.
    Culling, rays and storage all ask for the same cameras, so the last few are cached
    (read-only arrays).
    """
    return _camera_matrices(tuple(cameras))


@functools.lru_cache(maxsize=4)
def _camera_matrices(cameras: tuple[Camera, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    az, el, dist, roll, w, h, fov = (np.array(x, dtype=np.float64) for x in zip(*(
        (c.azimuth_deg, c.elevation_deg, c.distance, c.roll_deg, c.width, c.height, c.fov_deg)
        for c in cameras)))
    a, e, r = np.radians(az), np.radians(el), np.radians(roll)
    out = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
    forward = -out
    right = np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], axis=-1)
    down = np.cross(forward, right)
    cr, sr = np.cos(r)[:, None], np.sin(r)[:, None]
    right, down = cr * right + sr * down, -sr * right + cr * down  # roll about the optical axis
    rot = np.stack([right, down, forward], axis=1)
    centre = dist[:, None] * out
    pose = np.zeros((len(cameras), 4, 4))
    pose[:, :3, :3] = rot
    pose[:, :3, 3] = -np.einsum("nij,nj->ni", rot, centre)
    pose[:, 3, 3] = 1.0
    f = (w / 2.0) / np.tan(np.radians(fov) / 2.0)
    k = np.zeros((len(cameras), 3, 3))
    k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = f, f, w / 2.0, h / 2.0, 1.0
    for a in (pose, k, centre):
        a.flags.writeable = False
    return pose, k, centre


def sample_views(
    n: int,
    seed: int = 0,
    elevation_range: tuple[float, float] = (-10.0, 60.0),
    distance: float | tuple[float, float] = 2.5,
    roll_jitter_deg: float = 0.0,
    jitter: float = 0.5,
    width: int = 224,
    height: int = 224,
    fov_deg: float = 40.0,
) -> list[Camera]:
    """``n`` cameras spread evenly (equal area) over a band of the view sphere.

    A spherical Fibonacci lattice restricted to the elevation band covers the
    sphere far more evenly than i.i.d. sampling, so every object gets front,
    side and rear views even for small ``n``. ``jitter`` (0..1) moves each view
    randomly within its lattice cell and a random azimuth offset rotates the whole
    set, so different seeds give different but equally even view sets.
    ``distance`` is fixed or a (min, max) range sampled uniformly.
    """
    if n <= 0:
        raise ValueError("n must be positive")
    lo, hi = sorted(elevation_range)
    if lo < -90 or hi > 90:
        raise ValueError(f"elevation_range must lie in [-90, 90], got {elevation_range}")
    rng = np.random.default_rng(seed)
    s_lo, s_hi = math.sin(math.radians(lo)), math.sin(math.radians(hi))
    i = np.arange(n)
    frac = np.clip((i + 0.5 + jitter * rng.uniform(-0.5, 0.5, n)) / n, 0.0, 1.0)
    elev = np.degrees(np.arcsin(s_lo + frac * (s_hi - s_lo)))  # uniform in sin(e): equal area
    az_step = 2.0 * math.pi / n
    az = rng.uniform(0, 2 * math.pi) + i * _GOLDEN_ANGLE + jitter * rng.uniform(-0.5, 0.5, n) * az_step
    az = np.degrees(az) % 360.0
    if isinstance(distance, tuple):
        dist = rng.uniform(distance[0], distance[1], n)
    else:
        dist = np.full(n, float(distance))
    roll = rng.uniform(-roll_jitter_deg, roll_jitter_deg, n) if roll_jitter_deg > 0 else np.zeros(n)
    return [
        Camera(float(az[k]), float(elev[k]), float(dist[k]), float(roll[k]), width, height, fov_deg)
        for k in range(n)
    ]


def turntable(k: int, elevation_deg: float = 20.0, distance: float = 2.5, size: int = 256,
              fov_deg: float = 40.0) -> list[Camera]:
    """``k`` cameras at evenly spaced azimuths starting at the front (azimuth 0)."""
    return [Camera(360.0 * i / k, elevation_deg, distance, 0.0, size, size, fov_deg) for i in range(k)]


def view_label(azimuth_deg: float) -> str:
    """Coarse view name; left and right are folded together by symmetry."""
    a = float(azimuth_deg) % 360.0
    if a > 180.0:
        a = 360.0 - a
    if a <= 22.5:
        return "front"
    if a <= 67.5:
        return "front-side"
    if a <= 112.5:
        return "side"
    if a <= 157.5:
        return "side-rear"
    return "rear"


def build_scene(vertices: np.ndarray, faces: np.ndarray, nthreads: int = 0) -> o3d.t.geometry.RaycastingScene:
    """BVH over the mesh; built once and reused for every view of an object.

    ``nthreads`` (here and in the casts below): 0 uses every core, which is right in one
    process; a pool of workers should split the cores instead of each taking them all.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.uint32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (N, 3) vertices and (M, 3) faces, got {v.shape}, {f.shape}")
    if f.size and int(f.max()) >= len(v):
        raise ValueError(f"face index {int(f.max())} out of range for {len(v)} vertices")
    scene = o3d.t.geometry.RaycastingScene(nthreads=int(nthreads))
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(np.ascontiguousarray(f)))
    return scene


def _image_size(cameras: list[Camera]) -> tuple[int, int]:
    if not cameras:
        raise ValueError("need at least one camera")
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"all cameras of a batch must share one image size, got {sorted(sizes)}")
    return sizes.pop()


def _ray_affines(cameras: list[Camera]) -> np.ndarray:
    """(N, 4, 6) maps from (u + 0.5, v + 0.5, 1, 1) to a ray [origin, direction].

    direction = R^T K^-1 [u, v, 1] (unit camera-z, so t_hit is z-depth); the 4th
    input picks up the camera centre as origin. Generating rays as one matrix
    product per view is several times faster than Open3D's ``create_rays_pinhole``.
    """
    pose, k, centre = camera_matrices(cameras)
    affine = np.zeros((len(cameras), 4, 6))
    affine[:, :3, 3:] = np.swapaxes(np.swapaxes(pose[:, :3, :3], 1, 2) @ np.linalg.inv(k), 1, 2)
    affine[:, 3, :3] = centre
    return affine.astype(np.float32)


@functools.lru_cache(maxsize=8)
def _pixel_grid(w: int, h: int) -> np.ndarray:
    """(h, w, 4) homogeneous pixel centres (u + 0.5, v + 0.5, 1, 1), built once per size."""
    u, v = np.meshgrid(np.arange(w, dtype=np.float32) + 0.5, np.arange(h, dtype=np.float32) + 0.5)
    ones = np.ones_like(u)
    grid = np.stack([u, v, ones, ones], axis=-1)
    grid.flags.writeable = False
    return grid


def _pixels(u0: int, u1: int, v0: int, v1: int, w: int, h: int) -> np.ndarray:
    """Homogeneous pixel centres (rows v0..v1, columns u0..u1) as an (n, 4) array."""
    return _pixel_grid(w, h)[v0:v1, u0:u1].reshape(-1, 4)


def _rays(cameras: list[Camera], rects: list[tuple[int, int, int, int]]) -> np.ndarray:
    """(sum of rect areas, 6) float32 rays for each camera's pixel rectangle, in order."""
    counts = [(u1 - u0) * (v1 - v0) for u0, u1, v0, v1 in rects]
    rays = np.empty((sum(counts), 6), dtype=np.float32)
    w, h = _image_size(cameras)
    start = 0
    with _BLAS.limit(limits=1, user_api="blas"):
        for affine, rect, n in zip(_ray_affines(cameras), rects, counts):
            np.matmul(_pixels(*rect, w, h), affine, out=rays[start:start + n])
            start += n
    return rays


def camera_rays(cameras: list[Camera]) -> np.ndarray:
    """(N, H, W, 6) float32 rays, identical to ``RaycastingScene.create_rays_pinhole``."""
    w, h = _image_size(cameras)
    return _rays(cameras, [(0, w, 0, h)] * len(cameras)).reshape(len(cameras), h, w, 6)


def _visible_rects(cameras: list[Camera], lo: np.ndarray,
                   hi: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Per camera, the pixel box (u0, u1, v0, v1), half-open, outside which no ray can meet
    the box [lo, hi].

    The box's 8 corners project to a convex region that contains the object's
    image; pixels whose centre lies outside its bounding rectangle (plus one
    pixel of slack for rounding) are background and need no ray. All cameras at once.
    """
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    w, h = _image_size(cameras)
    poses, ks, _ = camera_matrices(cameras)
    pc = np.einsum("nij,cj->nci", poses[:, :3, :3], corners) + poses[:, None, :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.einsum("nij,ncj->nci", ks, pc)[..., :2] / pc[..., 2:3]
    lo_uv, hi_uv = uv.min(axis=1), uv.max(axis=1)  # (n, 2)
    u0 = np.clip(np.floor(lo_uv[:, 0] - 0.5) - 1, 0, w)
    u1 = np.clip(np.ceil(hi_uv[:, 0] - 0.5) + 2, 0, w)
    v0 = np.clip(np.floor(lo_uv[:, 1] - 0.5) - 1, 0, h)
    v1 = np.clip(np.ceil(hi_uv[:, 1] - 0.5) + 2, 0, h)
    behind = (pc[..., 2] <= 1e-6).any(axis=1)  # box reaches behind the camera: no safe bound
    u0[behind], u1[behind], v0[behind], v1[behind] = 0, w, 0, h
    u1, v1 = np.maximum(u0, u1), np.maximum(v0, v1)
    return [(int(a), int(b), int(c), int(d)) for a, b, c, d in zip(u0, u1, v0, v1)]


def _cast(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray, nthreads: int = 0) -> dict[str, np.ndarray]:
    hits = scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)), nthreads=nthreads)
    return {"t_hit": hits["t_hit"].numpy(), "normals": hits["primitive_normals"].numpy()}


def cast_depth(
    scene: o3d.t.geometry.RaycastingScene,
    cameras: list[Camera],
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    dtype: npt.DTypeLike = np.float32,
    nthreads: int = 0,
) -> np.ndarray:
    """(N, H, W) z-depth of a prepared scene in ``dtype``, background 0.0.

    All views go to Embree in one batched cast. With ``bounds`` (the mesh's
    axis-aligned box) only pixels inside each view's projected box get a ray;
    the result is identical, and thin or small objects cost a fraction of the rays.
    """
    w, h = _image_size(cameras)
    if bounds is None:
        rects = [(0, w, 0, h)] * len(cameras)
    else:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
        rects = _visible_rects(cameras, lo, hi)
    counts = [(u1 - u0) * (v1 - v0) for u0, u1, v0, v1 in rects]
    out = np.zeros((len(cameras), h, w), dtype=dtype)
    if sum(counts) == 0:
        return out
    rays = _rays(cameras, rects)
    depth = depth_from_hits(_cast(scene, rays, nthreads)["t_hit"])
    start = 0
    for img, (u0, u1, v0, v1), n in zip(out, rects, counts):
        img[v0:v1, u0:u1] = depth[start:start + n].reshape(v1 - v0, u1 - u0)
        start += n
    return out


def depth_from_hits(t_hit: np.ndarray) -> np.ndarray:
    """Map Open3D's t_hit (inf on miss) to depth with a 0.0 background, in place."""
    depth = np.asarray(t_hit, dtype=np.float32)
    depth[~np.isfinite(depth)] = 0.0
    return depth


def _bounds(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    v = np.asarray(vertices, dtype=np.float64)
    return (v.min(axis=0), v.max(axis=0)) if len(v) else None


def render_depth(vertices: np.ndarray, faces: np.ndarray, cameras: list[Camera],
                 dtype: npt.DTypeLike = np.float32, nthreads: int = 0) -> np.ndarray:
    """(N, H, W) z-depth images in ``dtype``, background 0.0, all views in one cast."""
    return cast_depth(build_scene(vertices, faces, nthreads), cameras, _bounds(vertices), dtype, nthreads)


def camera_arrays(cameras: list[Camera]) -> dict[str, np.ndarray]:
    """Column arrays describing the cameras, for storage next to the images."""
    pose, k, _ = camera_matrices(cameras)
    return {
        "azimuth_deg": np.array([c.azimuth_deg for c in cameras], dtype=np.float32),
        "elevation_deg": np.array([c.elevation_deg for c in cameras], dtype=np.float32),
        "distance": np.array([c.distance for c in cameras], dtype=np.float32),
        "roll_deg": np.array([c.roll_deg for c in cameras], dtype=np.float32),
        "intrinsics": k.astype(np.float32),
        "extrinsics": pose.astype(np.float32),
    }


def render_shaded(
    vertices: np.ndarray,
    faces: np.ndarray,
    k: int = 12,
    size: int = 256,
    elevation_deg: float = 20.0,
    distance: float = 2.5,
    fov_deg: float = 40.0,
    nthreads: int = 0,
) -> np.ndarray:
    """(K, H, W) uint8 Lambert-shaded turntable on a white background, for people.

    A headlight (light at the camera) with |n·l| shading is used because soup
    meshes have inconsistently oriented normals; back faces must not go black.
    """
    cams = turntable(k, elevation_deg, distance, size, fov_deg)
    scene = build_scene(vertices, faces, nthreads)
    rays = camera_rays(cams)
    hits = _cast(scene, rays, nthreads)
    d = rays[..., 3:]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    lambert = np.abs(np.sum(hits["normals"] * d, axis=-1))
    grey = 40.0 + 190.0 * lambert  # darkest surface stays well apart from the background
    img = np.where(np.isfinite(hits["t_hit"]), grey, 255.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
