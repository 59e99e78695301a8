"""Familiarity: does a depth image look like the objects a run was trained on? (issue 27.5)

The grounder answers whatever it is given; a whole room with no mask or a chair shown to the
couch model gets a confident ranking. This module gives every image a score from the model
itself, so the query can say "this does not look like a couch I know".

HBEONet is read at several depths (``LAYERS``): after each conv stage, the per-channel mean and
standard deviation over the image (what surfaces, edges and textures it responds to, wherever
they are), and the penultimate features ``h`` its coefficient head reads. At every layer, two
signals from its features ``h`` for the image and ``h'`` for its left-right mirror image (d
features):

* ``f2``: how far the image is from the training views: the squared Mahalanobis distance, per
  feature, of the mirror-averaged features ``(h + h') / 2`` under the distribution of the same
  quantity over the run's *train* views (mean, Ledoit-Wolf-shrunk covariance):
  ``f2 = (hbar - mu)^T S^-1 (hbar - mu) / d``.
* ``r2``: HBEONet's disagreement with itself: the half-difference ``(h - h') / 2`` with the
  train views' covariance of that difference (centred at 0), ``r2 = delta^T D^-1 delta / d``.
  Training objects are left-right symmetric, so an image and its mirror image show the same
  object from mirrored azimuths, and a familiar input reads nearly alike both ways.

Combined score::

    score = max over layers of max(f2 / f2_dev, r2 / r2_dev)

with ``f2_dev``, ``r2_dev`` the layer's medians over the run's *dev* renders of the class: each
term is "how many times a typical familiar image's", so signals whose raw scales differ are on
one scale, and the max lets any one alone flag an input; a typical dev render scores about 1.

Why several layers (Lee et al. 2018, "A simple unified framework for detecting out-of-distribution
samples"): the penultimate layer keeps what the coefficients need and discards the rest, and a
whole room seen through it is only somewhat unusual -- on the amt-proxy-v1 couch run the real
Kinect frame scored 13.5 there against a dev threshold of 15.0, unflagged. The conv stages
still see the wall, the floor and the clutter: with them the same frame, empty box rooms and
renders on a background plane are flagged (``python -m evaluation study familiarity``).

Why features and not the predicted BEO coefficients (the first idea, kept measurable as
``coefficient_distance``): a weakly trained HBEONet maps anything unfamiliar toward the *mean*
shape, so under the training coefficients' distribution a whole room looked as typical as, or
*more* typical than, a test render (tiny demo run, 6 HBEONet epochs: AUROC 0.00-0.52 for
whole-room-like inputs and the whole Kinect frame).

Threshold: the ``QUANTILE`` (99th) percentile of the dev renders' scores (an observed score,
``method='higher'``), so about 1 % of familiar images are flagged by construction; chosen on
dev only, test renders never enter it. The reference (per layer two means and precisions and
the medians; the threshold) is computed from the run's snapshot at first use and cached in
``STORE/cache/familiarity/`` (keyed by run, class and this module's ``VERSION``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

QUANTILE = 0.99          # dev renders above this score are the ~1 % false alarms we accept
MAX_DEV_VIEWS = 512      # dev renders used for the calibration (evenly spaced), bounds the cost
MAX_TRAIN_VIEWS = 1024   # train views the feature distribution is estimated from
VERSION = 3              # bump when the formula changes: cached references are recomputed
_CACHE = "familiarity"
_ARRAYS = ("mean", "precision", "precision_diff")


class FamiliarityError(ValueError):
    """A run whose familiarity reference cannot be built (no HBEONet, no dev renders)."""


@dataclass
class Layer:
    """What one layer's features are measured against."""
    mean: np.ndarray            # (d,) mean mirror-averaged feature of the train views
    precision: np.ndarray       # (d, d) its inverse shrunk covariance
    precision_diff: np.ndarray  # (d, d) inverse shrunk covariance of the mirror half-difference
    f2_dev: float = 1.0         # median f2 over the dev renders
    r2_dev: float = 1.0         # median r2 over the dev renders


@dataclass
class Reference:
    """What the score of one class of one run is measured against: one ``Layer`` per feature
    layer (``features``' order) and the threshold on the combined score."""
    layers: list[Layer] = field(default_factory=list)
    threshold: float = np.inf   # QUANTILE of the dev renders' scores
    n_train: int = 0
    n_dev: int = 0
    quantile: float = QUANTILE

    def to_bytes(self) -> bytes:
        import io
        buf = io.BytesIO()
        arrays = {f"{k}_{j}": getattr(layer, k) for j, layer in enumerate(self.layers)
                  for k in _ARRAYS}
        np.savez(buf, **arrays,
                 medians=np.array([[layer.f2_dev, layer.r2_dev] for layer in self.layers], np.float64),
                 scalars=np.array([self.threshold, self.n_train, self.n_dev, self.quantile,
                                   VERSION], np.float64))
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> "Reference | None":
        """The cached reference, or None when absent, damaged or of another ``VERSION``."""
        try:
            with np.load(path, allow_pickle=False) as z:
                thr, n_train, n_dev, q, version = z["scalars"].tolist()
                if int(version) != VERSION:
                    return None
                medians = z["medians"]
                layers = [Layer(*(z[f"{k}_{j}"] for k in _ARRAYS), *map(float, medians[j]))
                          for j in range(len(medians))]
                return cls(layers, thr, int(n_train), int(n_dev), q)
        except (OSError, ValueError, KeyError, IndexError):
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


