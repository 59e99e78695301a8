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
import io
import math
import zipfile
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
        f = (self.width / 2.0) / math.tan(math.radians(self.fov_deg) / 2.0)
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def position(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        a, e = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        return self.distance * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])

    def extrinsic(self) -> np.ndarray:
        """4x4 world→camera transform (OpenCV axes: x right, y down, z forward).

        The image's right axis is built from the azimuth alone, so the pose stays
        well defined straight above or below the object (elevation ±90). Cached per
        camera (rays, culling and storage all ask for it); a fresh copy is returned.
        """
        cached = self.__dict__.get("_pose")
        if cached is None:
            cached = self._pose()
            object.__setattr__(self, "_pose", cached)
        return cached.copy()

    def _pose(self) -> np.ndarray:
        a, e, r = (math.radians(x) for x in (self.azimuth_deg, self.elevation_deg, self.roll_deg))
        forward = -np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
        right = np.array([-math.sin(a), math.cos(a), 0.0])
        down = np.cross(forward, right)
        # Roll: turn the image axes about the optical axis.
        right, down = math.cos(r) * right + math.sin(r) * down, -math.sin(r) * right + math.cos(r) * down
        rot = np.stack([right, down, forward])
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = -rot @ self.position()
        return pose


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


def build_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """BVH over the mesh; built once and reused for every view of an object."""
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.uint32)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (N, 3) vertices and (M, 3) faces, got {v.shape}, {f.shape}")
    if f.size and int(f.max()) >= len(v):
        raise ValueError(f"face index {int(f.max())} out of range for {len(v)} vertices")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v)), o3d.core.Tensor(np.ascontiguousarray(f)))
    return scene


def _image_size(cameras: list[Camera]) -> tuple[int, int]:
    if not cameras:
        raise ValueError("need at least one camera")
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) != 1:
        raise ValueError(f"all cameras of a batch must share one image size, got {sorted(sizes)}")
    return sizes.pop()


def _ray_affine(cam: Camera) -> np.ndarray:
    """(4, 6) map from (u + 0.5, v + 0.5, 1, 1) to a ray [origin, direction].

    direction = R^T K^-1 [u, v, 1] (unit camera-z, so t_hit is z-depth); the 4th
    input picks up the camera centre as origin. Generating rays as one matrix
    product per view is several times faster than Open3D's ``create_rays_pinhole``.
    """
    affine = np.zeros((4, 6))
    affine[:3, 3:] = (cam.extrinsic()[:3, :3].T @ np.linalg.inv(cam.intrinsics())).T
    affine[3, :3] = cam.position()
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
        for cam, rect, n in zip(cameras, rects, counts):
            np.dot(_pixels(*rect, w, h), _ray_affine(cam), out=rays[start:start + n])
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
    poses = np.stack([c.extrinsic() for c in cameras])
    ks = np.stack([c.intrinsics() for c in cameras])
    pc = np.einsum("nij,cj->nci", poses[:, :3, :3], corners) + poses[:, None, :3, 3]
    rects = []
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.einsum("nij,ncj->nci", ks, pc)[..., :2] / pc[..., 2:3]
    for cam, p, q in zip(cameras, pc, uv):
        if (p[:, 2] <= 1e-6).any():  # box reaches behind the camera: no safe bound
            rects.append((0, cam.width, 0, cam.height))
            continue
        u0 = int(np.clip(np.floor(q[:, 0].min() - 0.5) - 1, 0, cam.width))
        u1 = int(np.clip(np.ceil(q[:, 0].max() - 0.5) + 2, 0, cam.width))
        v0 = int(np.clip(np.floor(q[:, 1].min() - 0.5) - 1, 0, cam.height))
        v1 = int(np.clip(np.ceil(q[:, 1].max() - 0.5) + 2, 0, cam.height))
        rects.append((u0, max(u0, u1), v0, max(v0, v1)))
    return rects


