"""Candidate objects from one metric depth frame: support planes out, the rest clustered.

    cands = find_candidates(depth_m, Intrinsics(fx, fy, cx, cy), "couch")
    [c.mask for c in cands if c.reason is None]      # one mask per candidate object

The steps, and why each is what it is:

1. **Back-projection** with the camera's intrinsics (pixels; pixel centres at integer
   coordinates, as ``evaluation.ground.estimate_size`` counts them). A frame without intrinsics
   gets ``default_intrinsics``: a Kinect v1's focal length (525 px at 640 px across, a 62.7°
   horizontal field of view) scaled to the frame's width, square pixels, the principal point at
   the centre, with a ``UserWarning`` (sizes in metres are then off by the ratio of the true
   focal length to that one).
2. **Support planes** (floor, table, wall): Open3D's RANSAC ``segment_plane``, seeded, on at
   most ``MAX_PLANE_POINTS`` points sampled from the frame, refitted by least squares. A plane
   is a support when it runs out of the frame and (nearly) every other point lies on the
   camera's side of it: a floor, a wall behind or a table top bounds the scene, while an
   object's face lies inside the frame or has the rest of the object beyond it
   (``_support_planes``). This needs no class: a table under cups and a floor under couches
   are found alike. Inliers lie within ``plane_tolerance`` of the plane (the sensor's noise
   grows with depth); what lies beyond a support goes with it.
3. **Clusters** of what remains: connected components on the depth image (``method=
   "components"``, the default), neighbouring pixels joined unless the depth jumps between them
   by more than a surface seen at up to ``MAX_INCIDENCE_TAN`` (76°) would, after links thinner
   than ``LINK_M`` are cut; or Open3D's ``cluster_dbscan`` on the 3-D points (``method=
   "dbscan"``, its radius three sample spacings at the median depth). Measured
   (``docs/studies/real-frames.md``, one thread's CPU time): the same masks on synthetic frames
   and the Kinect sofa (IoU 0.92 both), DBSCAN a little tighter on the KITTI cars (0.95-1.00
   against 0.90-0.95), components two to three times faster (124 against 228 ms on a 640 x 480
   frame, 77 against 251 ms on KITTI): the default is the one that meets the query's budget.
   Sparse depth (LiDAR) is clustered on blocks as large as its row and column spacing
   (``evaluation.ground._gaps``), so a LiDAR row's neighbours are the next row's.
4. **Fragments** of one object are joined (``_merge_fragments``): a self-occlusion (a couch's
   near arm or back hiding where it meets the seat or the other leg of an L-shaped couch)
   leaves a part seen past a nearer part's edge, split from it by a depth jump that no surface
   steps. A smaller cluster joins a larger one that is a candidate by size (scraps make no
   candidate) when the two together stay inside the class's range and either they touch (a
   3-D gap the components' own join would bridge across two pixels: ``MAX_INCIDENCE_TAN`` x
   2 px at their depth, at least ``MIN_JUMP_M``: pieces cut apart by removed floor noise or a
   thin link), or (a) they lie within ``MERGE_GAP_SHARE`` of the larger one's longest side of
   each other in 3-D, (b) joining them lengthens that side by ``MERGE_GROWTH`` at most and (c)
   the smaller lies beyond the larger where they are closest. A fragment lies within its
   object's span and behind the part hiding the rest; two couches side by side make one far
   longer, and a table before a sofa (the Kinect frame) is nearer than it. Measured on the demo
   couch run's 240 scene trials (layout seed 0): objects with a kept fragment 23 % -> 7 %,
   mean mask IoU 0.927 -> 0.968, no kept cluster holding two objects after (none in 80 trials
   before); 15 ms of CPU a 640 x 480 frame (of 145). The Kinect sofa's IoU 0.91 -> 0.90, the
   KITTI cars' unchanged (``docs/studies/real-frames.md``).
5. **Size**: each cluster's extents (metres, along its principal axes, 2nd to 98th
   percentile, largest first) are a partial view's, so the class's range (the schema's
   ``size_m``, or ``size_range``) is compared with the longest one; outside it the candidate is
   set aside with the reason. The candidate's image is divided by its longest side in its own
   axes (``own_size``: its footprint on the support beneath it and its height above it), as a
   training render is of an object of longest side 1.

Every frame is bounded: at most ``MAX_FRAME_PIXELS`` pixels are clustered (a larger frame is
strided, and its masks scaled back up to the frame's size), RANSAC sees a sample, clusters under
``MIN_POINTS`` pixels are noise, and at most ``max_candidates`` kept and ``max_candidates`` set
aside are returned, so a frame of 10,000 clusters costs what one of ten does.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from evaluation.ground import (KINECT_FX_640, MAX_DEPTH_M, MAX_IMAGES, MIN_POINTS, QueryError,
                               _gaps, check_image, check_options)

MAX_FRAME_PIXELS = 1 << 21     # 2.1 M pixels (1920 x 1080): larger frames are strided first
MAX_BLOCKS = 160_000           # nodes of the component graph (640 x 480 dense: 2 x 2 blocks)
MAX_SUPPORT_POINTS = 40_000    # points the support planes are judged on (a strided grid)
MAX_PLANE_POINTS = 3_000       # points RANSAC fits planes to
MAX_SIZE_POINTS = 5_000        # points a cluster's extents are measured on
MAX_DBSCAN_POINTS = 30_000     # points DBSCAN clusters (it is O(n * neighbours))
MAX_PLANES = 6                 # fits: floor, walls, a table top, and objects' faces tried
MAX_FACES = 2                  # object faces in a row end the search (the supports are larger)
PLANE_ITERATIONS = 300         # RANSAC draws per plane (a plane of 20 % of the points: 1 - 0.992^300)
PLANE_MIN_SHARE = 0.05         # a plane holding less of the remaining points is no support
FAR_SHARE = 0.10               # share of the other points a support plane may have beyond it
BORDER_SHARE = 0.05            # share of the frame's edge pixels a support plane holds at least
NEAR_TOL = 4.0                 # a support's noise: up to this many tolerances on the camera's side
MAX_INCIDENCE_TAN = 4.0        # tan 76°: steeper surfaces than this look like depth jumps
MIN_JUMP_M = 0.05              # depth steps under 5 cm never separate two objects
LINK_M = 0.05                  # a link thinner than this joins no two objects (a cable, a pipe)
MERGE_GAP_SHARE = 0.25         # fragments this close (times the host's longest side) may be one
MERGE_GROWTH = 0.15            # ... when joining them lengthens the host's longest side this little
MAX_MERGE_POINTS = 1_500       # points of each cluster its gap to another is measured on
UP_COS = math.cos(math.radians(45))   # a support within 45° of the camera's up is a floor or table
REST_SHARE = 0.1               # an object rests on a support when its lowest points are this close
REST_M = 0.1                   # ... (times its longest side, or this many metres, the larger)
METHODS = ("components", "dbscan")


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera, in pixels: focal lengths across and down, principal point."""
    fx: float
    fy: float
    cx: float
    cy: float


