"""Candidates from one depth frame (issue 36.1): support planes out, clusters sized against the
class, hostile frames refused in bounded time, and the two shared real frames measured."""
from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import SHARED, require_shared
from dataset.core.schema import get_class
from evaluation.ground import QueryError
from evaluation.scenes import synthetic
from evaluation.scenes.segment import Intrinsics, find_candidates

CAM = synthetic.camera((240, 320))
COUCH = synthetic.Box(-0.7, 3.0, (1.9, 0.85, 0.9), 0.3)
ARMCHAIR = synthetic.Box(0.9, 3.6, (0.9, 0.8, 0.85), -0.5)
CUP = synthetic.Box(0.5, 2.2, (0.09, 0.1, 0.09))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _frame(boxes, **kw):
    return synthetic.frame(boxes, (240, 320), CAM, **kw)


def test_the_floor_is_removed_and_each_object_is_one_candidate():
    depth, labels = _frame([COUCH, ARMCHAIR])
    cands = find_candidates(depth, CAM, "couch")
    kept = [c for c in cands if c.reason is None]
    assert len(kept) == 2
    for k in (1, 2):
        best = max(_iou(c.mask, labels == k) for c in kept)
        assert best >= 0.85, (k, best)
    floor = (labels == 0) & (depth > 0)
    for c in kept:   # no kept mask holds more than a sliver of the floor
        assert (c.mask & floor).sum() < 0.05 * c.mask.sum()
        assert c.mask.shape == depth.shape and c.mask.dtype == bool
        r0, c0, r1, c1 = c.box
        assert c.mask[r0:r1, c0:c1].sum() == c.mask.sum() == c.n_points
        assert c.size_m == tuple(sorted(c.size_m, reverse=True))


def test_size_filter_keeps_a_couch_and_sets_a_cup_aside():
    depth, labels = _frame([COUCH, CUP])
    cands = find_candidates(depth, CAM, "couch")
    couch = max(cands, key=lambda c: _iou(c.mask, labels == 1))
    cup = max(cands, key=lambda c: _iou(c.mask, labels == 2))
    assert couch.reason is None and 1.4 < couch.size_m[0] < 2.2
    assert cup.reason is not None and "outside a couch's 0.6-4.5 m" in cup.reason
    assert cup.size_m[0] < 0.2
    # --size-range: a cup's range keeps the cup and sets the couch aside
    cands = find_candidates(depth, CAM, "couch", size_range=(0.05, 0.3))
    kept = [c for c in cands if c.reason is None]
    assert len(kept) == 1 and _iou(kept[0].mask, labels == 2) > 0.6


@pytest.mark.parametrize("yaw", [0.0, 0.4, 0.8, 1.2])
def test_a_candidate_is_sized_by_its_own_axes_whatever_its_yaw(yaw):
    """Known answer: a 2.0 x 0.8 x 0.9 m couch-sized box on the floor, turned 0-69°, seen from
    1.4 m up looking down 30°: ``scale_m`` (footprint on the floor plane and height above it)
    reads its 2.0 m within 5 % at every yaw (1.96-2.06), where the box in camera axes
    (``estimate_size``) reads 1.64 m at 69°, its foreshortened front; with no floor in view
    it falls back to the principal-axes extent."""
    from evaluation.ground import estimate_size
    box = synthetic.Box(0.0, 3.4, (2.0, 0.8, 0.9), yaw)
    depth, labels = _frame([box], height=1.4, pitch_deg=30.0)
    kept = [c for c in find_candidates(depth, CAM, "couch") if c.reason is None]
    assert len(kept) == 1 and _iou(kept[0].mask, labels == 1) > 0.9
    c = kept[0]
    assert c.scale_m == pytest.approx(2.0, rel=0.05), (yaw, c.scale_m)
    camera_box = estimate_size(np.where(c.mask, depth, 0), CAM.fx, CAM.fy, CAM.cx, CAM.cy)
    if yaw >= 1.0:   # turned away: the camera-axes box reads its foreshortened front
        assert camera_box < 0.9 * 2.0, camera_box
    no_floor, lab = _frame([box], height=1.4, pitch_deg=30.0, floor=False)
    lone = find_candidates(no_floor, CAM, "couch")[0]
    assert lone.scale_m == pytest.approx(lone.size_m[0])


