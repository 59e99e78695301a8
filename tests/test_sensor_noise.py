"""The sensor depth-noise model (issue 27.4): its statistics on analytic scenes (flat planes,
a sphere, a step edge), determinism, the clutter step leaving the object untouched, validation."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dataset.geometry.sensor import SensorNoise, corrupt_depth, incidence_angles

FX = 500.0
SPHERE_FX = 150.0   # the sphere covers the middle half of the image
SIZE = 96


def _K(size: int = SIZE, fx: float = FX) -> np.ndarray:
    return np.array([[fx, 0.0, size / 2.0], [0.0, fx, size / 2.0], [0.0, 0.0, 1.0]])


def _only(**on) -> SensorNoise:
    """The clean preset with just the named steps switched on (Kinect v1 constants)."""
    return SensorNoise.clean(**on)


def _plane(z: float, size: int = SIZE) -> np.ndarray:
    return np.full((size, size), z, dtype=np.float64)


def _sphere(radius: float = 0.4, dist: float = 2.5, size: int = SIZE, fx: float = SPHERE_FX):
    """Exact z-depth of a sphere centred on the optical axis, and each pixel's true angle
    between normal and view ray (radians), by ray/sphere intersection."""
    v, u = np.meshgrid(np.arange(size) + 0.5, np.arange(size) + 0.5, indexing="ij")
    ray = np.stack([(u - size / 2) / fx, (v - size / 2) / fx, np.ones_like(u)], axis=-1)
    ray /= np.linalg.norm(ray, axis=-1, keepdims=True)
    c = np.array([0.0, 0.0, dist])
    b = ray @ c
    disc = b ** 2 - (dist ** 2 - radius ** 2)
    t = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), 0.0)
    pts = ray * t[..., None]
    normal = (pts - c) / radius
    cos = np.abs(np.einsum("hwc,hwc->hw", normal, -ray))
    return np.where(disc > 0, pts[..., 2], 0.0), np.where(disc > 0, np.arccos(np.clip(cos, 0, 1)), 0)


def test_axial_noise_std_grows_with_depth_as_specified():
    """Flat fronto-parallel planes at several depths, noise only: the measured std matches
    Nguyen et al.'s sigma = 1.2 mm + 1.9 mm (z - 0.4)^2, and a least-squares fit of that form
    to the measurements recovers its constants."""
    params = _only(noise_scale=1.0)
    rng = np.random.default_rng(0)
    depths = np.array([0.8, 1.5, 2.5, 3.5, 4.2])
    stds = []
    for z in depths:
        out = corrupt_depth(np.stack([_plane(z)] * 4), _K(), params, rng)
        stds.append(float((out.astype(np.float64) - z).std()))
    stds = np.array(stds)
    expected = 0.0012 + 0.0019 * (depths - 0.4) ** 2
    assert np.all(np.diff(stds) > 0)
    np.testing.assert_allclose(stds, expected, rtol=0.05)
    A = np.stack([np.ones_like(depths), (depths - 0.4) ** 2], axis=1)
    a, b = np.linalg.lstsq(A, stds, rcond=None)[0]
    assert a == pytest.approx(0.0012, abs=3e-4) and b == pytest.approx(0.0019, rel=0.1)
    # Scene units are converted: a 2-unit plane at 1.25 m per unit is a 2.5 m reading.
    scaled = corrupt_depth(_plane(2.0), _K(), dataclasses.replace(params, scene_scale_m=1.25), rng)
    assert float((scaled * 1.25 - 2.5).std()) == pytest.approx(0.0012 + 0.0019 * 2.1 ** 2, rel=0.1)


def test_kinect_v2_and_realsense_constants():
    v2, rs = SensorNoise.kinect_v2(), SensorNoise.realsense_d435()
    for z in (1.0, 2.0, 4.0):   # Fankhauser et al.: 1.5 - 0.5 z + 0.3 z^2 mm at normal incidence
        assert float(v2.sigma_m(z)) == pytest.approx((1.5 - 0.5 * z + 0.3 * z * z) / 1000, rel=1e-3)
    assert float(rs.sigma_m(2.0)) == pytest.approx(4.0 * 0.08 / (385 * 0.05), rel=1e-6)
    assert float(v2.sigma_m(2.0, np.radians(70))) > float(v2.sigma_m(2.0))


def test_disparity_quantization_steps():
    """A plane tilted across 1-4 m, no noise: every reading sits on z = f b / (k / 8) and the
    steps between neighbouring levels are z^2 / (8 f b), about 3 mm at 1 m and 46 mm at 4 m."""
    params = _only(disparity_step_px=0.125)
    z = np.linspace(1.0, 4.0, SIZE * SIZE).reshape(SIZE, SIZE)   # finer than any step
    out = corrupt_depth(z, _K(), params, np.random.default_rng(0)).astype(np.float64)
    fb = 580.0 * 0.075
    k = fb / out / 0.125
    np.testing.assert_allclose(k, np.round(k), atol=1e-3)   # float32 output
    levels = np.unique(out)
    steps = np.diff(levels)
    mid = (levels[1:] + levels[:-1]) / 2
    np.testing.assert_allclose(steps, mid ** 2 * 0.125 / fb, rtol=0.02)
    assert len(levels) < 0.05 * z.size   # many readings share each level
    assert np.abs(out - z).max() <= 4.0 ** 2 * 0.125 / fb   # within one step
    mm = corrupt_depth(z, _K(), _only(output_step_m=0.001), np.random.default_rng(0))
    np.testing.assert_allclose(mm * 1000, np.round(mm.astype(np.float64) * 1000), atol=2e-3)


def test_dropout_concentrates_at_grazing_angles():
    depth, theta = _sphere()
    est = incidence_angles(depth, _K(fx=SPHERE_FX))
    inner = (depth > 0) & (theta < np.radians(60))
    assert np.abs(est[inner] - theta[inner]).max() < np.radians(3)
    _, masks = corrupt_depth(depth, _K(fx=SPHERE_FX), _only(grazing_prob=1.0), np.random.default_rng(1),
                             return_masks=True)
    drop = masks["dropped"]
    steep = (depth > 0) & (theta > np.radians(82))
    assert drop[inner].mean() < 0.01
    assert drop[steep].mean() > 0.6
    assert drop.sum() > 0 and drop[depth > 0].sum() == drop.sum()


def test_projector_shadow_and_edge_dropout_sit_at_depth_edges():
    """A square at 1.5 m before a wall at 2.5 m: the projector shadow is the band of wall
    beside the square, f b (1/1.5 - 1/2.5) = 10 px wide; mixed-pixel dropout stays within a
    pixel of the jump; nothing is dropped elsewhere."""
    depth = _plane(2.5)
    depth[30:66, 40:70] = 1.5
    _, m = corrupt_depth(depth, _K(), _only(shadow_prob=1.0), np.random.default_rng(0),
                         return_masks=True)
    width = FX * 0.075 * (1 / 1.5 - 1 / 2.5)
    band = np.zeros_like(m["dropped"])
    band[30:66, 40 - int(np.ceil(width)) + 1:40] = True
    assert abs(m["dropped"].sum() / 36 - width) <= 1.0
    assert not (m["dropped"] & ~band).any()
    _, m = corrupt_depth(depth, _K(), _only(edge_prob=1.0), np.random.default_rng(0),
                         return_masks=True)
    near_jump = np.zeros_like(band)
    near_jump[29:67, 39:71] = True
    near_jump[31:65, 41:69] = False
    assert m["dropped"].any() and not (m["dropped"] & ~near_jump).any()


def test_same_seed_same_output_and_kinect_preset_changes_a_render():
    depth, _ = _sphere()
    batch = np.stack([depth, depth * 1.1, depth * 0.9])
    p = SensorNoise.kinect_v1()
    a = corrupt_depth(batch, _K(fx=SPHERE_FX), p, np.random.default_rng(42))
    b = corrupt_depth(batch, np.stack([_K(fx=SPHERE_FX)] * 3), p, np.random.default_rng(42))
    c = corrupt_depth(batch, _K(fx=SPHERE_FX), p, np.random.default_rng(43))
    assert a.dtype == np.float32 and a.shape == batch.shape
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    obj = batch > 0
    assert 0 < np.mean((a == 0) & obj) < 0.5          # some holes, not a wipe-out
    assert np.mean((a > 0) & ~obj) > 0.1              # background clutter
    same = (a > 0) & obj
    assert np.abs(a[same] - batch[same]).max() < 0.2  # noise is small where there is data


def test_clutter_only_never_touches_the_object():
    depth, _ = _sphere()
    for seed in range(5):
        out, m = corrupt_depth(depth, _K(fx=SPHERE_FX), _only(clutter_prob=1.0), np.random.default_rng(seed),
                               return_masks=True)
        obj = depth > 0
        np.testing.assert_array_equal(out[obj], depth[obj].astype(np.float32))
        assert (out[~obj] > 0).mean() > 0.3
        np.testing.assert_array_equal(m["clutter"], (out > 0) & ~obj)


def test_occluders_are_in_front_of_the_object():
    depth, _ = _sphere()
    out, m = corrupt_depth(depth, _K(fx=SPHERE_FX), _only(occluders=3.0), np.random.default_rng(3),
                           return_masks=True)
    assert m["occluded"].any()
    hit = m["occluded"] & (out > 0)
    assert (out[hit] < depth[depth > 0].min()).all()
    np.testing.assert_array_equal(out[~m["occluded"]], depth[~m["occluded"]].astype(np.float32))


def test_clean_preset_is_the_identity_and_parameters_are_validated():
    depth, _ = _sphere()
    out = corrupt_depth(depth, _K(fx=SPHERE_FX), SensorNoise.clean(), np.random.default_rng(0))
    np.testing.assert_array_equal(out, depth.astype(np.float32))
    with pytest.raises(ValueError, match="noise_scale"):
        SensorNoise(noise_scale=-1.0)
    with pytest.raises(ValueError, match="grazing_deg"):
        SensorNoise.kinect_v1(grazing_deg=95.0)
    with pytest.raises(ValueError, match="finite"):
        SensorNoise(dropout=float("nan"))
    with pytest.raises(ValueError, match="min_range_m"):
        SensorNoise(min_range_m=3.0, max_range_m=2.0)
    with pytest.raises(ValueError, match="float"):
        corrupt_depth(np.ones((4, 4), dtype=np.uint16), _K(4), SensorNoise(), np.random.default_rng())
    with pytest.raises(ValueError, match="finite and >= 0"):
        corrupt_depth(-np.ones((4, 4)), _K(4), SensorNoise(), np.random.default_rng())
    with pytest.raises(ValueError, match="intrinsics"):
        corrupt_depth(np.ones((2, 4, 4)), np.ones((3, 3, 3)), SensorNoise(), np.random.default_rng())
    with pytest.raises(TypeError, match="Generator"):
        corrupt_depth(np.ones((4, 4)), _K(4), SensorNoise(), 0)


def test_rough_mask_lets_a_strip_of_clutter_in():
    from dataset.geometry.sensor import rough_mask
    depth, _ = _sphere()
    rng = np.random.default_rng(4)
    out, m = corrupt_depth(depth, _K(fx=SPHERE_FX), _only(clutter_prob=1.0), rng, return_masks=True)
    grown = rough_mask(m["object"], rng, grow_px=(3, 3))
    assert (grown & m["object"]).sum() == m["object"].sum()
    ring = grown & ~m["object"]
    assert ring.any() and (out[ring] > 0).mean() > 0.3   # clutter in the strip
    masked = out * grown
    assert not masked[~grown].any()
    shrunk = rough_mask(m["object"], rng, grow_px=(-2, -2))
    assert shrunk.sum() < m["object"].sum() and not (shrunk & ~m["object"]).any()
    with pytest.raises(ValueError, match="grow_px"):
        rough_mask(m["object"], rng, grow_px=(3, 1))