@dataclass
class Candidate:
    """One cluster of a frame: a candidate object, or one set aside and why."""
    mask: np.ndarray                     # bool (H, W), the frame's size
    box: tuple[int, int, int, int]       # row0, col0, row1, col1 (exclusive ends)
    size_m: tuple[float, float, float]   # extents in metres along its principal axes, largest first
    n_points: int                        # measured pixels in the mask
    reason: str | None = None            # why it was set aside (None = kept)
    scale_m: float | None = None         # its longest side in its own axes (``own_size``): what
                                         # its image is divided by (None: estimate_size's)


def default_intrinsics(shape: tuple[int, int]) -> Intrinsics:
    """A Kinect v1's camera scaled to a frame of ``shape`` (H, W): fx = fy = 525 px x W / 640,
    the principal point at the centre, as ``evaluation.ground.estimate_size`` assumes too."""
    h, w = shape
    f = KINECT_FX_640 * w / 640.0
    return Intrinsics(f, f, (w - 1) / 2, (h - 1) / 2)


def plane_tolerance(z_m):
    """Distance (metres) within which a point at depth ``z_m`` (a number or an array) lies on a
    plane: 2 cm, or 1 % of the depth beyond 2 m (a Kinect's noise is ~1.5 cm at 3 m and grows
    with depth; a LiDAR's is 2 cm, but a road is not flat to 2 cm over 30 m)."""
    return np.maximum(0.02, 0.01 * np.asarray(z_m))


def _refit(inliers: np.ndarray, model) -> tuple[np.ndarray, float]:
    """The plane through RANSAC's inliers by least squares (unit normal, offset): RANSAC's
    three-point plane tilts enough to miss the far floor by more than the tolerance."""
    centre = inliers.mean(axis=0)
    c = inliers - centre
    _, vecs = np.linalg.eigh(c.T @ c)
    normal = vecs[:, 0]
    if not np.all(np.isfinite(normal)):
        a, b, cc, d = model
        n = np.array([a, b, cc])
        return n / np.linalg.norm(n), float(d) / float(np.linalg.norm(n))
    return normal, -float(normal @ centre)


def class_size_range(class_name: str, size_range: tuple[float, float] | None = None
                     ) -> tuple[float, float]:
    """The longest visible side's range in metres: ``size_range`` checked, or the schema's."""
    from dataset.core.schema import get_class
    if size_range is not None:
        try:
            lo, hi = (float(v) for v in size_range)
        except (TypeError, ValueError):
            raise QueryError(f"--size-range: expected two numbers MIN MAX (metres), got "
                             f"{size_range!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise QueryError(f"--size-range: expected 0 < MIN < MAX metres, finite, got "
                             f"{lo:g} {hi:g}")
        return lo, hi
    try:
        spec = get_class(class_name)
    except KeyError as exc:
        raise QueryError(str(exc).strip("'\"")) from None
    if spec.size_m is None:
        raise QueryError(f"class {class_name!r} states no size_m in dataset/core/attributes.json;"
                         f" pass --size-range MIN MAX (metres)")
    return spec.size_m


