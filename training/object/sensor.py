"""Sensor-like training views for HBEONet (``hbeonet.sensor_noise``, issue 27.4).

A network trained on clean renders only has never seen a hole, a flying pixel, a quantized
surface, a strip of floor inside a hand-drawn mask or a nearer object over part of the one it is
asked about, and a real Kinect frame has all of them. With the switch on, every training batch is
corrupted on the fly by ``dataset.geometry.sensor.corrupt_depth`` (the sensor's preset) and cut
out with a rough mask (``rough_mask``), then preprocessed exactly as a query is.

Why these choices:

* **Fresh noise per epoch and batch**, from ``numpy.random.default_rng([seed, epoch, batch])``:
  the network never sees the same corruption twice (augmentation, not a fixed noisy copy), and a
  run is reproducible from its seed alone.
* **The full stored render is corrupted**, with its stored intrinsics; the crop comes after, in
  ``preprocess_depth``, so no principal point has to be shifted.
* **``scene_scale_m`` = 1.0**: a normalized object is 1 unit long and the renders see it from
  2.2-2.8 units, i.e. 2.2-2.8 m, inside every preset's range (at 2.0 the whole render falls past
  the Kinect's 4.5 m and no pixel is left).
* **A clean fallback**: an image that keeps fewer than ``MIN_PIXELS`` object pixels (or less than
  ``MIN_FRACTION`` of its clean ones) after the corruption, or that the preprocessing rejects, is
  used clean; the count is reported (``history["sensor_fallbacks"]``).
* **Dev early stopping on noisy views, drawn once** (stream ``DEV_EPOCH``): the switch is for a
  network that will be queried with sensor depth, so the weights kept are the best on sensor-like
  views; the same noisy dev set every epoch keeps the epochs' dev losses comparable.
"""
from __future__ import annotations

import numpy as np

SCENE_SCALE_M = 1.0   # metres per scene unit (see the module docstring)
MIN_PIXELS = 16       # fewer object pixels left than this (or than MIN_FRACTION): use the clean view
MIN_FRACTION = 0.05
DEV_EPOCH = 2 ** 32 - 1  # the "epoch" of the dev set's one draw (no training epoch reaches it)


def sensor_params(name: str):
    """The ``SensorNoise`` preset called ``name`` (``training.config.SENSOR_NOISE``, not "none")."""
    from dataset.geometry.sensor import SensorNoise
    from training.config import SENSOR_NOISE
    if name not in SENSOR_NOISE or name == "none":
        raise ValueError(f"hbeonet.sensor_noise: no sensor model {name!r}; expected one of "
                         f"{', '.join(s for s in SENSOR_NOISE if s != 'none')}")
    return getattr(SensorNoise, name)(scene_scale_m=SCENE_SCALE_M)


def batch_rng(seed: int, epoch: int, batch: int) -> np.random.Generator:
    """The generator of one batch's noise: a function of (run seed, epoch, batch index) only."""
    return np.random.default_rng([int(seed), int(epoch), int(batch)])


def check_intrinsics(intrinsics, n: int, what: str) -> np.ndarray:
    """(n, 3, 3) float64 intrinsics with fx > 0, or a clear error naming ``what``."""
    if intrinsics is None:
        raise ValueError(f"hbeonet.sensor_noise needs the {what} views' camera intrinsics "
                         f"(the snapshot's depth-view blobs hold them; re-render with "
                         f"`python -m dataset render` if yours lack them)")
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        k = np.broadcast_to(k, (n, 3, 3))
    if k.shape != (n, 3, 3) or not np.isfinite(k).all() or (k[:, 0, 0] <= 0).any():
        raise ValueError(f"hbeonet.sensor_noise: {what} intrinsics must be ({n}, 3, 3) with "
                         f"fx > 0, got shape {k.shape}")
    return k


def noisy_inputs(depth: np.ndarray, intrinsics: np.ndarray, params, rng: np.random.Generator,
                 size: int, margin: float, depth_scale: float, occlusion: float = 0.0
                 ) -> tuple[np.ndarray, int]:
    """(N, H, W) clean renders -> (preprocessed (N, 2, size, size) sensor-like inputs, the number
    of images that fell back to their clean view). ``occlusion`` > 0 also cuts part of the
    silhouette of some (``training.object.occlusion``), after the noise, from the same stream."""
    from dataset.geometry.sensor import corrupt_depth, rough_mask
    from training.object.occlusion import occlude, preprocess_or_whole
    clean = np.asarray(depth, dtype=np.float32)
    noisy, masks = corrupt_depth(clean, intrinsics, params, rng, return_masks=True)
    noisy = noisy * rough_mask(masks["object"], rng)
    left = (noisy > 0).reshape(len(noisy), -1).sum(axis=1)
    need = np.maximum(MIN_PIXELS, MIN_FRACTION * (clean > 0).reshape(len(clean), -1).sum(axis=1))
    fallback = left < need
    noisy[fallback] = clean[fallback]
    if occlusion > 0:
        noisy = occlude(noisy, occlusion, rng)
    # one image's survivors too sparse to resample: that one goes clean
    x, refused = preprocess_or_whole(noisy, clean, size, margin, depth_scale)
    return x, int(fallback.sum()) + refused
