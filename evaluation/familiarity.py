"""Familiarity: does a depth image look like the objects a run was trained on? (issue 27.5)

The grounder answers whatever it is given; a whole room with no mask or a chair shown to the
couch model gets a confident ranking. This module gives every image a score from the model
itself, so the query can say "this does not look like a couch I know".

Two signals, both read from HBEONet's penultimate features ``h`` (the layer its coefficient
head reads) for the image and ``h'`` for its left-right mirror image, d features:

* ``f2``: how far the image is from the training views: the squared Mahalanobis distance, per
  feature, of the mirror-averaged features ``(h + h') / 2`` under the distribution of the same
  quantity over the run's *train* views (mean, Ledoit-Wolf-shrunk covariance):
  ``f2 = (hbar - mu)^T S^-1 (hbar - mu) / d``.
* ``r2``: HBEONet's disagreement with itself: the half-difference ``(h - h') / 2`` with the
  train views' covariance of that difference (centred at 0), ``r2 = delta^T D^-1 delta / d``.
  Training objects are left-right symmetric, so an image and its mirror image show the same
  object from mirrored azimuths, and a familiar input reads nearly alike both ways.

Combined score::

    score = max(f2 / f2_dev, r2 / r2_dev)

with ``f2_dev``, ``r2_dev`` the medians over the run's *dev* renders of the class: each term
is "how many times a typical familiar image's", so the two signals, whose raw scales differ,
are on one scale, and the max lets either one alone flag an input; a typical dev render scores
about 1.

Why features and not the predicted BEO coefficients (the first idea, kept measurable as
``coefficient_distance``): a weakly trained HBEONet maps anything unfamiliar toward the *mean*
shape, so under the training coefficients' distribution a whole room looked as typical as, or
*more* typical than, a test render (tiny demo run, 6 HBEONet epochs: AUROC 0.00-0.52 for
whole-room-like inputs and the whole Kinect frame); in feature space the same inputs are far
from every training view (AUROC 1.0 there). ``python -m evaluation study familiarity`` prints
both.

Threshold: the ``QUANTILE`` (99th) percentile of the dev renders' scores (an observed score,
``method='higher'``), so about 1 % of familiar images are flagged by construction; chosen on
dev only, test renders never enter it. The reference (two means and precisions, the medians,
the threshold) is computed from the run's snapshot at first use and cached in
``STORE/cache/familiarity/`` (keyed by run, class and this module's ``VERSION``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

QUANTILE = 0.99          # dev renders above this score are the ~1 % false alarms we accept
MAX_DEV_VIEWS = 512      # dev renders used for the calibration (evenly spaced), bounds the cost
MAX_TRAIN_VIEWS = 1024   # train views the feature distribution is estimated from
VERSION = 2              # bump when the formula changes: cached references are recomputed
_CACHE = "familiarity"
_ARRAYS = ("mean", "precision", "precision_diff")


class FamiliarityError(ValueError):
    """A run whose familiarity reference cannot be built (no HBEONet, no dev renders)."""


@dataclass
class Reference:
    """What the score of one class of one run is measured against."""
    mean: np.ndarray            # (d,) mean mirror-averaged feature of the train views
    precision: np.ndarray       # (d, d) its inverse shrunk covariance
    precision_diff: np.ndarray  # (d, d) inverse shrunk covariance of the mirror half-difference
    f2_dev: float               # median f2 over the dev renders
    r2_dev: float               # median r2 over the dev renders
    threshold: float            # QUANTILE of the dev renders' scores
    n_train: int = 0
    n_dev: int = 0
    quantile: float = QUANTILE

    def to_bytes(self) -> bytes:
        import io
        buf = io.BytesIO()
        np.savez(buf, **{k: getattr(self, k) for k in _ARRAYS},
                 scalars=np.array([self.f2_dev, self.r2_dev, self.threshold, self.n_train,
                                   self.n_dev, self.quantile, VERSION], np.float64))
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> "Reference | None":
        """The cached reference, or None when absent, damaged or of another ``VERSION``."""
        try:
            with np.load(path, allow_pickle=False) as z:
                f2, r2, thr, n_train, n_dev, q, version = z["scalars"].tolist()
                if int(version) != VERSION:
                    return None
                return cls(*(z[k] for k in _ARRAYS), f2, r2, thr, int(n_train), int(n_dev), q)
        except (OSError, ValueError, KeyError):
            return None


def distribution(x: np.ndarray, centred: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(mean, precision) of the rows of ``x``; the covariance is shrunk (Ledoit-Wolf), since a
    class may have fewer training views than features, where the empirical one is singular.
    ``centred``: the mean is 0 (a symmetric quantity such as a difference)."""
    from sklearn.covariance import LedoitWolf
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise FamiliarityError(f"need at least 2 training views, got shape {x.shape}")
    lw = LedoitWolf(assume_centered=centred).fit(x)
    mean = np.zeros(x.shape[1]) if centred else x.mean(axis=0)
    return mean, np.linalg.pinv(lw.covariance_, hermitian=True)