def find_candidates(depth_m: np.ndarray, intrinsics: Intrinsics | None, class_name: str, *,
                    size_range: tuple[float, float] | None = None,
                    max_candidates: int = MAX_IMAGES, seed: int = 0,
                    method: str = "components") -> list[Candidate]:
    """The candidate objects of class ``class_name`` in a metric depth frame (metres, 0, NaN
    or inf = no reading): the kept ones first (largest first), then those set aside, each
    with its reason; at most ``max_candidates`` of each.

    ``intrinsics`` None: ``default_intrinsics`` with a warning. ``size_range`` (metres,
    longest visible side) overrides the schema's ``size_m``. ``seed`` seeds RANSAC and any
    sampling, so a frame always gives the same candidates. QueryError, saying why, for a frame
    that is not a 2-D array of real numbers up to ``MAX_SIDE`` a side, has no reading, is in
    other units than metres, or has nothing off its support planes.
    """
    depth = check_image(depth_m, "scene frame")
    if method not in METHODS:
        raise QueryError(f"method must be one of {METHODS}, got {method!r}")
    if not isinstance(max_candidates, int) or not 1 <= max_candidates <= 4 * MAX_IMAGES:
        raise QueryError(f"max_candidates must be an integer from 1 to {4 * MAX_IMAGES}, got "
                         f"{max_candidates!r}")
    lo, hi = class_size_range(class_name, size_range)
    full_shape = depth.shape
    if intrinsics is None:
        intrinsics = default_intrinsics(full_shape)
        warnings.warn(f"scene frame: no intrinsics given; assuming a Kinect's field of view "
                      f"(fx = fy = {intrinsics.fx:.0f} px, principal point at the centre): "
                      f"sizes in metres scale with the true focal length", stacklevel=2)
    check_options(fx=intrinsics.fx, fy=intrinsics.fy, cx=intrinsics.cx, cy=intrinsics.cy)
    # Stride a frame larger than MAX_FRAME_PIXELS (nearest pixel; the intrinsics scale alike).
    s0 = max(1, math.ceil(math.sqrt(depth.size / MAX_FRAME_PIXELS)))
    z = np.asarray(depth[::s0, ::s0], dtype=np.float32)
    cam = Intrinsics(intrinsics.fx / s0, intrinsics.fy / s0, intrinsics.cx / s0, intrinsics.cy / s0)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z > 0)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise QueryError("scene frame: no pixel has a depth > 0 (an empty, all-zero or all-NaN "
                         "frame)")
    far = float(z[valid].max())
    if far > MAX_DEPTH_M:
        raise QueryError(f"scene frame: depth reaches {far:.4g}; expected metres (at most "
                         f"{MAX_DEPTH_M:g}): a frame in millimetres is a 16-bit PNG")
    rng = np.random.default_rng(seed)
    on, planes = _supports(z, valid, cam, seed, rng)
    off = valid & ~on
    if int(off.sum()) < MIN_POINTS:
        raise QueryError(f"scene frame: nothing stands off its support planes (floor, table, "
                         f"wall): {int(off.sum())} of {n_valid} measured pixels remain, at least "
                         f"{MIN_POINTS} needed for an object")
    if method == "components":
        labels = _components(z, off, cam)
    else:
        labels = _dbscan(z, off, cam, rng)
    labels = _merge_fragments(z, labels, cam, (lo, hi), 4 * max_candidates, rng)
    return _candidates(z, labels, cam, s0, depth, (lo, hi), class_name, max_candidates, rng,
                       planes=planes)


def support_planes(depth_m: np.ndarray, intrinsics: Intrinsics | None = None, seed: int = 0
                   ) -> np.ndarray:
    """The frame's pixels (bool, its size) that ``find_candidates`` puts on support planes and
    their noise; for frames within ``MAX_FRAME_PIXELS`` (a study's measure, not a query's)."""
    depth = np.asarray(check_image(depth_m, "scene frame"), dtype=np.float32)
    intr = intrinsics or default_intrinsics(depth.shape)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    return _supports(depth, valid, intr, seed, np.random.default_rng(seed))[0]


def _points(z: np.ndarray, rows: np.ndarray, cols: np.ndarray, cam: Intrinsics) -> np.ndarray:
    """(n, 3) camera-frame points (x right, y down, z forward, metres) of the given pixels."""
    d = z[rows, cols].astype(np.float64)
    return np.stack([(cols - cam.cx) * d / cam.fx, (rows - cam.cy) * d / cam.fy, d], axis=1)