def test_own_size_uses_the_support_beneath_not_a_wall():
    """The plane an object stands on, not any plane: a floor (normal up) under the points
    and a wall (normal toward the camera) behind them; the wall is never its vertical."""
    from evaluation.scenes.segment import own_size
    rng = np.random.default_rng(0)
    # camera coordinates: x right, y down, z ahead; the floor is y = 1.0 (1 m below the camera)
    pts = np.column_stack([rng.uniform(-1.0, 1.0, 4000), rng.uniform(0.2, 1.0, 4000),
                           rng.uniform(3.0, 3.5, 4000)])          # 2.0 wide, 0.8 tall, 0.5 deep
    floor = (np.array([0.0, -1.0, 0.0]), 1.0)                     # -y + 1 = 0: y = 1, camera above
    wall = (np.array([0.0, 0.0, -1.0]), 4.0)                      # z = 4 behind the object
    assert own_size(pts, [wall, floor], 9.9) == pytest.approx(2.0, rel=0.03)
    assert own_size(pts, [wall], 9.9) == 9.9                      # no floor: the fallback
    table = (np.array([0.0, -1.0, 0.0]), 0.6)                     # y = 0.6: crosses the object
    assert own_size(pts, [table], 9.9) == 9.9
    lifted = pts - [0.0, 0.5, 0.0]                                # 0.5 m above the floor
    assert own_size(lifted, [floor], 9.9) == pytest.approx(2.0, rel=0.03)


def test_the_schema_states_each_class_size_range():
    for name in ("couch", "car", "airplane"):
        lo, hi = get_class(name).size_m
        assert 0 < lo < hi
    depth, _ = _frame([COUCH])
    with pytest.raises(QueryError, match="--size-range"):
        find_candidates(depth, CAM, "couch", size_range=(2.0, 1.0))


def test_a_frame_without_intrinsics_warns_and_uses_a_kinect_field_of_view():
    depth, labels = _frame([COUCH])
    with pytest.warns(UserWarning, match="no intrinsics"):
        cands = find_candidates(depth, None, "couch")
    assert any(c.reason is None and _iou(c.mask, labels == 1) > 0.85 for c in cands)


def _many_clusters() -> np.ndarray:
    """10,000 separate 8 x 8 patches at random depths (1,000 x 1,000 pixels)."""
    rng = np.random.default_rng(0)
    z = np.zeros((1000, 1000), np.float32)
    depths = rng.uniform(1.0, 5.0, (100, 100)).astype(np.float32)
    for dr in range(8):
        for dc in range(8):
            z[dr::10, dc::10] = depths
    return z


HOSTILE = {
    "empty": (np.zeros((0, 5), np.float32), "1 to 4096 pixels a side"),
    "all zero": (np.zeros((240, 320), np.float32), "no pixel has a depth"),
    "all NaN": (np.full((240, 320), np.nan, np.float32), "no pixel has a depth"),
    "all inf": (np.full((240, 320), np.inf, np.float32), "no pixel has a depth"),
    "millimetres": (_frame([COUCH])[0] * 1000, "expected metres"),
    "complex": (np.ones((20, 20), np.complex64), "expected real numbers"),
    "3-D": (np.ones((4, 20, 20), np.float32), "2-D array"),
    "all one plane": (_frame([])[0], "nothing stands off its support planes"),
}


# An L-shaped couch seen from above (a camera 3 m up, looking down 45 degrees): the low short leg
# behind the long one is seen past the long leg's top edge, a depth jump no surface steps, so
# the components split it off; 0.3 m further back it is another object.
HIGH = {"height": 3.0, "pitch_deg": 45.0}
LONG_LEG = synthetic.Box(0.0, 3.2, (2.0, 0.7, 0.4))
SHORT_LEG = synthetic.Box(0.6, 4.0, (0.8, 0.5, 1.2))        # touches the long leg's back
BEHIND = synthetic.Box(0.6, 4.3, (0.8, 0.5, 1.2))           # 0.3 m behind it


def _kept(boxes, **kw):
    depth, labels = _frame(boxes, **kw)
    return [c for c in find_candidates(depth, CAM, "couch") if c.reason is None], labels


def test_an_l_shaped_couch_split_by_its_self_occlusion_stays_one_candidate():
    kept, labels = _kept([LONG_LEG, SHORT_LEG], **HIGH)
    assert len(kept) == 1, [c.size_m for c in kept]
    assert _iou(kept[0].mask, labels > 0) >= 0.9
    assert kept[0].size_m[0] < 2.4                    # one couch's length, not two


def test_a_couch_cut_by_a_slit_stays_one_candidate():
    """Its two halves 2 cm apart (a seam the floor shows through): the components part them,
    the 3-D gap joins them (touching, step 4); a 0.3 m box 14 cm off their end is not joined."""
    halves = [synthetic.Box(-0.51, 3.2, (1.0, 0.8, 0.9)), synthetic.Box(0.51, 3.2, (1.0, 0.8, 0.9))]
    kept, labels = _kept(halves + [synthetic.Box(1.3, 3.2, (0.3, 0.3, 0.3))])
    assert len(kept) == 1, [c.size_m for c in kept]
    assert _iou(kept[0].mask, (labels == 1) | (labels == 2)) >= 0.9
    assert 1.8 < kept[0].size_m[0] < 2.2


