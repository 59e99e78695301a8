"""Sensor-realistic depth: turn a clean rendered depth image into one a Kinect or RealSense gives.

Renders (``render.py``) are exact z-depth in scene units with background 0; real frames are
noisy, quantized, full of holes at grazing surfaces and behind edges, partly occluded and full
of background. Training only on clean renders leaves the model blind to all of that (issue 27.4),
so ``corrupt_depth`` adds, in this order, each switchable in ``SensorNoise``:

1. **background clutter** outside the object (pixels that were 0): a tilted back wall, a floor
   plane in the lower part of the image and a few boxes behind the object; only pixels that
   were 0 are filled, so the object's own pixels are never changed by this step;
2. **occluders**: elliptic blobs over part of the object, nearer than it (their own depth);
3. **range**: readings outside ``[min_range_m, max_range_m]`` become 0;
4. **axial noise**, Gaussian with sigma(z, theta) = a + b (z - z0)^2 + c theta^2 / (pi/2 - theta)^2
   / sqrt(z) in metres (z metres, theta the angle between surface normal and view ray).
   Kinect v1: a = 1.2 mm, b = 1.9 mm/m^2, z0 = 0.4 m, c = 0.1 mm (Nguyen, Izadi & Lovell 2012,
   "Modeling Kinect sensor noise for improved 3D reconstruction and tracking", 3DIMPVT);
   Kinect v2: 1.5 - 0.5 z + 0.3 z^2 mm (Fankhauser et al. 2015, "Kinect v2 for mobile robot
   navigation: evaluation and modeling", ICAR) written in the same form; RealSense D435: the
   stereo RMS error z^2 * subpixel / (f * baseline) with f = 385 px, baseline 50 mm and 0.08
   px subpixel RMS (Intel's D400 depth tuning guide);
5. **disparity quantization** for triangulating sensors: depth is snapped to the grid
   z = f b / (k * step) for integer k (Kinect v1: f = 580 px, b = 75 mm, 1/8 px), so the step
   grows as z^2 / (f b) * step; then the output's own step (1 mm for uint16 millimetres);
6. **missing pixels**: at grazing angles (a logistic in theta around ``grazing_deg``), in the
   projector's shadow beside depth edges (a background pixel is hidden from the projector by a
   nearer pixel within the disparity difference f b (1/z_near - 1/z_far) along the baseline),
   at depth jumps (mixed pixels) and a small uniform rate.

Depth is converted to metres with ``scene_scale_m`` (metres per scene unit; a normalized object
is 1 unit long, so 1.0 means a 1 m object seen from 2.2-2.8 m) and back. It sets how far away the
sensor sees the render, not the object's true size: keep the render's 2.2-2.8 units inside the
sensor's range (Kinect 0.4-4.5 m: scale up to about 1.5), or every pixel is out of range. Everything random comes
from the numpy ``Generator`` passed in, so a seed reproduces a batch exactly. Normals come from
the depth image itself (back-projected with the view's intrinsics), as a sensor's would.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

#: (low, high) inclusive bounds of every numeric field of ``SensorNoise``.
_RANGES = {
    "scene_scale_m": (0.01, 50.0), "sigma_a_m": (0.0, 0.1), "sigma_b": (0.0, 0.1),
    "sigma_z0_m": (0.0, 5.0), "sigma_angle_m": (0.0, 0.01), "noise_scale": (0.0, 10.0),
    "focal_px": (1.0, 5000.0), "baseline_m": (0.0, 1.0), "disparity_step_px": (0.0, 1.0),
    "output_step_m": (0.0, 0.1), "min_range_m": (0.0, 10.0), "max_range_m": (0.1, 100.0),
    "grazing_deg": (30.0, 89.9), "grazing_width_deg": (0.1, 30.0), "grazing_prob": (0.0, 1.0),
    "shadow_prob": (0.0, 1.0), "edge_jump_m": (0.001, 10.0), "edge_prob": (0.0, 1.0),
    "dropout": (0.0, 0.5), "occluders": (0.0, 10.0), "occluder_size": (0.02, 1.0),
    "clutter_prob": (0.0, 1.0),
}


@dataclass(frozen=True)
class SensorNoise:
    """Parameters of ``corrupt_depth``; a constructor that validates every range.

    Use a preset (``kinect_v1``, ``kinect_v2``, ``realsense_d435``, ``clean``) and
    ``dataclasses.replace`` what differs. A zero probability or scale switches its step off.
    """

    scene_scale_m: float = 1.0       # metres per scene unit

    # Axial noise: sigma = a + b (z - z0)^2 + angle term, times noise_scale (0 = off).
    sigma_a_m: float = 0.0012
    sigma_b: float = 0.0019          # metres of sigma per m^2 of (z - z0)^2
    sigma_z0_m: float = 0.4
    sigma_angle_m: float = 0.0001
    noise_scale: float = 1.0

    # Quantization (disparity_step_px = 0: none) and the working range.
    focal_px: float = 580.0          # the sensor's focal length, for disparity
    baseline_m: float = 0.075
    disparity_step_px: float = 0.125
    output_step_m: float = 0.001
    min_range_m: float = 0.4
    max_range_m: float = 4.5

    # Missing pixels.
    grazing_deg: float = 75.0
    grazing_width_deg: float = 3.0
    grazing_prob: float = 1.0
    shadow_prob: float = 1.0
    edge_jump_m: float = 0.05
    edge_prob: float = 0.3
    dropout: float = 0.005

    # Scene around the object.
    occluders: float = 0.5           # mean number of occluder blobs per image (Poisson)
    occluder_size: float = 0.15      # blob radius, as a fraction of the object's pixel extent
    clutter_prob: float = 0.8

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"SensorNoise.{f.name} must be a finite number, got {v!r}")
            lo, hi = _RANGES[f.name]
            if not lo <= v <= hi:
                raise ValueError(f"SensorNoise.{f.name} = {v} is outside [{lo}, {hi}]")
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"SensorNoise.min_range_m ({self.min_range_m}) must be below "
                             f"max_range_m ({self.max_range_m})")

    @classmethod
    def kinect_v1(cls, **overrides) -> SensorNoise:
        """Structured light (Nguyen et al. 2012 axial noise, 1/8-px disparity, 75 mm baseline)."""
        return replace(cls(), **overrides)

    @classmethod
    def kinect_v2(cls, **overrides) -> SensorNoise:
        """Time of flight: Fankhauser et al. 2015's 1.5 - 0.5 z + 0.3 z^2 mm, no disparity
        steps and no projector shadow, but mixed (flying) pixels at depth jumps."""
        return replace(cls(sigma_a_m=0.0012917, sigma_b=0.0003, sigma_z0_m=0.8333,
                           sigma_angle_m=0.0001, focal_px=365.0, baseline_m=0.0,
                           disparity_step_px=0.0, min_range_m=0.5, max_range_m=4.5,
                           grazing_deg=78.0, shadow_prob=0.0, edge_prob=0.6), **overrides)

    @classmethod
    def realsense_d435(cls, **overrides) -> SensorNoise:
        """Active stereo: RMS z^2 * 0.08 / (385 px * 50 mm), 1/32-px disparity steps."""
        return replace(cls(sigma_a_m=0.0, sigma_b=0.08 / (385.0 * 0.05), sigma_z0_m=0.0,
                           sigma_angle_m=0.0002, focal_px=385.0, baseline_m=0.05,
                           disparity_step_px=1.0 / 32.0, min_range_m=0.3, max_range_m=6.0,
                           grazing_deg=72.0, edge_prob=0.4, dropout=0.01), **overrides)

    @classmethod
    def clean(cls, **overrides) -> SensorNoise:
        """Every step off: ``corrupt_depth`` returns the input (as float32)."""
        return replace(cls(noise_scale=0.0, disparity_step_px=0.0, output_step_m=0.0,
                           min_range_m=0.0, max_range_m=100.0, grazing_prob=0.0,
                           shadow_prob=0.0, edge_prob=0.0, dropout=0.0, occluders=0.0,
                           clutter_prob=0.0), **overrides)

    def to_dict(self) -> dict:
        return asdict(self)

    def sigma_m(self, z_m: np.ndarray, theta: np.ndarray | float = 0.0) -> np.ndarray:
        """Axial noise sigma in metres at depth ``z_m`` (metres) and incidence ``theta`` (rad)."""
        z = np.maximum(np.asarray(z_m, dtype=np.float64), 1e-3)
        t = np.clip(np.asarray(theta, dtype=np.float64), 0.0, math.pi / 2 - 1e-3)
        angle = self.sigma_angle_m * t ** 2 / (math.pi / 2 - t) ** 2 / np.sqrt(z)
        return self.noise_scale * (self.sigma_a_m + self.sigma_b * (z - self.sigma_z0_m) ** 2
                                   + angle)

    def quantize_m(self, z_m: np.ndarray) -> np.ndarray:
        """Disparity quantization (triangulating sensors), then the output step."""
        z = np.asarray(z_m, dtype=np.float64)
        if self.disparity_step_px > 0 and self.baseline_m > 0:
            fb = self.focal_px * self.baseline_m
            with np.errstate(divide="ignore", invalid="ignore"):
                k = np.round(fb / z / self.disparity_step_px)
                z = np.where((z > 0) & (k > 0), fb / (np.maximum(k, 1) * self.disparity_step_px),
                             0.0)
        if self.output_step_m > 0:
            z = np.round(z / self.output_step_m) * self.output_step_m
        return z


def incidence_angles(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Angle (rad) between each pixel's surface normal and its view ray, from the depth image.

    Pixels are back-projected with ``K`` (OpenCV convention, pixel centres at +0.5); the normal
    is the cross product of central differences, taken one-sided where a neighbour is missing
    or across a jump of more than 5 % of the depth. Pixels with no usable neighbours get 0.
    """
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ kinv.T
    pts = rays * d[..., None]
    valid = d > 0

    def diff(axis: int) -> np.ndarray:
        fwd = np.roll(pts, -1, axis=axis) - pts
        bwd = pts - np.roll(pts, 1, axis=axis)
        dn, dp = np.roll(d, -1, axis=axis), np.roll(d, 1, axis=axis)
        ok_f = (dn > 0) & (np.abs(dn - d) < 0.05 * d)
        ok_b = (dp > 0) & (np.abs(dp - d) < 0.05 * d)
        edge = [slice(None)] * 2
        edge[axis] = -1
        ok_f[tuple(edge)] = False
        edge[axis] = 0
        ok_b[tuple(edge)] = False
        out = np.where(ok_f[..., None] & ok_b[..., None], (fwd + bwd) / 2.0,
                       np.where(ok_f[..., None], fwd, np.where(ok_b[..., None], bwd, np.nan)))
        return out

    n = np.cross(diff(1), diff(0))
    norm = np.linalg.norm(n, axis=-1)
    view = -pts / np.maximum(np.linalg.norm(pts, axis=-1, keepdims=True), 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.abs(np.einsum("hwc,hwc->hw", n, view)) / norm
    theta = np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), 0.0, 1.0))
    return np.where(valid, theta, 0.0)


