"""Several objects standing on a floor in one depth frame: the scene the paper's robot sees.

The per-image protocol shows each candidate alone on an empty background; a robot's Kinect sees
all of them at once, on the floor, partly hiding each other. ``render_scene`` builds that frame
from unit-cube meshes and returns, beside the depth, what a segmentation is scored against: each
object's visible mask, its mask when rendered alone, and the share of it the others hide.

Conventions (those of ``render`` and ``frames``, in metres):

* World: +Z up, the floor is the plane z = 0, a square of ``floor_extent`` object sizes a side
  centred under the objects. A mesh is a normalized canonical-frame one (longest side 1, front
  +X, ``normalize``): it is scaled to its ``size_m`` (its longest side in metres), turned by its
  yaw about +Z and stood on the floor (its lowest vertex at z = 0).
* Camera: a ``render.Camera`` at azimuth 0 (on +X, looking toward -X) orbiting a look-at point
  at the objects' mean centre, with the config's elevation and distance (in object sizes, so a
  couch scene and a car scene look alike). Image 640 x 480 with fx = fy = 525 px by default
  (Kinect v1 at 640 px) and the principal point at the image centre: (W/2, H/2) in ``render``'s
  convention, pixel centres at +0.5, i.e. cx = W/2 - 0.5, cy = H/2 - 0.5 counting pixel centres
  at integers as OpenCV does (``Scene.intrinsics``).
* Depth: z-depth in metres, float32, 0.0 where a ray meets nothing (beyond the floor's edge).

Occlusion of an object is 1 - (its pixels in the frame) / (its pixels rendered alone from the same
camera): the share of its silhouette the other objects hide. A layout is drawn (spacing, depth
offsets, yaws, sizes, camera) from the generator passed in, and redrawn until every object's
occlusion is at most ``max_occlusion`` (and the largest is at least ``min_occlusion``), no two
footprints intersect and every object lies wholly inside the frame; the attempts are bounded.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:   # render (and Open3D) load when a scene is rendered, not when configured
    from dataset.geometry.render import Camera

_RANGES = {   # (low, high) inclusive bounds of the numeric fields of SceneConfig
    "width": (16, 4096), "height": (16, 4096), "focal_px": (1.0, 1e5),
    "floor_extent": (2.0, 1000.0), "max_occlusion": (0.0, 0.95), "min_occlusion": (0.0, 0.95),
    "min_visible_px": (1, 10**7), "max_attempts": (1, 10000), "size_jitter": (0.0, 0.5),
    "depth_jitter": (0.0, 5.0), "clearance": (0.0, 1.0),
}


@dataclass(frozen=True)
class SceneConfig:
    """How a scene is drawn; every range is (low, high), lengths in object sizes."""
    width: int = 640
    height: int = 480
    focal_px: float = 525.0                        # Kinect v1 at 640 px
    elevation_deg: tuple[float, float] = (15.0, 35.0)   # inside the training renders' -10..60
    distance: tuple[float, float] = (3.0, 3.8)     # camera to look-at point
    spacing: tuple[float, float] = (0.8, 1.3)      # between neighbours' centres, across the view
    depth_jitter: float = 0.6                      # each object +- this toward/away from the camera
    size_jitter: float = 0.1                       # each object's size times 1 +- this
    clearance: float = 0.02                        # footprints at least this far apart
    floor_extent: float = 12.0
    max_occlusion: float = 0.2
    min_occlusion: float = 0.0
    min_visible_px: int = 400                      # each object's pixels in the frame, at least
    max_attempts: int = 200
    stagger: bool = False      # neighbours alternately 0.35-0.6 sizes before and behind the row

    def __post_init__(self):
        for name, (lo, hi) in _RANGES.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not lo <= v <= hi:
                raise ValueError(f"SceneConfig.{name} = {v!r}: expected a number in [{lo}, {hi}]")
        for name, (lo, hi) in (("elevation_deg", (0.5, 89.0)), ("distance", (0.5, 100.0)),
                               ("spacing", (0.0, 10.0))):
            pair = getattr(self, name)
            if (not isinstance(pair, tuple) or len(pair) != 2
                    or not all(isinstance(x, (int, float)) and math.isfinite(x) for x in pair)
                    or not lo <= pair[0] <= pair[1] <= hi):
                raise ValueError(f"SceneConfig.{name} = {pair!r}: expected (low, high) with "
                                 f"{lo} <= low <= high <= {hi}")
        if self.min_occlusion > self.max_occlusion:
            raise ValueError(f"SceneConfig.min_occlusion ({self.min_occlusion}) exceeds "
                             f"max_occlusion ({self.max_occlusion})")

    @classmethod
    def occluding(cls, low: float, high: float, spacing: tuple[float, float] | None = None
                  ) -> "SceneConfig":
        """The layout for a band of occlusion (the most occluded object hides ``low`` to
        ``high`` of its silhouette): a staggered row, neighbours 0.4-0.9 sizes apart.

        Why: objects in a row at the default spacing barely hide each other (15 frames of demo
        couches: the most occluded object's share median 0.0 %, 75th percentile 0.1 %, none in
        10-20 %), so a band above zero was never drawn in 200 attempts. Staggered and closer,
        the median is 3.7 %, the 75th percentile 18 %, and 1 draw in 14 falls in 10-20 %."""
        return cls(min_occlusion=low, max_occlusion=high, stagger=True,
                   spacing=spacing if spacing is not None else (0.4, 0.9))

    @property
    def fov_deg(self) -> float:
        """The horizontal field of view ``render.Camera`` takes for ``focal_px``."""
        return math.degrees(2.0 * math.atan(self.width / 2.0 / self.focal_px))


@dataclass(frozen=True)
class Placement:
    """Where one object stands: its centre on the floor (metres), yaw and longest side."""
    x: float
    y: float
    yaw_deg: float
    size_m: float


@dataclass
class Scene:
    """One rendered frame and its ground truth, objects in the order they were given."""
    depth: np.ndarray          # (H, W) float32 z-depth in metres, 0 = no reading
    labels: np.ndarray         # (H, W) int16: object index, FLOOR, or BACKGROUND
    alone: np.ndarray          # (N, H, W) bool: each object's silhouette rendered alone
    camera: "Camera"
    placements: list[Placement]
    attempts: int              # layouts drawn until this one passed

    FLOOR = -1
    BACKGROUND = -2

    @property
    def masks(self) -> np.ndarray:
        """(N, H, W) bool: each object's visible pixels in the frame."""
        return self.labels[None] == np.arange(len(self.alone))[:, None, None]

    @property
    def floor(self) -> np.ndarray:
        return self.labels == self.FLOOR

    @property
    def occlusion(self) -> np.ndarray:
        """(N,) share of each object's alone-silhouette hidden by the others."""
        return occlusion_shares(self.masks, self.alone)

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) with pixel centres at integers (OpenCV, KITTI, ``estimate_size``)."""
        k = self.camera.intrinsics()
        return float(k[0, 0]), float(k[1, 1]), float(k[0, 2]) - 0.5, float(k[1, 2]) - 0.5


def occlusion_shares(visible: np.ndarray, alone: np.ndarray) -> np.ndarray:
    """1 - |visible| / |alone| per object ((N, H, W) masks); 1.0 for an object never seen."""
    seen = alone.reshape(len(alone), -1).sum(axis=1)
    kept = (visible & alone).reshape(len(alone), -1).sum(axis=1)
    return np.where(seen > 0, 1.0 - kept / np.maximum(seen, 1), 1.0)


def _check_mesh(i: int, mesh) -> tuple[np.ndarray, np.ndarray]:
    try:
        v, f = (np.asarray(mesh[0], dtype=np.float64), np.asarray(mesh[1]))
    except (TypeError, ValueError, IndexError):
        raise ValueError(f"mesh {i}: expected (vertices, faces) arrays") from None
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0 or f.ndim != 2 or f.shape[1] != 3 \
            or len(f) == 0:
        raise ValueError(f"mesh {i}: expected (N, 3) vertices and (M, 3) faces, got "
                         f"{v.shape} and {f.shape}")
    if not np.isfinite(v).all() or not np.issubdtype(f.dtype, np.integer) \
            or f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"mesh {i}: non-finite vertices or face indices outside 0..{len(v) - 1}")
    extent = float(np.ptp(v, axis=0).max())
    if not 0.5 <= extent <= 2.0:
        raise ValueError(f"mesh {i}: longest side {extent:.4g}; expected a normalized "
                         f"(unit-cube) mesh, longest side 1")
    return v, f


def _footprint(v: np.ndarray, p: Placement) -> np.ndarray:
    """(4, 2) corners on the floor of the object's turned bounding box."""
    lo, hi = v[:, :2].min(axis=0) * p.size_m, v[:, :2].max(axis=0) * p.size_m
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    a = math.radians(p.yaw_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return corners @ rot.T + (p.x, p.y)


def _apart(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    """Two convex quads at least ``gap`` apart along some edge normal (separating axes)."""
    for quad in (a, b):
        for i in range(4):
            edge = quad[(i + 1) % 4] - quad[i]
            n = np.array([-edge[1], edge[0]]) / max(np.linalg.norm(edge), 1e-12)
            pa, pb = a @ n, b @ n
            if pa.max() + gap <= pb.min() or pb.max() + gap <= pa.min():
                return True
    return False


def _placed(v: np.ndarray, p: Placement) -> np.ndarray:
    a = math.radians(p.yaw_deg)
    rot = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                    [0.0, 0.0, 1.0]])
    w = (v * p.size_m) @ rot.T
    return w + (p.x, p.y, -w[:, 2].min())