def _extents(pts: np.ndarray) -> tuple[float, float, float]:
    """Extents along the points' principal axes (2nd to 98th percentile), largest first: a
    yawed couch measures its length, not the box around it in camera axes."""
    if len(pts) < 3:
        return (0.0, 0.0, 0.0)
    c = pts - pts.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    proj = c @ vecs
    lo, hi = np.percentile(proj, 2, axis=0), np.percentile(proj, 98, axis=0)
    return tuple(sorted((float(v) for v in hi - lo), reverse=True))


def own_size(pts: np.ndarray, planes, fallback: float) -> float:
    """The object's longest side in its own axes (metres), as far as the frame shows it: what
    its image is divided by, since a training render is of an object whose longest side is 1.

    An object stands on a floor or a table: the support beneath it (a plane within 45° of the
    camera's up, ``UP_COS``, with the object's lowest points on or just above it) gives its
    vertical, so its own axes are that and the principal axes of its footprint on the plane,
    whatever its yaw. The side is the largest of the footprint's extents and its height, from
    the plane when it rests on it (the support's noise removal shaves its lowest centimetres)
    or its own lowest point otherwise (1st to 99th percentile throughout). A box in camera
    axes (``estimate_size``) measures a yawed couch's diagonal and only the depth its front
    shows, and changes with the view: on 90 objects of the demo's synthetic couch scenes it read
    0.91 of the true side (10th-90th percentile 0.79-1.09), this 0.96 (0.89-1.08). With no such
    support (a camera on its side, a frame with no floor or table) it is ``fallback``."""
    if len(pts) < 3:
        return float(fallback)
    best = None
    for normal, offset in planes:
        sign = 1.0 if offset >= 0 else -1.0          # toward the camera, which is at height |offset|
        up, off = normal * sign, offset * sign
        if -up[1] < UP_COS:                          # image rows run down: the camera's up is -y
            continue
        h = pts @ up + off
        low = float(np.percentile(h, 2))
        if low < -3 * float(plane_tolerance(float(np.median(pts[:, 2])))):
            continue                                 # the object crosses it: not beneath it
        if best is None or low < best[0]:
            best = (low, up, h)
    if best is None:
        return float(fallback)
    low, up, h = best
    a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    foot = pts @ np.stack([a, np.cross(up, a)], axis=1)
    foot -= foot.mean(axis=0)
    _, vecs = np.linalg.eigh(foot.T @ foot)
    proj = foot @ vecs
    sides = np.percentile(proj, 99, axis=0) - np.percentile(proj, 1, axis=0)
    top = float(np.percentile(h, 99))
    rests = low <= max(REST_M, REST_SHARE * float(sides.max()))
    height = top if rests else top - float(np.percentile(h, 1))
    return float(max(sides.max(), height))


def _support_planes(z: np.ndarray, valid: np.ndarray, cam: Intrinsics, seed: int,
                    rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[np.ndarray, float]]]:
    """(mask, planes): the pixels on or beyond support planes, and the planes (unit normal,
    offset): RANSAC planes that run out of the frame with (nearly) everything measured on the
    camera's side of them.

    A floor, a wall behind the objects or a table top under them bounds the scene: the camera
    and every object lie on one side, and it continues past the frame's edge (it is larger
    than the view). An object's face fails one test or the other: the rest of the object (a
    couch's front below its seat, the floor below that) lies beyond it, or it lies inside the
    frame. So a plane is a support when at most ``FAR_SHARE`` of the points off it lie beyond
    it (by more than three tolerances: the sensor's noise tail) and it holds at least
    ``BORDER_SHARE`` of the measured pixels along the frame's edge. Its noise goes with it:
    points off it (beyond, or up to ``NEAR_TOL`` tolerances on the camera's side) whose
    neighbourhood in the image is mostly the plane's own pixels (a Kinect's speckled floor).
    Not every point beyond it: a road is not one plane, and the far street lies below the near
    road's. A plane that is no support is left in, and out of the next fits; at most
    ``MAX_PLANES`` fits."""
    import open3d as o3d
    rows, cols = np.nonzero(valid)
    pts = _points(z, rows, cols, cam)
    tol = float(plane_tolerance(float(np.median(pts[:, 2]))))   # RANSAC's, at the median depth
    tol_each = plane_tolerance(pts[:, 2])
    h, w = z.shape
    band = max(2, int(0.03 * min(h, w)))
    edge = (rows < band) | (rows >= h - band) | (cols < band) | (cols >= w - band)
    n_edge = max(int(edge.sum()), 1)
    gv, gh = _gaps(valid)
    window = max(3 * max(gv, gh), int(0.02 * min(h, w))) | 1
    on = np.zeros(len(pts), bool)        # on or beyond a support plane
    tried = np.zeros(len(pts), bool)     # on a plane found to be an object's face
    o3d.utility.random.seed(seed)
    faces = 0                            # object faces found in a row
    supports: list[tuple[np.ndarray, float]] = []
    for fit in range(MAX_PLANES):
        if faces >= MAX_FACES:
            break
        left = np.flatnonzero(~on & ~tried)
        if len(left) < 3 * MIN_POINTS:
            break
        pick = left if len(left) <= MAX_PLANE_POINTS else rng.choice(left, MAX_PLANE_POINTS,
                                                                    replace=False)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[pick]))
        o3d.utility.random.seed(seed + fit)   # before every fit: Open3D's state outlives calls
        model, inliers = cloud.segment_plane(tol, 3, PLANE_ITERATIONS)
        if len(inliers) < PLANE_MIN_SHARE * len(pick):
            break
        normal, offset = _refit(pts[pick][np.asarray(inliers)], model)
        rest = np.flatnonzero(~on)
        height = (pts[rest] @ normal + offset) * (1.0 if offset >= 0 else -1.0)  # > 0: camera's side
        member = np.abs(height) <= tol_each[rest]
        if edge[rest[member]].sum() < BORDER_SHARE * n_edge:
            tried[rest[member]] = True     # inside the frame: an object's face
            faces += 1
            continue
        # Its noise: points off it (beyond, or up to NEAR_TOL tolerances on the camera's
        # side) amid its own pixels in the image; the rest beyond it counts against it.
        amid = _share_around(valid.shape, rows, cols, rest[member], valid, window)
        noise = ~member & (height <= NEAR_TOL * tol_each[rest]) & (amid[rows[rest], cols[rest]] > 0.5)
        beyond = (height < -3 * tol_each[rest]) & ~noise
        if beyond.sum() <= FAR_SHARE * max(int((~member & ~noise).sum()), 1):
            on[rest[member | noise]] = True
            supports.append((normal, offset))
            faces = 0
        else:
            tried[rest[member]] = True     # the rest of an object lies beyond: its face
            faces += 1
    out = np.zeros_like(valid)
    out[rows[on], cols[on]] = True
    return out, supports