def signals(h: np.ndarray, h_mirror: np.ndarray, layer: Layer) -> tuple[np.ndarray, np.ndarray]:
    """(f2, r2) per image from one layer's features of it and of its mirror image."""
    h, h_mirror = np.asarray(h, np.float64), np.asarray(h_mirror, np.float64)
    return (mahalanobis2((h + h_mirror) / 2, layer.mean, layer.precision),
            mahalanobis2((h - h_mirror) / 2, 0.0, layer.precision_diff))


def combine(f2: np.ndarray, r2: np.ndarray, f2_dev: float, r2_dev: float) -> np.ndarray:
    """One layer's score: the larger of its two signals, each relative to its dev median."""
    return np.maximum(np.asarray(f2) / max(f2_dev, 1e-12), np.asarray(r2) / max(r2_dev, 1e-12))


def layer_scores(ref: Reference, feats: list[np.ndarray], feats_mirror: list[np.ndarray]
                 ) -> np.ndarray:
    """(n images, n layers): each layer's score (1 = a typical dev render's)."""
    if len(feats) != len(ref.layers) or len(feats_mirror) != len(ref.layers):
        raise FamiliarityError(f"the reference has {len(ref.layers)} layers, the features "
                               f"{len(feats)} and {len(feats_mirror)}")
    return np.stack([combine(*signals(h, hm, layer), layer.f2_dev, layer.r2_dev)
                     for h, hm, layer in zip(feats, feats_mirror, ref.layers)], axis=1)


def score(ref: Reference, feats: list[np.ndarray], feats_mirror: list[np.ndarray]) -> np.ndarray:
    """Familiarity score per image (higher = less familiar); above ``ref.threshold``: unfamiliar.
    ``feats``/``feats_mirror``: per layer, (n, d) features of the images and their mirrors."""
    return layer_scores(ref, feats, feats_mirror).max(axis=1)


def fit_reference(feats_train: list[np.ndarray], feats_train_mirror: list[np.ndarray],
                  feats_dev: list[np.ndarray], feats_dev_mirror: list[np.ndarray],
                  quantile: float = QUANTILE) -> Reference:
    """The reference from train views' features (per layer: the distributions) and dev
    renders' (the medians that scale each signal, and the ``quantile`` of their combined scores
    as the threshold). Each argument is a list with one (n, d) array per layer."""
    if not len(feats_dev) or len(feats_dev[0]) == 0:
        raise FamiliarityError("no dev renders to choose the familiarity threshold on")
    layers = []
    for h, hm, hd, hdm in zip(feats_train, feats_train_mirror, feats_dev, feats_dev_mirror):
        h, hm = np.asarray(h, np.float64), np.asarray(hm, np.float64)
        mean, precision = distribution((h + hm) / 2)
        half = (h - hm) / 2
        _, precision_diff = distribution(np.concatenate([half, -half]), centred=True)
        layer = Layer(mean, precision, precision_diff)
        f2, r2 = signals(hd, hdm, layer)
        layer.f2_dev, layer.r2_dev = float(np.median(f2)), float(np.median(r2))
        layers.append(layer)
    ref = Reference(layers, np.inf, len(feats_train[0]), len(feats_dev[0]), quantile)
    ref.threshold = float(np.quantile(score(ref, feats_dev, feats_dev_mirror), quantile,
                                      method="higher"))
    return ref


def features(net, images) -> list[np.ndarray]:
    """HBEONet's features at each of its layers (one (N, d) array per layer: after every conv
    stage the per-channel mean and standard deviation over the image, then the penultimate
    features its coefficient head reads, ``HBEONet.forward_standardized``) for raw depth
    (N, H, W) or a list of 2-D depth images of any sizes (a query's), preprocessed as HBEONet's
    input."""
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
    batches = []
    with torch.inference_mode():
        for i in range(0, len(x), 256):
            h, out = x[i:i + 256].to(device), []
            for module in net.conv:
                h = module(h)
                if isinstance(module, torch.nn.MaxPool2d):   # the end of a conv stage
                    out.append(torch.cat([h.mean((2, 3)), h.flatten(2).std(2)], 1).cpu().numpy())
            out.append(net.fc(h.flatten(1)).cpu().numpy())
            batches.append(out)
    if not batches:
        return []
    return [np.concatenate([b[j] for b in batches]).astype(np.float64)
            for j in range(len(batches[0]))]


def feature_pair(net, images) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Features (``features``) of each image and of its left-right mirror image."""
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
