"""Depth-image preprocessing shared by HBEONet training and query time.

One function is used for rendered training views and for a real segmented depth image, so the
network never sees a distribution shift caused by preprocessing itself. Choices, and why:

* Object pixels are those with a finite depth > 0; everything else (0, NaN, inf, negative:
  what renderers and depth sensors emit for "no return") is background.
* Crop to the object's bounding box, made square around its centre and widened by ``margin`` of
  the side on each edge, so position in the image and apparent size (camera distance, focal
  length, resolution) drop out; the square keeps the aspect ratio, which is shape.
* Resample with nearest neighbour. Area or bilinear filtering would average object depth with
  the background value along the silhouette and invent "phantom" surfaces half way between the
  object and the background; nearest keeps every output value a real depth sample.
* Depth values: subtract the median object depth and divide by the fixed ``depth_scale``. The
  median (not the min) is robust to a few flying pixels at the silhouette of real sensor data;
  the fixed scale (not per-image) keeps how deep the object is relative to the unit cube, a
  shape cue a per-image rescale would erase. A real image must therefore be in the units of the
  unit-cube-normalised training renders (divide by the object's size) before it is passed here.
  Values are clipped to ``±clip`` so a stray far pixel cannot dominate a batch.
* Output has two channels, (N, 2, size, size): normalised depth with background 0, and the
  binary object mask. A mask is needed because 0 is also the normalised depth of the median
  object pixel, so depth alone cannot tell background from surface.
"""
from __future__ import annotations

import numpy as np

N_CHANNELS = 2  # normalised depth, object mask


def preprocess_depth(depth: np.ndarray, size: int = 64, margin: float = 0.05,
                     depth_scale: float = 0.5, clip: float = 4.0) -> np.ndarray:
    """Crop, resample and normalise depth images into the network's (N, 2, size, size) input.

    ``depth`` is (H, W) or (N, H, W) z-depth in scene units with background <= 0 or non-finite.
    Raises ValueError naming the image index if an image has no object pixels.
    """
    return normalise_crops(*crop_depth(depth, size, margin), depth_scale, clip)


def crop_depth(depth: np.ndarray, size: int = 64, margin: float = 0.05
               ) -> tuple[np.ndarray, np.ndarray]:
    """The first half of ``preprocess_depth``: (crops, medians). ``crops`` (N, size, size)
    float32 holds each image's resampled object depth with NaN as background; ``medians`` (N,)
    float32 the median object depth of each crop.

    Why split: the crops are real depth samples (nearest neighbour), so from float16 renders
    they are exact in float16, a quarter of the network input; the view cache stores them and
    the loader normalises a batch (``normalise_crops``) for the bit-identical input."""
    d = np.asarray(depth, dtype=np.float32)
    if d.ndim == 2:
        d = d[None]
    if d.ndim != 3:
        raise ValueError(f"depth must have shape (H, W) or (N, H, W), got {d.shape}")
    if size < 1 or margin < 0:
        raise ValueError("need size >= 1 and margin >= 0")
    n, h, w = d.shape
    with np.errstate(invalid="ignore"):
        obj = (d > 0) & (d < np.inf)  # NaN compares False

    rows, cols = obj.any(axis=2), obj.any(axis=1)  # (N, H), (N, W)
    empty = ~rows.any(axis=1)
    if empty.any():
        raise ValueError(f"depth image {int(np.flatnonzero(empty)[0])} has no object pixels "
                         f"(no finite depth > 0); {int(empty.sum())} of {n} images are empty")
    r0, r1 = rows.argmax(axis=1), h - rows[:, ::-1].argmax(axis=1)  # [r0, r1) in pixels
    c0, c1 = cols.argmax(axis=1), w - cols[:, ::-1].argmax(axis=1)
    side = np.maximum(r1 - r0, c1 - c0) * (1.0 + 2.0 * margin)
    # Output pixel i samples the source pixel under its centre: lo + (i + 0.5) * side / size.
    steps = (np.arange(size) + 0.5) / size
    ys = (r0 + r1)[:, None] / 2.0 + (steps[None] - 0.5) * side[:, None]
    xs = (c0 + c1)[:, None] / 2.0 + (steps[None] - 0.5) * side[:, None]
    yi, xi = np.floor(ys).astype(np.intp), np.floor(xs).astype(np.intp)
    inside = ((yi >= 0) & (yi < h))[:, :, None] & ((xi >= 0) & (xi < w))[:, None, :]
    yi, xi = np.clip(yi, 0, h - 1), np.clip(xi, 0, w - 1)
    # Gather whole rows first (contiguous copies), then columns: far faster than a flat gather.
    take_rows = np.arange(n)[:, None], yi
    cols_idx = np.broadcast_to(xi[:, None, :], (n, size, size))
    vals = np.take_along_axis(d[take_rows], cols_idx, axis=2)  # (N, size, size)
    mask = np.take_along_axis(obj[take_rows], cols_idx, axis=2) & inside

    # Median of the sampled object pixels: the same samples at any image scale, 4x fewer than
    # the source pixels, and a sort of a flat array is vectorised over the batch.
    count = mask.reshape(n, -1).sum(axis=1)
    sparse = count == 0
    if sparse.any():  # only for objects made of isolated pixels spread over a large box
        raise ValueError(f"depth image {int(np.flatnonzero(sparse)[0])}: no object pixel "
                         f"survived resampling to {size}x{size} (object too sparse)")
    crops = np.where(mask, vals, np.float32(np.inf))
    srt = np.sort(crops.reshape(n, -1), axis=1)
    lo = np.take_along_axis(srt, ((count - 1) // 2)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(srt, (count // 2)[:, None], axis=1)[:, 0]
    crops[~mask] = np.nan
    return crops, (0.5 * (lo + hi)).astype(np.float32)


def normalise_crops(crops: np.ndarray, medians: np.ndarray, depth_scale: float = 0.5,
                    clip: float = 4.0) -> np.ndarray:
    """The second half of ``preprocess_depth``: crops (N, S, S) with NaN background (float16 or
    float32) and their medians -> the (N, 2, S, S) float32 network input."""
    if depth_scale <= 0:
        raise ValueError("need depth_scale > 0")
    vals = np.asarray(crops, dtype=np.float32)
    n, size = len(vals), vals.shape[-1]
    mask = ~np.isnan(vals)
    median = np.asarray(medians, dtype=np.float32)
    out = np.empty((n, N_CHANNELS, size, size), dtype=np.float32)
    with np.errstate(invalid="ignore"):
        norm = np.clip((vals - median[:, None, None]) / np.float32(depth_scale), -clip, clip)
    out[:, 0] = np.where(mask, norm, 0.0)
    out[:, 1] = mask
    return out


def preprocess_many(images, size: int = 64, margin: float = 0.05,
                    depth_scale: float = 0.5) -> np.ndarray:
    """``preprocess_depth`` of a list of 2-D depth images of any sizes (a query's), in order.

    Each image is preprocessed once, and those of one shape together in one vectorised call:
    a query's three same-size images cost half of three calls (issue 40). A failing group is
    redone image by image, so the error is the one a single image gives."""
    out = np.empty((len(images), N_CHANNELS, size, size), dtype=np.float32)
    groups: dict[tuple, list[int]] = {}
    for i, d in enumerate(images):
        groups.setdefault(np.shape(d), []).append(i)
    for idx in groups.values():
        try:
            out[idx] = preprocess_depth(np.stack([images[i] for i in idx]), size, margin,
                                        depth_scale)
        except ValueError:
            for i in idx:
                out[i] = preprocess_depth(images[i], size, margin, depth_scale)[0]
    return out