@pytest.mark.parametrize("boxes,camera", [
    ([LONG_LEG, BEHIND], HIGH),                                  # one behind the other
    ([synthetic.Box(-0.95, 3.4, (1.6, 0.8, 0.8)), synthetic.Box(0.95, 3.4, (1.6, 0.8, 0.8))],
     HIGH),                                                      # side by side, seen from above
    ([synthetic.Box(-0.95, 3.4, (1.6, 0.8, 0.8)), synthetic.Box(0.95, 3.4, (1.6, 0.8, 0.8))],
     {}),                                                        # side by side
    ([synthetic.Box(0.0, 3.6, (2.0, 0.8, 0.9)), synthetic.Box(0.2, 2.55, (0.9, 0.45, 0.6))],
     HIGH),                                                      # a low table before a couch
], ids=["behind", "side-by-side-high", "side-by-side", "table-in-front"])
def test_two_couches_0_3_m_apart_stay_two_candidates(boxes, camera):
    kept, labels = _kept(boxes, **camera)
    assert len(kept) == 2, [c.size_m for c in kept]
    for k in (1, 2):
        assert max(_iou(c.mask, labels == k) for c in kept) >= 0.9, k


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_a_hostile_frame_gets_a_clear_refusal(name):
    frame, message = HOSTILE[name]
    t = time.perf_counter()
    with pytest.raises(QueryError, match=message):
        find_candidates(frame, CAM, "couch")
    assert time.perf_counter() - t < 10


def test_ten_thousand_clusters_cost_a_bounded_answer():
    t = time.perf_counter()
    try:
        cands = find_candidates(_many_clusters(), Intrinsics(800, 800, 500, 500),
                                "couch", max_candidates=4)
    except QueryError as exc:
        assert "no cluster" in str(exc) or "support planes" in str(exc)
    else:
        assert len(cands) <= 8
    assert time.perf_counter() - t < 20


def test_a_huge_frame_is_strided_and_its_masks_keep_its_size():
    small, labels = synthetic.frame([COUCH, ARMCHAIR], (512, 512), synthetic.camera((512, 512)))
    big = np.kron(small, np.ones((8, 8), np.float32))        # 4096 x 4096
    cam = synthetic.camera((512, 512))
    intr = Intrinsics(cam.fx * 8, cam.fy * 8, cam.cx * 8 + 3.5, cam.cy * 8 + 3.5)
    t = time.perf_counter()
    cands = find_candidates(big, intr, "couch")
    assert time.perf_counter() - t < 30
    kept = [c for c in cands if c.reason is None]
    assert all(c.mask.shape == (4096, 4096) for c in cands)
    for k in (1, 2):   # (the blocky far floor of an 8x upsampled frame may add a strip)
        truth = np.kron(labels == k, np.ones((8, 8), bool))
        assert max(_iou(c.mask, truth) for c in kept) > 0.85


# The shared real frames (../shared/real/depth): measured, with the published intrinsics where
# known, and parameters chosen on the synthetic frames above (not on these).
REAL = SHARED / "real" / "depth"
KITTI = Intrinsics(721.5377, 721.5377, 609.5593, 172.854)


def _png(path) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(path))


def test_real_kinect_sofa_is_a_candidate():
    require_shared(REAL / "kinect2_sofa")
    depth = _png(REAL / "kinect2_sofa" / "depth.png").astype(np.float32) / 1000
    mask = _png(REAL / "kinect2_sofa" / "mask.png") > 0
    with pytest.warns(UserWarning, match="no intrinsics"):      # they are unknown
        cands = find_candidates(depth, None, "couch")
    kept = [c for c in cands if c.reason is None]
    sofa = max(kept, key=lambda c: _iou(c.mask, mask))
    assert _iou(sofa.mask, mask) >= 0.7
    # the coffee table in front is not part of the sofa's candidate
    assert sofa.box[3] - sofa.box[1] < depth.shape[1]


def test_real_kitti_near_cars_are_candidates():
    require_shared(REAL / "kitti_000008")
    depth = _png(REAL / "kitti_000008" / "depth_lidar_mm.png").astype(np.float32) / 1000
    cands = [c for c in find_candidates(depth, KITTI, "car") if c.reason is None]
    for name in ("car1_z7.9m", "car3_z14.4m"):
        truth = _png(REAL / "kitti_000008" / f"mask_{name}.png") > 0
        assert max(_iou(c.mask, truth) for c in cands) >= 0.5, name
