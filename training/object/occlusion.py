"""Training views partly hidden by a nearer object (``hbeonet.occlusion``, issue 36).

In a scene a candidate standing behind another loses part of its silhouette to it. The scene
query cuts each candidate out by its own pixels (``evaluation.scenes.segment``), so HBEONet
gets the object with a piece missing, cropped to what is left. A network trained on whole views
only has never seen that. Measured on the benchmark couches (seed 0, 300 trials, 10-20 %
occlusion band, every other step of the scene query replaced by the truth): scene top-1 fell
2-3 points from the same objects rendered alone to their occluded visible parts.

With ``hbeonet.occlusion`` = s > 0, each training view is, with probability ``OCCLUDED``,
cut by a straight edge that removes a share of its object pixels drawn uniformly from
[``MIN_SHARE``, s]; the cut pixels become background, as the segmentation leaves them; then the
view is cropped and normalised exactly as a query is (``preprocess_depth``), so the crop shrinks
to what is left, as a scene candidate's does. Why these choices:

* **A straight edge from the left, right or bottom** (probabilities ``SIDES``), tilted up to
  ``MAX_TILT_DEG``: an object standing nearer on the same floor hides a side or the lower part
  of the one behind it; the top alone is never hidden by something standing in front.
* **Fresh cuts per epoch and batch**, from the batch's generator (``sensor.batch_rng``): an
  augmentation, reproducible from the run's seed. Dev views are cut once (``sensor.DEV_EPOCH``),
  so the weights kept are the best on occluded views and dev losses compare across epochs.
* **Half the views** stay whole: the per-image protocol and most real queries show whole
  objects, and the network must still read them.
"""
from __future__ import annotations

import math

import numpy as np

from training.config import MAX_OCCLUSION

OCCLUDED = 0.5            # share of training views that are cut
MIN_SHARE = 0.02          # the smallest cut, as a share of the view's object pixels
MAX_TILT_DEG = 30.0
SIDES = {"left": 0.4, "right": 0.4, "bottom": 0.2}


def check_occlusion(value: float) -> None:
    """``hbeonet.occlusion`` is a share in [0, ``MAX_OCCLUSION``]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or not 0.0 <= value <= MAX_OCCLUSION:
        raise ValueError(f"hbeonet.occlusion = {value!r}: expected the largest share of a view's "
                         f"object pixels a nearer object hides, from 0 (none) to {MAX_OCCLUSION}")


def occlude(depth: np.ndarray, max_share: float, rng: np.random.Generator,
            occluded: float = OCCLUDED) -> np.ndarray:
    """(N, H, W) depth (background <= 0 or non-finite) -> a copy in which each image, with
    probability ``occluded``, has a share U(MIN_SHARE, max_share) of its object pixels cut away
    by a straight edge (set to 0). The same draws are made for every image, cut or not, so one
    image's draws do not depend on another's content."""
    check_occlusion(max_share)
    out = np.array(depth, dtype=np.float32, copy=True)
    if out.ndim != 3:
        raise ValueError(f"depth must be (N, H, W), got {out.shape}")
    n = len(out)
    cut = rng.random(n) < occluded
    share = rng.uniform(MIN_SHARE, max(max_share, MIN_SHARE), n)
    side = rng.choice(len(SIDES), n, p=list(SIDES.values()))
    tilt = np.radians(rng.uniform(-MAX_TILT_DEG, MAX_TILT_DEG, n))
    if max_share <= 0:
        return out
    inward = {0: (0.0, 1.0), 1: (0.0, -1.0), 2: (-1.0, 0.0)}   # (rows, cols) into the object
    with np.errstate(invalid="ignore"):
        obj = (out > 0) & (out < np.inf)
    for i in np.flatnonzero(cut):
        r, c = np.nonzero(obj[i])
        k = int(share[i] * len(r))
        if k < 1:
            continue
        dr, dc = inward[int(side[i])]
        cos, sin = math.cos(tilt[i]), math.sin(tilt[i])
        proj = r * (dr * cos - dc * sin) + c * (dr * sin + dc * cos)
        gone = np.argpartition(proj, k - 1)[:k]   # the k pixels nearest the chosen side
        out[i, r[gone], c[gone]] = 0.0
    return out


def occluded_inputs(depth: np.ndarray, max_share: float, rng: np.random.Generator, size: int,
                    margin: float, depth_scale: float) -> tuple[np.ndarray, int]:
    """(N, H, W) whole renders -> (preprocessed (N, 2, size, size) inputs, some of them cut by
    ``occlude``; the number of cut images the preprocessing refused, which are used whole)."""
    whole = np.asarray(depth, dtype=np.float32)
    return preprocess_or_whole(occlude(whole, max_share, rng), whole, size, margin, depth_scale)


def preprocess_or_whole(changed: np.ndarray, whole: np.ndarray, size: int, margin: float,
                        depth_scale: float) -> tuple[np.ndarray, int]:
    """``preprocess_depth`` of the changed views; one the preprocessing refuses (too few
    pixels left to resample) is replaced by its whole view. (inputs, how many were replaced)."""
    from training.object.preprocess import preprocess_depth
    try:
        return preprocess_depth(changed, size, margin, depth_scale), 0
    except ValueError:
        out, fell = [], 0
        for a, b in zip(changed, whole):
            try:
                out.append(preprocess_depth(a, size, margin, depth_scale))
            except ValueError:
                out.append(preprocess_depth(b, size, margin, depth_scale))
                fell += 1
        return np.concatenate(out), fell