def _cast(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> dict[str, np.ndarray]:
    hits = scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays)))
    return {"t_hit": hits["t_hit"].numpy(), "normals": hits["primitive_normals"].numpy()}


def cast_depth(
    scene: o3d.t.geometry.RaycastingScene,
    cameras: list[Camera],
    bounds: tuple[np.ndarray, np.ndarray] | None = None,
    dtype: npt.DTypeLike = np.float32,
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
    depth = depth_from_hits(scene.cast_rays(o3d.core.Tensor.from_numpy(rays))["t_hit"].numpy())
    start = 0
    for img, (u0, u1, v0, v1), n in zip(out, rects, counts):
        img[v0:v1, u0:u1] = depth[start:start + n].reshape(v1 - v0, u1 - u0)
        start += n
    return out


def depth_from_hits(t_hit: np.ndarray) -> np.ndarray:
    """Map Open3D's t_hit (inf on miss) to depth with a 0.0 background, in place."""
    depth = np.asarray(t_hit, dtype=np.float32)
    return np.nan_to_num(depth, copy=False, nan=0.0, posinf=0.0, neginf=0.0)


def _bounds(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    v = np.asarray(vertices, dtype=np.float64)
    return (v.min(axis=0), v.max(axis=0)) if len(v) else None


def render_depth(vertices: np.ndarray, faces: np.ndarray, cameras: list[Camera]) -> np.ndarray:
    """(N, H, W) float32 z-depth images, background 0.0, all views in one cast."""
    return cast_depth(build_scene(vertices, faces), cameras, _bounds(vertices))


def camera_arrays(cameras: list[Camera]) -> dict[str, np.ndarray]:
    """Column arrays describing the cameras, for storage next to the images."""
    return {
        "azimuth_deg": np.array([c.azimuth_deg for c in cameras], dtype=np.float32),
        "elevation_deg": np.array([c.elevation_deg for c in cameras], dtype=np.float32),
        "distance": np.array([c.distance for c in cameras], dtype=np.float32),
        "roll_deg": np.array([c.roll_deg for c in cameras], dtype=np.float32),
        "intrinsics": np.stack([c.intrinsics() for c in cameras]).astype(np.float32),
        "extrinsics": np.stack([c.extrinsic() for c in cameras]).astype(np.float32),
    }


def npz_bytes(arrays: dict[str, np.ndarray], compresslevel: int = 1) -> bytes:
    """A deflate-compressed .npz (what ``np.savez_compressed`` writes) as bytes, for blobs.

    ``np.savez_compressed`` fixes zlib level 6; depth maps are mostly flat background, so
    level 1 is ~30% faster for ~30% more bytes, which keeps storage well below the cost of
    the ray cast.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED,
                         compresslevel=compresslevel) as zf:
        for key, arr in arrays.items():
            with zf.open(key + ".npy", "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def load_npz(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data)) as z:
        return {k: z[k] for k in z.files}


def render_shaded(
    vertices: np.ndarray,
    faces: np.ndarray,
    k: int = 12,
    size: int = 256,
    elevation_deg: float = 20.0,
    distance: float = 2.5,
    fov_deg: float = 40.0,
) -> np.ndarray:
    """(K, H, W) uint8 Lambert-shaded turntable on a white background, for people.

    A headlight (light at the camera) with |n·l| shading is used because soup
    meshes have inconsistently oriented normals; back faces must not go black.
    """
    cams = turntable(k, elevation_deg, distance, size, fov_deg)
    scene = build_scene(vertices, faces)
    rays = camera_rays(cams)
    hits = _cast(scene, rays)
    d = rays[..., 3:]
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    lambert = np.abs(np.sum(hits["normals"] * d, axis=-1))
    grey = 40.0 + 190.0 * lambert  # darkest surface stays well apart from the background
    img = np.where(np.isfinite(hits["t_hit"]), grey, 255.0)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)