def _shadow(d_m: np.ndarray, fx: float, baseline_units_px: float, max_shift: int = 32) -> np.ndarray:
    """Pixels the projector cannot light: a nearer pixel k columns toward the projector (+u)
    with k < f b (1 / z_near - 1 / z_far) hides them. ``baseline_units_px`` is f * b in the
    image's pixels times metres (fx of the image times the baseline)."""
    h, w = d_m.shape
    out = np.zeros_like(d_m, dtype=bool)
    with np.errstate(divide="ignore"):
        inv = np.where(d_m > 0, 1.0 / d_m, 0.0)
    if not (d_m > 0).any():
        return out
    # No shadow is wider than the largest disparity difference in the image.
    widest = int(np.ceil(baseline_units_px * (inv.max() - inv[d_m > 0].min())))
    for k in range(1, min(max_shift, widest, w - 1) + 1):
        near = np.zeros_like(inv)
        near[:, :-k] = inv[:, k:]
        hides = (d_m > 0) & (near > inv) & (k < baseline_units_px * (near - inv))
        out |= hides
    return out


def _clutter(d: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Background for the pixels that are 0 (scene units): a tilted wall and boxes behind the
    object's farthest point, and a floor plane below the camera (seen where rays point down)."""
    h, w = d.shape
    obj = d > 0
    far = float(d[obj].max()) if obj.any() else 2.5
    v, u = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    x, y = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    # Wall: plane n . X = c in camera coordinates, facing the camera with a random tilt.
    tilt = rng.normal(0.0, 0.25, size=2)
    wall_at = far + rng.uniform(0.2, 1.5)
    with np.errstate(divide="ignore", invalid="ignore"):
        wall = wall_at / (1.0 + tilt[0] * x + tilt[1] * y)
        # Floor: the plane Y = height below the camera (+y is down), nearer toward the bottom.
        floor = np.where(y > 1e-3, rng.uniform(0.3, 1.5) / y, np.inf)
    bg = np.where((wall > 0) & np.isfinite(wall), wall, np.inf)
    bg = np.minimum(bg, floor)
    for _ in range(int(rng.integers(0, 4))):   # boxes standing around, behind the object
        cu, cv = rng.uniform(0, w), rng.uniform(0, h)
        hw, hh = rng.uniform(0.05, 0.3) * w, rng.uniform(0.05, 0.3) * h
        inside = (np.abs(u - cu) < hw) & (np.abs(v - cv) < hh)
        bg = np.where(inside, np.minimum(bg, far + rng.uniform(0.05, 0.8)), bg)
    bg = np.where(np.isfinite(bg), bg, 0.0)
    return np.where(obj, d, bg)


def _occlude(d: np.ndarray, n: int, size: float, rng: np.random.Generator) -> tuple[np.ndarray,
                                                                                      np.ndarray]:
    """``n`` elliptic blobs centred on object pixels, nearer than the object's nearest point."""
    h, w = d.shape
    obj = np.argwhere(d > 0)
    hit = np.zeros(d.shape, dtype=bool)
    if n == 0 or len(obj) == 0:
        return d, hit
    extent = float(max(np.ptp(obj[:, 0]), np.ptp(obj[:, 1]), 1))
    near = float(d[d > 0].min())
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    out = d.copy()
    for _ in range(n):
        cy, cx = obj[int(rng.integers(len(obj)))]
        ry, rx = extent * size * rng.uniform(0.5, 1.5, size=2)
        blob = ((v - cy) / ry) ** 2 + ((u - cx) / rx) ** 2 <= 1.0
        z = near * rng.uniform(0.5, 0.9)
        out = np.where(blob, np.minimum(np.where(out > 0, out, np.inf), z), out)
        hit |= blob
    return out, hit


def rough_mask(mask: np.ndarray, rng: np.random.Generator, grow_px: tuple[int, int] = (-1, 3)
               ) -> np.ndarray:
    """A segmentation mask as people draw or detectors give them: the object mask (H, W) or
    (N, H, W) grown (or, for negative values, shrunk) by a random whole number of pixels in
    ``grow_px`` per image, so a strip of floor or clutter leaks in as in the shared Kinect
    sofa's hand-drawn mask. Multiply a ``corrupt_depth`` output by it for a masked query."""
    from scipy import ndimage
    m = np.asarray(mask, dtype=bool)
    lo, hi = (int(x) for x in grow_px)
    if lo > hi or max(abs(lo), abs(hi)) > 64:
        raise ValueError(f"grow_px must be (low, high) with low <= high within +-64, got {grow_px}")
    out = []
    for img in (m[None] if m.ndim == 2 else m):
        k = int(rng.integers(lo, hi + 1))
        if k > 0:
            img = ndimage.binary_dilation(img, iterations=k)
        elif k < 0:
            img = ndimage.binary_erosion(img, iterations=-k)
        out.append(img)
    res = np.stack(out)
    return res[0] if m.ndim == 2 else res


def corrupt_depth(depth: np.ndarray, K: np.ndarray, params: SensorNoise,
                  rng: np.random.Generator, return_masks: bool = False):
    """Sensor-like depth from clean renders: (H, W) or (N, H, W) float, scene units, 0 = none.

    ``K`` is the (3, 3) intrinsics of every image or (N, 3, 3) per image (the render stores
    them per view; for a crop shift cx, cy by the crop's corner). Returns float32 of the same
    shape; with ``return_masks`` also a dict of bool arrays ``object`` (the clean mask),
    ``occluded``, ``dropped`` (set to 0 by the missing-pixel model) and ``clutter`` (background
    filled in). One call draws everything from ``rng`` in a fixed order: same seed, same output.
    """
    if not isinstance(params, SensorNoise):
        raise TypeError(f"params must be a SensorNoise, got {type(params).__name__}")
    if not isinstance(rng, np.random.Generator):
        raise TypeError("rng must be a numpy Generator (np.random.default_rng(seed))")
    d = np.asarray(depth)
    single = d.ndim == 2
    if single:
        d = d[None]
    if d.ndim != 3 or 0 in d.shape:
        raise ValueError(f"depth must be (H, W) or (N, H, W), got shape {np.shape(depth)}")
    if not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"depth must be float (scene units), got {d.dtype}")
    if not np.isfinite(d).all() or (d < 0).any():
        raise ValueError("depth must be finite and >= 0 (0 = no reading)")
    Ks = np.asarray(K, dtype=np.float64)
    Ks = np.broadcast_to(Ks, (len(d), 3, 3)) if Ks.shape == (3, 3) else Ks
    if Ks.shape != (len(d), 3, 3) or not np.isfinite(Ks).all() or (Ks[:, 0, 0] <= 0).any():
        raise ValueError(f"K must be (3, 3) or ({len(d)}, 3, 3) intrinsics with fx > 0, "
                         f"got shape {np.shape(K)}")
    p = params
    outs, masks = [], {k: [] for k in ("object", "occluded", "dropped", "clutter")}
    for img, k in zip(d.astype(np.float64), Ks):
        obj = img > 0
        cur = img
        if p.clutter_prob > 0 and rng.random() < p.clutter_prob:
            cur = _clutter(cur, k, rng)
        clutter = (cur > 0) & ~obj
        n_occ = int(rng.poisson(p.occluders)) if p.occluders > 0 else 0
        cur, occluded = _occlude(cur, n_occ, p.occluder_size, rng)
        z = cur * p.scene_scale_m
        z = np.where((z >= p.min_range_m) & (z <= p.max_range_m), z, 0.0)
        has = z > 0
        theta = incidence_angles(z, k)
        if p.noise_scale > 0:
            z = np.where(has, z + rng.standard_normal(z.shape) * p.sigma_m(z, theta), 0.0)
            z = np.where(z > 0, z, 0.0)
        z = p.quantize_m(z)
        drop = np.zeros(z.shape, dtype=bool)
        if p.grazing_prob > 0:
            logit = (np.degrees(theta) - p.grazing_deg) / p.grazing_width_deg
            drop |= has & (rng.random(z.shape) < p.grazing_prob / (1.0 + np.exp(-logit)))
        clean_m = np.where(has, cur * p.scene_scale_m, 0.0)
        if p.shadow_prob > 0 and p.baseline_m > 0:
            shadow = _shadow(clean_m, float(k[0, 0]), float(k[0, 0]) * p.baseline_m)
            drop |= shadow & (rng.random(z.shape) < p.shadow_prob)
        if p.edge_prob > 0:
            jump = np.zeros(z.shape, dtype=bool)
            padded = np.pad(clean_m, 1, mode="edge")
            for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
                nb = padded[dv:dv + z.shape[0], du:du + z.shape[1]]
                jump |= has & (np.abs(nb - clean_m) > p.edge_jump_m)
            drop |= jump & (rng.random(z.shape) < p.edge_prob)
        if p.dropout > 0:
            drop |= has & (rng.random(z.shape) < p.dropout)
        z = np.where(drop, 0.0, z)
        outs.append((z / p.scene_scale_m).astype(np.float32))
        for name, m in (("object", obj), ("occluded", occluded), ("dropped", drop & has),
                        ("clutter", clutter)):
            masks[name].append(m)
    out = np.stack(outs)
    result_masks = {k: (np.stack(v)[0] if single else np.stack(v)) for k, v in masks.items()}
    out = out[0] if single else out
    return (out, result_masks) if return_masks else out