def mahalanobis2(x: np.ndarray, mean: np.ndarray, precision: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance of each row of ``x``, divided by the dimension."""
    c = np.asarray(x, np.float64) - mean
    return np.einsum("ni,ij,nj->n", c, precision, c) / c.shape[1]


def signals(h: np.ndarray, h_mirror: np.ndarray, ref: "Reference") -> tuple[np.ndarray, np.ndarray]:
    """(f2, r2) per image from its features and its mirror image's (see the module doc)."""
    h, h_mirror = np.asarray(h, np.float64), np.asarray(h_mirror, np.float64)
    return (mahalanobis2((h + h_mirror) / 2, ref.mean, ref.precision),
            mahalanobis2((h - h_mirror) / 2, 0.0, ref.precision_diff))


def combine(f2: np.ndarray, r2: np.ndarray, f2_dev: float, r2_dev: float) -> np.ndarray:
    """The score: the larger of the two signals, each relative to its dev median (1 = typical)."""
    return np.maximum(np.asarray(f2) / max(f2_dev, 1e-12), np.asarray(r2) / max(r2_dev, 1e-12))


def score(ref: Reference, h: np.ndarray, h_mirror: np.ndarray) -> np.ndarray:
    """Familiarity score per image (higher = less familiar); above ``ref.threshold``: unfamiliar."""
    return combine(*signals(h, h_mirror, ref), ref.f2_dev, ref.r2_dev)


def fit_reference(h_train: np.ndarray, h_train_mirror: np.ndarray, h_dev: np.ndarray,
                  h_dev_mirror: np.ndarray, quantile: float = QUANTILE) -> Reference:
    """The reference from train views' features (the distributions) and dev renders' (the
    medians that scale each signal, and the ``quantile`` of their scores as the threshold)."""
    if len(h_dev) == 0:
        raise FamiliarityError("no dev renders to choose the familiarity threshold on")
    h_train, h_train_mirror = np.asarray(h_train, np.float64), np.asarray(h_train_mirror, np.float64)
    mean, precision = distribution((h_train + h_train_mirror) / 2)
    half = (h_train - h_train_mirror) / 2
    _, precision_diff = distribution(np.concatenate([half, -half]), centred=True)
    ref = Reference(mean, precision, precision_diff, 1.0, 1.0, np.inf, len(h_train), len(h_dev),
                    quantile)
    f2, r2 = signals(h_dev, h_dev_mirror, ref)
    ref.f2_dev, ref.r2_dev = float(np.median(f2)), float(np.median(r2))
    ref.threshold = float(np.quantile(combine(f2, r2, ref.f2_dev, ref.r2_dev), quantile,
                                      method="higher"))
    return ref


def features(net, images) -> np.ndarray:
    """HBEONet's penultimate features (what its coefficient head reads, see
    ``HBEONet.forward_standardized``) for raw depth (N, H, W) or a list of 2-D depth images of
    any sizes (a query's), preprocessed as HBEONet's input."""
    import torch

    from training.object.hbeonet import _as_input
    from training.object.preprocess import preprocess_depth
    cfg = net.config
    if isinstance(images, (list, tuple)):
        x = torch.from_numpy(np.concatenate([preprocess_depth(np.asarray(d, np.float32), cfg.image_size,
                                                              cfg.margin, cfg.depth_scale)
                                             for d in images]))
    else:
        x = _as_input(np.asarray(images, np.float32), cfg)
    device = next(net.parameters()).device
    out = []
    with torch.inference_mode():
        for i in range(0, len(x), 256):
            out.append(net.fc(net.conv(x[i:i + 256].to(device)).flatten(1)).cpu().numpy())
    return np.concatenate(out).astype(np.float64) if out else np.zeros((0, 0))


def feature_pair(net, images) -> tuple[np.ndarray, np.ndarray]:
    """Features of each image and of its left-right mirror image."""
    if isinstance(images, (list, tuple)):
        mirrored = [np.ascontiguousarray(np.asarray(d)[..., ::-1]) for d in images]
    else:
        mirrored = np.ascontiguousarray(np.asarray(images)[..., ::-1])
    return features(net, images), features(net, mirrored)


def spaced(rows: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of ``rows``, evenly spaced (every object's views stay represented)."""
    if len(rows) > limit:
        rows = rows[np.linspace(0, len(rows) - 1, limit).round().astype(int)]
    return rows


def build_reference(net, data) -> Reference:
    """The reference of one class (``training.data.ClassData``) for its HBEONet ``net``: the
    train views' feature distributions, the dev renders' medians and threshold."""
    train = spaced(data.views_of("train"), MAX_TRAIN_VIEWS)
    dev = spaced(data.views_of("dev"), MAX_DEV_VIEWS)
    if len(train) < 2:
        raise FamiliarityError(f"{data.class_name}: {len(train)} train views, at least 2 needed")
    return fit_reference(*feature_pair(net, data.depth[train].astype(np.float32)),
                         *feature_pair(net, data.depth[dev].astype(np.float32)))


def coefficient_distance(coefficients: np.ndarray, train_coefficients: np.ndarray) -> np.ndarray:
    """The first idea, kept for the study: squared Mahalanobis distance (per coefficient) of
    predicted BEO coefficients under the training objects' coefficient distribution."""
    return mahalanobis2(coefficients, *distribution(train_coefficients))


def _cache_path(run, class_name: str) -> Path:
    from training.runs import cache_dir
    return cache_dir(run.store, _CACHE) / f"{run.run_id}-{class_name}.npz"


def reference(run, class_name: str, net=None) -> Reference:
    """The cached reference of a run's class (``training.runs.Run``), built from its snapshot
    and cached on first use."""
    from dataset.core.store import atomic_write_bytes
    from training.data import load_class
    path = _cache_path(run, class_name)
    ref = Reference.from_file(path) if path.is_file() else None
    if ref is None:
        net = net if net is not None else run.hbeonet(class_name)
        ref = build_reference(net, load_class(run.snapshot(), class_name))
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, ref.to_bytes())
    return ref


def warning(class_name: str, score: float | None = None, threshold: float | None = None) -> str:
    """The plain warning every surface (CLI, API, Ground page) shows for an unfamiliar image,
    with its score and the threshold when given."""
    text = f"this does not look like a {class_name} I know"
    if score is None or threshold is None:
        return text
    return f"{text} (familiarity {score:.1f} > {threshold:.1f}, the threshold chosen on the run's dev renders)"