def _draw(n: int, size_m: float, cfg: SceneConfig, rng: np.random.Generator
          ) -> tuple[list[Placement], float, float]:
    """One layout: placements in the given objects' order, camera elevation and distance."""
    gaps = rng.uniform(*cfg.spacing, size=max(n - 1, 0)) * size_m
    across = np.concatenate([[0.0], np.cumsum(gaps)])
    across -= across.mean()
    slot = rng.permutation(n)        # which place in the row each object takes
    side = float(rng.choice([-1.0, 1.0])) if cfg.stagger else 0.0
    places = []
    for i in range(n):
        ahead = (side * (-1) ** int(slot[i]) * rng.uniform(0.35, 0.6) if cfg.stagger
                 else rng.uniform(-1, 1) * cfg.depth_jitter)
        places.append(Placement(x=float(ahead * size_m),
                                y=float(across[slot[i]]), yaw_deg=float(rng.uniform(0, 360)),
                                size_m=float(size_m * rng.uniform(1 - cfg.size_jitter,
                                                                  1 + cfg.size_jitter))))
    return places, float(rng.uniform(*cfg.elevation_deg)), float(rng.uniform(*cfg.distance))


def _cast(meshes: list[tuple[np.ndarray, np.ndarray]], rays: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """z-depth (0 = miss) and the index of the mesh each ray hits first (-1 = none)."""
    import open3d as o3d

    from dataset.geometry.render import depth_from_hits
    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32)),
                               o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.uint32)))
           for v, f in meshes]
    hits = scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    geom = hits["geometry_ids"].numpy().astype(np.int64)
    index = np.full(geom.shape, -1, dtype=np.int64)
    for i, g in enumerate(ids):
        index[geom == g] = i
    return depth_from_hits(hits["t_hit"].numpy()), index