def _supports(z: np.ndarray, valid: np.ndarray, cam: Intrinsics, seed: int,
              rng: np.random.Generator) -> tuple[np.ndarray, list[tuple[np.ndarray, float]]]:
    """(mask, planes): ``_support_planes`` found on a grid strided to ``MAX_SUPPORT_POINTS``
    (the planes are the same planes in metres), then applied to every pixel: on a support plane
    (within its tolerance), or near one (up to ``NEAR_TOL`` tolerances on the camera's side, or
    beyond it) where the strided pixel standing for it was found to be the plane's; the planes
    as (unit normal, offset) in camera coordinates."""
    sp = max(1, math.ceil(math.sqrt(int(valid.sum()) / MAX_SUPPORT_POINTS)))
    if sp == 1:
        return _support_planes(z, valid, cam, seed, rng)
    small_cam = Intrinsics(cam.fx / sp, cam.fy / sp, cam.cx / sp, cam.cy / sp)
    small, planes = _support_planes(np.ascontiguousarray(z[::sp, ::sp]),
                                    np.ascontiguousarray(valid[::sp, ::sp]), small_cam, seed, rng)
    rows, cols = np.nonzero(valid)
    pts = _points(z, rows, cols, cam)
    tol = plane_tolerance(pts[:, 2])
    stand_in = small[rows // sp, cols // sp]
    on = np.zeros(len(pts), bool)
    for normal, offset in planes:
        height = (pts @ normal + offset) * (1.0 if offset >= 0 else -1.0)
        on |= (np.abs(height) <= tol) | (stand_in & (height <= NEAR_TOL * tol))
    out = np.zeros_like(valid)
    out[rows[on], cols[on]] = True
    return out, planes


def _share_around(shape: tuple[int, int], rows: np.ndarray, cols: np.ndarray, which: np.ndarray,
                  valid: np.ndarray, window: int) -> np.ndarray:
    """Per pixel, the share of the measured pixels in the ``window`` x ``window`` square
    around it that are among ``which`` (indices into ``rows``/``cols``)."""
    from scipy import ndimage
    sel = np.zeros(shape, np.float32)
    sel[rows[which], cols[which]] = 1.0
    near = ndimage.uniform_filter(sel, window, mode="constant")
    meas = ndimage.uniform_filter(valid.astype(np.float32), window, mode="constant")
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(meas > 0, near / meas, 0.0)


def _components(z: np.ndarray, off: np.ndarray, cam: Intrinsics) -> np.ndarray:
    """Labels (0 = none) of connected components on the depth image, on blocks as large as
    the depth's row and column spacing (1 for dense depth) and within ``MAX_BLOCKS``."""
    from scipy import ndimage
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    h, w = z.shape
    gv, gh = _gaps(off)
    cap = max(1, math.ceil(math.sqrt(int(off.sum()) / MAX_BLOCKS)))
    bv, bh = max(cap, min(gv, 48)), max(cap, min(gh, 48))
    H, W = -(-h // bv), -(-w // bh)
    zz = np.full((H * bv, W * bh), np.inf, np.float32)
    zz[:h, :w] = np.where(off, z, np.inf)
    zb = zz.reshape(H, bv, W, bh).min(axis=(1, 3))        # the nearest reading of each block
    measured = np.isfinite(zb)
    f_min = min(cam.fx, cam.fy)
    # Links thinner than LINK_M (a cable or pipe down a wall, a strip of noise) join no two
    # objects: the blocks are eroded by half that before they are joined, then grown back.
    r_cut = int(LINK_M * f_min / (float(np.median(zb[measured])) * max(bv, bh)) / 2) \
        if measured.any() else 0
    ok = measured if r_cut < 1 else ndimage.minimum_filter(   # a square erosion, separable
        measured.view(np.uint8), 2 * r_cut + 1, mode="constant", cval=1).astype(bool)
    idx = np.arange(H * W).reshape(H, W)
    src, dst = [], []
    for (dr, dc), step_px, f in (((0, 1), bh, cam.fx), ((1, 0), bv, cam.fy),
                                 ((1, 1), max(bv, bh), min(cam.fx, cam.fy)),
                                 ((1, -1), max(bv, bh), min(cam.fx, cam.fy))):
        a = (slice(0, H - dr), slice(max(0, -dc), W - max(0, dc)))
        b = (slice(dr, H), slice(max(0, dc), W + min(0, dc)))
        za, zb2 = zb[a], zb[b]
        near = np.minimum(za, zb2)
        with np.errstate(invalid="ignore"):
            join = ok[a] & ok[b] & (np.abs(za - zb2) <= np.maximum(
                MIN_JUMP_M, MAX_INCIDENCE_TAN * near * step_px / f))
        src.append(idx[a][join])
        dst.append(idx[b][join])
    src, dst = np.concatenate(src), np.concatenate(dst)
    graph = coo_matrix((np.ones(len(src), np.int8), (src, dst)), shape=(H * W, H * W))
    _, lab = connected_components(graph, directed=False)
    lab = np.where(ok.ravel(), lab + 1, 0).reshape(H, W)
    if r_cut >= 1 and ok.any():   # grow back: each eroded block takes its nearest core's label
        dist, (ri, ci) = ndimage.distance_transform_edt(~ok, return_indices=True)
        zc = zb[ri, ci]
        with np.errstate(invalid="ignore"):
            near = measured & ~ok & (dist <= r_cut + 1) & (np.abs(zb - zc) <= np.maximum(
                MIN_JUMP_M, MAX_INCIDENCE_TAN * zc * (r_cut + 1) * max(bv, bh) / f_min))
        lab = np.where(near, lab[ri, ci], lab)
    # Back to pixels: each measured pixel takes its block's label when it is near the block's
    # depth (a block straddling an occlusion edge belongs to the nearer object).
    r, c = np.nonzero(off)
    zr = zb[r // bv, c // bh]
    keep = np.abs(z[r, c] - zr) <= np.maximum(MIN_JUMP_M, MAX_INCIDENCE_TAN * zr * max(bv, bh)
                                              / min(cam.fx, cam.fy))
    out = np.zeros((h, w), np.int64)
    out[r[keep], c[keep]] = lab[r[keep] // bv, c[keep] // bh]
    return out


def _dbscan(z: np.ndarray, off: np.ndarray, cam: Intrinsics, rng: np.random.Generator
            ) -> np.ndarray:
    """Labels (0 = none) from Open3D's DBSCAN on a sample of the 3-D points, its radius three
    sample spacings at the median depth (at least ``MIN_JUMP_M``); every other point takes its
    nearest sampled point's label within that radius."""
    import open3d as o3d
    from scipy.spatial import cKDTree
    r, c = np.nonzero(off)
    pts = _points(z, r, c, cam)
    n = len(pts)
    pick = np.arange(n) if n <= MAX_DBSCAN_POINTS else np.sort(rng.choice(n, MAX_DBSCAN_POINTS,
                                                                          replace=False))
    gv, gh = _gaps(off)
    spacing_px = max(gv, gh, math.sqrt(n / len(pick)))
    eps = max(MIN_JUMP_M, 3 * float(np.median(pts[:, 2])) * spacing_px / min(cam.fx, cam.fy))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[pick]))
    lab = np.asarray(cloud.cluster_dbscan(eps, 4), dtype=np.int64) + 1   # 0 = noise
    full = np.zeros(n, np.int64)
    full[pick] = lab
    if len(pick) < n:
        rest = np.setdiff1d(np.arange(n), pick, assume_unique=True)
        dist, near = cKDTree(pts[pick]).query(pts[rest], distance_upper_bound=eps)
        hit = np.isfinite(dist)
        full[rest[hit]] = lab[near[hit]]
    out = np.zeros(z.shape, np.int64)
    out[r, c] = full
    return out


def _merge_fragments(z: np.ndarray, labels: np.ndarray, cam: Intrinsics,
                     size: tuple[float, float], max_clusters: int, rng: np.random.Generator,
                     min_px: int = 3) -> np.ndarray:
    """``labels`` with each fragment of an object relabelled as its host (the module's step 4).

    The ``max_clusters`` largest clusters (of at least ``MIN_POINTS`` pixels and ``min_px``
    rows and columns, as ``_candidates`` counts them) are visited largest first; each joins
    the nearest group before it (a group: a host and the fragments it took) whose host's
    longest side is inside ``size`` and whose longest side with it stays inside ``size``, when
    it touches the group (the module's step 4) or lies within ``MERGE_GAP_SHARE`` x the host's
    longest side of it in 3-D, beyond it where they are closest, lengthening the group to
    (1 + ``MERGE_GROWTH``) x the host's own side at most; otherwise it is a group of its own.
    Gaps are measured on at most ``MAX_MERGE_POINTS`` points a cluster, so a frame of many
    clusters stays bounded."""
    from scipy.spatial import cKDTree
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    big = np.flatnonzero(counts >= MIN_POINTS)
    big = big[_thick(labels, big, min_px)]
    order = [int(k) for k in big[np.argsort(-counts[big], kind="stable")]][:max_clusters]
    if len(order) < 2:
        return labels
    flat = labels.ravel()
    where = np.flatnonzero(np.isin(flat, order))
    where = where[np.argsort(flat[where], kind="stable")]
    srt = flat[where]
    h, w = z.shape
    f_min = min(cam.fx, cam.fy)
    lo, hi = size
    groups: list[dict] = []      # host label, points, trees, box, the host's longest side
    into: dict[int, int] = {}
    for k in order:
        pix = where[np.searchsorted(srt, k):np.searchsorted(srt, k, side="right")]
        if len(pix) > MAX_SIZE_POINTS:
            pix = rng.choice(pix, MAX_SIZE_POINTS, replace=False)
        pts = _points(z, pix // w, pix % w, cam)
        few = pts if len(pts) <= MAX_MERGE_POINTS else pts[rng.choice(len(pts), MAX_MERGE_POINTS,
                                                                    replace=False)]
        z_mid = float(np.median(pts[:, 2]))
        # touching: closer than the components' own join allows across two pixels
        touch = max(MIN_JUMP_M, 2 * MAX_INCIDENCE_TAN * z_mid / f_min)
        best, best_gap = None, math.inf
        for g in groups:
            if not lo <= g["side"] <= hi:   # fragments join a candidate; scraps make none
                continue
            reach = max(MERGE_GAP_SHARE * g["side"], touch)
            if np.any(few.min(axis=0) - g["box"][1] > reach) or \
                    np.any(g["box"][0] - few.max(axis=0) > reach):
                continue
            gap, behind = _gap_behind(few, g["trees"], reach)
            if gap < best_gap and (gap <= touch or (behind and gap <= reach)):
                joined = _extents(np.vstack([g["points"], pts]))[0]
                if lo <= joined <= hi and (gap <= touch
                                           or joined <= (1 + MERGE_GROWTH) * g["side"]):
                    best, best_gap = g, gap
        if best is None:
            groups.append({"host": k, "points": pts, "trees": [cKDTree(few)],
                           "box": (few.min(axis=0), few.max(axis=0)),
                           "side": _extents(pts)[0]})
            continue
        into[k] = best["host"]
        best["points"] = np.vstack([best["points"], pts])
        if len(best["points"]) > MAX_SIZE_POINTS:
            best["points"] = best["points"][rng.choice(len(best["points"]), MAX_SIZE_POINTS,
                                                       replace=False)]
        best["trees"].append(cKDTree(few))
        best["box"] = (np.minimum(best["box"][0], few.min(axis=0)),
                       np.maximum(best["box"][1], few.max(axis=0)))
    if not into:
        return labels
    lut = np.arange(int(labels.max()) + 1)
    for k, host in into.items():
        lut[k] = host
    return lut[labels]


def _gap_behind(few: np.ndarray, trees: list, reach: float) -> tuple[float, bool]:
    """(gap, behind): the 3-D gap (metres) from the points ``few`` to the nearest of the
    group's points (``trees``: cKDTrees of its clusters' points; inf beyond ``reach``), and
    whether ``few`` lies beyond the group where they are closest (its points deeper than the
    group's nearest ones: a part seen past a nearer part of the same object, as a self-occlusion
    leaves it; an object in front of another, a table before a sofa, lies nearer instead)."""
    dist = np.full(len(few), np.inf)
    dz = np.zeros(len(few))
    for t in trees:
        d, i = t.query(few, distance_upper_bound=reach)
        hit = d < dist
        dist[hit] = d[hit]
        dz[hit] = few[hit, 2] - t.data[i[hit], 2]
    gap = float(dist.min())
    if not math.isfinite(gap):
        return gap, False
    close = dist <= gap + max(MIN_JUMP_M, 0.25 * (reach - gap))
    return gap, bool(np.median(dz[close]) > 0)


def _thick(labels: np.ndarray, ks: np.ndarray, min_px: int) -> np.ndarray:
    """Which labels ``ks`` span at least ``min_px`` rows and columns: a thinner cluster is a
    surface seen edge-on (a box's top from just above it breaks into one-row strips, each
    farther than the last by more than a surface can step), not an object."""
    if len(ks) == 0:
        return np.zeros(0, bool)
    rows, cols = np.nonzero(labels)
    lab = labels[rows, cols]
    n = int(labels.max()) + 1
    out = []
    for coord in (rows, cols):
        lo = np.full(n, np.iinfo(np.int64).max)
        hi = np.full(n, -1)
        np.minimum.at(lo, lab, coord)
        np.maximum.at(hi, lab, coord)
        out.append(hi[ks] - lo[ks] + 1 >= min_px)
    return out[0] & out[1]


def _candidates(z: np.ndarray, labels: np.ndarray, cam: Intrinsics, s0: int,
                depth: np.ndarray, size: tuple[float, float], class_name: str,
                max_candidates: int, rng: np.random.Generator, min_px: int = 3,
                planes: list[tuple[np.ndarray, float]] = ()) -> list[Candidate]:
    """Candidates of the labelled clusters of at least ``MIN_POINTS`` pixels and ``min_px``
    rows and columns, largest first, sized and checked against ``size``; their masks at the
    frame's full size."""
    counts = np.bincount(labels.ravel())
    counts[0] = 0
    big = np.flatnonzero(counts >= MIN_POINTS)
    big = big[_thick(labels, big, min_px)]
    order = [int(k) for k in big[np.argsort(-counts[big], kind="stable")]]
    if not order:
        raise QueryError(f"scene frame: no cluster of at least {MIN_POINTS} pixels and "
                         f"{min_px} rows and columns off the support planes (the rest is "
                         f"scattered readings or surfaces seen edge-on)")
    lo, hi = size
    kept, aside = [], []
    full_shape = depth.shape
    cache: list[np.ndarray] = []

    def measured() -> np.ndarray:
        if not cache:
            with np.errstate(invalid="ignore"):
                cache.append(np.isfinite(depth) & (depth > 0))
        return cache[0]

    # The pixels of every cluster considered, found in one sort (not one scan per label).
    considered = order[:4 * max_candidates]
    flat = labels.ravel()
    where = np.flatnonzero(np.isin(flat, considered))
    where = where[np.argsort(flat[where], kind="stable")]
    srt = flat[where]
    by_label = {k: where[np.searchsorted(srt, k):np.searchsorted(srt, k, side="right")]
                for k in considered}
    h, w = z.shape
    for k in considered:
        if len(kept) >= max_candidates and len(aside) >= max_candidates:
            break
        pix = by_label[k]
        r, c = pix // w, pix % w
        sample = pix if len(pix) <= MAX_SIZE_POINTS else rng.choice(pix, MAX_SIZE_POINTS,
                                                                    replace=False)
        pts = _points(z, sample // w, sample % w, cam)
        ext = _extents(pts)
        reason = None
        if not lo <= ext[0] <= hi:
            reason = (f"longest side {ext[0]:.2f} m, outside a {class_name}'s {lo:g}-{hi:g} m "
                      f"(size_m; --size-range overrides)")
        elif len(kept) >= max_candidates:
            reason = f"beyond the {max_candidates} largest candidates"
        if reason is not None and len(aside) >= max_candidates:
            continue
        mask = _full_mask(r, c, s0, full_shape, measured)
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        box = (int(rows[0]), int(cols[0]), int(rows[-1]) + 1, int(cols[-1]) + 1)
        cand = Candidate(mask, box, ext, int(len(pix)) * s0 * s0, reason,
                         own_size(pts, planes, ext[0]))
        (kept if reason is None else aside).append(cand)
    return kept + aside


def _full_mask(r: np.ndarray, c: np.ndarray, s0: int, full_shape: tuple[int, int],
               measured) -> np.ndarray:
    """The cluster's pixels at the frame's size: each strided pixel covers s0 x s0, those of
    them with a reading (``measured``, a callable giving the frame's valid mask, once)."""
    mask = np.zeros(full_shape, bool)
    if s0 == 1:
        mask[r, c] = True
        return mask
    small = np.zeros((-(-full_shape[0] // s0), -(-full_shape[1] // s0)), bool)
    small[r, c] = True
    big = np.repeat(np.repeat(small, s0, axis=0), s0, axis=1)
    return big[:full_shape[0], :full_shape[1]] & measured()