def render_scene(meshes: list[tuple[np.ndarray, np.ndarray]], size_m: float,
                 rng: np.random.Generator, config: SceneConfig | None = None) -> Scene:
    """Stand ``meshes`` (normalized, canonical frame) of longest side ``size_m`` metres on a
    floor and render one depth frame (see the module's conventions); ValueError when no layout
    passes the config's occlusion, overlap and in-frame checks within ``max_attempts`` draws
    (the message gives the closest one's occlusion)."""
    from dataset.geometry.render import Camera, camera_rays
    cfg = config or SceneConfig()
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy Generator (np.random.default_rng(seed))")
    if not (isinstance(size_m, (int, float)) and math.isfinite(size_m) and 0.01 <= size_m <= 1000):
        raise ValueError(f"size_m = {size_m!r}: expected an object's longest side in metres, "
                         f"0.01 to 1000")
    if not 1 <= len(meshes) <= 16:
        raise ValueError(f"{len(meshes)} meshes; a scene holds 1 to 16 objects")
    checked = [_check_mesh(i, m) for i, m in enumerate(meshes)]
    n, h, w = len(checked), cfg.height, cfg.width
    best: tuple[float, str] = (math.inf, "no layout with apart footprints")
    for attempt in range(1, cfg.max_attempts + 1):
        places, elevation, distance = _draw(n, size_m, cfg, rng)
        feet = [_footprint(v, p) for (v, _), p in zip(checked, places)]
        gap = cfg.clearance * size_m
        if any(not _apart(feet[i], feet[j], gap) for i in range(n) for j in range(i + 1, n)):
            continue
        world = [_placed(v, p) for (v, _), p in zip(checked, places)]
        centre = np.mean([(wv.min(axis=0) + wv.max(axis=0)) / 2 for wv in world], axis=0)
        half = cfg.floor_extent * size_m / 2
        floor_v = np.array([[centre[0] - half, centre[1] - half, 0.0],
                            [centre[0] + half, centre[1] - half, 0.0],
                            [centre[0] + half, centre[1] + half, 0.0],
                            [centre[0] - half, centre[1] + half, 0.0]]) - centre
        floor = (floor_v, np.array([[0, 1, 2], [0, 2, 3]]))
        shifted = [(wv - centre, f) for wv, (_, f) in zip(world, checked)]
        cam = Camera(0.0, elevation, distance * size_m, 0.0, w, h, cfg.fov_deg)
        rays = np.ascontiguousarray(camera_rays([cam])[0])
        depth, index = _cast(shifted + [floor], rays)
        alone = np.stack([_cast([m], rays)[1] == 0 for m in shifted])
        labels = np.where(index == n, Scene.FLOOR, np.where(index < 0, Scene.BACKGROUND, index))
        visible = labels[None] == np.arange(n)[:, None, None]
        occ = occlusion_shares(visible, alone)
        edge = alone[:, 0].any(axis=1) | alone[:, -1].any(axis=1) \
            | alone[:, :, 0].any(axis=1) | alone[:, :, -1].any(axis=1)
        few = visible.reshape(n, -1).sum(axis=1) < cfg.min_visible_px
        if edge.any() or few.any():
            continue
        miss = max(0.0, float(occ.max()) - cfg.max_occlusion) + \
            max(0.0, cfg.min_occlusion - float(occ.max()))
        if miss < best[0]:
            best = (miss, f"occlusion {', '.join(f'{o:.2f}' for o in occ)}")
        if miss == 0.0:
            return Scene(depth.astype(np.float32), labels.astype(np.int16), alone, cam, places,
                         attempt)
    raise ValueError(f"no scene layout of {n} objects with occlusion in [{cfg.min_occlusion}, "
                     f"{cfg.max_occlusion}] inside the frame in {cfg.max_attempts} attempts "
                     f"(closest: {best[1]})" + (
                         f"; objects {cfg.spacing[0]:g}-{cfg.spacing[1]:g} sizes apart"
                         f"{' in a staggered row' if cfg.stagger else ''} seldom hide that much "
                         f"of each other: stand them closer (`evaluation run --scene-spacing`) "
                         f"or ask for less"
                         if cfg.min_occlusion > 0 else ""))
