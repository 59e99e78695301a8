"""Familiarity: does a depth image look like the objects a run was trained on? (issue 27.5)

The grounder answers whatever it is given; a whole room with no mask or a car shown to the
couch model gets a confident ranking. This module gives every image a score from the model
itself, so the query can say "this does not look like a couch I know".

The score is a deep nearest-neighbour distance (Sun et al. 2022, "Out-of-distribution detection
with deep nearest neighbors"): HBEONet's features of the image at its last conv stage (per
channel, the mean and standard deviation over the image: what surfaces, edges and shapes it
responds to, wherever they are), scaled to unit length, and the cosine distance to the ``K``-th
nearest of the same features of the run's *train* views (the ``bank``)::

    score = d_K(image) / median over dev renders of d_K

so a typical dev render scores about 1. Nothing is assumed about the shape of the training
features' distribution, which is why it beats the Gaussian (Mahalanobis) scores this module used
before (``VERSION`` 3: per layer a mean and shrunk covariance, Lee et al. 2018): a couch model's
features of car renders lie inside the couch features' ellipsoid but away from every couch view.
On the amt-proxy-v1 couch run ``cff2f02c5ea915eb``, car test renders against couch test renders:
AUROC 0.55 with the multi-layer Mahalanobis score, 0.94 with this one (``python -m evaluation
study familiarity``, whose page also shows k = 1 and 20, the same features under a Mahalanobis
distance, and the predicted coefficients' distance).

Why the last conv stage and not the penultimate features ``h`` the coefficient head reads (Sun et
al.'s choice): ``h`` keeps what the coefficients need and discards the rest, and a car seen
through it resembles some couch (prototype on the run above: AUROC 0.79-0.82 there for k = 1,
10, 50); the conv stage still sees the car's wheels, windows and proportions, and the wall and
floor of a whole room.

Why ``K`` = 5 and up to ``MAX_TRAIN_VIEWS`` train views: the denser the bank, the tighter the
familiar images sit and the further an unfamiliar one stands out (couch run ``8873106b8d2a8744``,
car renders, k = 5: 0.80 with 1,024 views, 0.94 with 16,384); k = 1 separates cars even better
(0.97) but flagged the shared real Kinect sofa, masked, as unfamiliar on runs
``8873106b8d2a8744`` and ``eb685b1e5643682b``; k = 5 does not. Both choices were made looking at
those very sets (the study reports k = 1 and 20 beside it, so the choice is visible).

A run trained with ``hbeonet.sensor_noise`` is measured against its clean train and dev renders
too. Adding one sensor-corrupted copy of each (``training.object.sensor``) to the bank and the
dev set was tried and is worse: the dev scores spread, the threshold rose with them, and on the
Kinect-trained couch run ``eb685b1e5643682b`` no car render and not the whole Kinect frame was
flagged any more (car renders 0 % flagged against 19.5 % without the copies, at about the same
AUROC, 0.945 and 0.950; the whole frame 2.25 under a threshold of 2.59, against 2.90 over 2.71).

Threshold: the ``QUANTILE`` (99th) percentile of the dev renders' scores (an observed score,
``method='higher'``), so about 1 % of familiar images are flagged by construction; chosen on
dev only, test renders never enter it. The reference (the bank, the dev median, the threshold)
is computed from the run's snapshot at first use and cached in ``STORE/cache/familiarity/``
(by run and class; rebuilt when this module's ``VERSION`` or ``settings`` differ).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

QUANTILE = 0.99          # dev renders above this score are the ~1 % false alarms we accept
K = 5                    # the neighbour whose distance is the score (see the module docstring)
MAX_DEV_VIEWS = 512      # dev renders used for the calibration (evenly spaced), bounds the cost
MAX_TRAIN_VIEWS = 16384  # train views in the bank (evenly spaced): 16-32 MiB of float32 (d 256-512)
LAYER = -2               # of ``features``' layers: the last conv stage (-1 is the fc features)
BATCH = 512              # query rows per distance block: bounds memory at BATCH x bank rows
VERSION = 4              # bump when the formula changes: cached references are recomputed
_CACHE = "familiarity"


def unfamiliar(scores: np.ndarray, threshold: float) -> np.ndarray:
    """The one flag rule, for images and shapes: above the threshold, or not a number (a score
    that cannot be computed is no sign of familiarity)."""
    return ~(np.asarray(scores, np.float64) <= threshold)


def settings() -> tuple[float, ...]:
    """What a cached reference was built with, beside ``VERSION``: a change to any rebuilds it."""
    return (K, LAYER, MAX_TRAIN_VIEWS, MAX_DEV_VIEWS, QUANTILE)


class FamiliarityError(ValueError):
    """A run whose familiarity reference cannot be built (no HBEONet, no dev renders)."""


@dataclass
class Reference:
    """What the score of one class of one run is measured against."""
    bank: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.float32))  # unit rows
    k: int = K
    dev_median: float = 1.0     # median K-th neighbour distance of the dev renders
    threshold: float = np.inf   # QUANTILE of the dev renders' scores
    n_train: int = 0            # train views in the bank
    n_dev: int = 0              # dev renders the threshold was chosen on
    quantile: float = QUANTILE
    _index: object = field(default=None, repr=False, compare=False)   # prepare_index(bank)

    def index(self):
        """The bank prepared for the kNN (``prepare_index``), made on first use."""
        if self._index is None:
            self._index = prepare_index(self.bank)
        return self._index

    def to_bytes(self) -> bytes:
        import io
        buf = io.BytesIO()
        np.savez(buf, bank=np.asarray(self.bank, np.float32),
                 scalars=np.array([self.k, self.dev_median, self.threshold, self.n_train,
                                   self.n_dev, self.quantile, VERSION], np.float64),
                 settings=np.array(settings(), np.float64))
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> "Reference | None":
        """The cached reference, or None when absent, damaged, of another ``VERSION`` or built
        with other settings (``settings``: K, LAYER, the view caps, QUANTILE)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                scalars = z["scalars"]
                if scalars.shape != (7,) or int(scalars[-1]) != VERSION:
                    return None
                if z["settings"].tolist() != [float(v) for v in settings()]:
                    return None
                k, med, thr, n_train, n_dev, q, _ = scalars.tolist()
                bank = np.asarray(z["bank"], np.float32)
            if bank.ndim != 2 or len(bank) < 1 or not np.isfinite(bank).all():
                return None
            if not (np.isfinite(med) and med > 0 and np.isfinite(thr)):
                return None
            return cls(bank, int(k), med, thr, int(n_train), int(n_dev), q)
        except (OSError, ValueError, KeyError, IndexError):
            return None


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length (float32); an all-zero row stays zero (distance 1 to all)."""
    x = np.asarray(x, np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def knn_distance(bank: np.ndarray, feats: np.ndarray, k: int = K, index=None) -> np.ndarray:
    """Cosine distance of each row of ``feats`` to its ``k``-th nearest row of ``bank`` (unit
    rows), computed in blocks of ``BATCH`` rows; ``k`` is capped at the bank's size. ``index``:
    the bank prepared by ``prepare_index`` (a query passes its reference's, made once).

    In torch, on the network's own thread pool, not numpy's BLAS: the query calls this right
    after HBEONet's pass, and handing three rows to OpenBLAS's separate threads while torch's
    were still spinning cost 5 ms a query on 2 cores (20x the product itself; issue 40)."""
    import torch
    bank = np.asarray(bank, np.float32)
    if bank.ndim != 2 or not len(bank):
        raise FamiliarityError(f"an empty familiarity bank (shape {bank.shape})")
    q = unit_rows(feats)
    if q.ndim != 2 or q.shape[1] != bank.shape[1]:
        raise FamiliarityError(f"features of shape {q.shape} against a bank of {bank.shape[1]} "
                               f"features")
    k = int(min(max(k, 1), len(bank)))
    index = prepare_index(bank) if index is None else index
    qt = torch.from_numpy(q)
    out = np.empty(len(q), np.float64)
    with torch.inference_mode():
        for i in range(0, len(q), BATCH):
            d = 1.0 - qt[i:i + BATCH] @ index
            out[i:i + BATCH] = torch.topk(d, k, dim=1, largest=False).values[:, -1].numpy()
    return np.maximum(out, 0.0)


def prepare_index(bank: np.ndarray):
    """The bank as the kNN multiplies it: a (d, N) contiguous torch tensor. Made once per
    reference, it halves a query's kNN (a transposed view is copied on every product)."""
    import torch
    return torch.from_numpy(np.ascontiguousarray(np.asarray(bank, np.float32).T))


def score(ref: Reference, feats: np.ndarray) -> np.ndarray:
    """Familiarity score per image from its ``LAYER`` features (higher = less familiar; 1 = a
    typical dev render's); above ``ref.threshold``: unfamiliar."""
    return knn_distance(ref.bank, feats, ref.k, ref.index()) / max(ref.dev_median, 1e-12)


def fit_reference(bank_feats: np.ndarray, dev_feats: np.ndarray, k: int = K,
                  quantile: float = QUANTILE) -> Reference:
    """The reference from the train views' features (the bank) and the dev renders' (the median
    that scales the score to 1, and the ``quantile`` of their scores as the threshold)."""
    bank = unit_rows(bank_feats)
    if bank.ndim != 2 or len(bank) < 2:
        raise FamiliarityError(f"need at least 2 training views, got shape {bank.shape}")
    if not len(dev_feats):
        raise FamiliarityError("no dev renders to choose the familiarity threshold on")
    if not (np.isfinite(bank_feats).all() and np.isfinite(dev_feats).all()):
        raise FamiliarityError("non-finite HBEONet features (a conv stage of 1x1 pixels has no "
                               "spread): no familiarity reference for this network")
    ref = Reference(bank, int(k), 1.0, np.inf, len(bank), len(dev_feats), quantile)
    d = knn_distance(bank, dev_feats, ref.k)
    ref.dev_median = float(np.median(d))
    ref.threshold = float(np.quantile(score(ref, dev_feats), quantile, method="higher"))
    return ref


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
    """Squared Mahalanobis distance of each row of ``x``, divided by the dimension (the study's
    comparisons: the same features, or the predicted coefficients, under a Gaussian)."""
    c = np.asarray(x, np.float64) - mean
    return np.einsum("ni,ij,nj->n", c, precision, c) / c.shape[1]


def inputs(net, images):
    """HBEONet's input tensor for raw depth (N, H, W) or a list of 2-D depth images of any
    sizes (a query's), preprocessed as HBEONet's input."""
    import torch

    from training.object.hbeonet import _as_input
    from training.object.preprocess import preprocess_many
    cfg = net.config
    if isinstance(images, (list, tuple)):
        return torch.from_numpy(preprocess_many(images, cfg.image_size, cfg.margin, cfg.depth_scale))
    return _as_input(np.asarray(images, np.float32), cfg)


def features(net, images=None, x=None) -> list[np.ndarray]:
    """HBEONet's features at each of its layers (one (N, d) array per layer: after every conv
    stage the per-channel mean and standard deviation over the image, then the penultimate
    features its coefficient head reads; ``HBEONet.forward_features`` owns the definition), of
    raw depth ``images`` (see ``inputs``) or of already preprocessed inputs ``x``."""
    import torch
    if x is None:
        x = inputs(net, images)
    x = torch.as_tensor(x)
    device = next(net.parameters()).device
    batches = []
    with torch.inference_mode():
        for i in range(0, len(x), 256):
            batches.append([f.cpu().numpy() for f in net.forward_features(x[i:i + 256].to(device))[1]])
    if not batches:
        return []
    return [np.concatenate([b[j] for b in batches]).astype(np.float32)
            for j in range(len(batches[0]))]


def layer_features(net, images=None, x=None) -> np.ndarray:
    """The ``LAYER`` features the score reads, (N, d)."""
    return features(net, images, x)[LAYER]


def image_scores(ref: Reference, net, images) -> np.ndarray:
    """The familiarity score of each depth image (raw (N, H, W) or a list of 2-D images): the
    one call the query, the evaluation and the study make."""
    return score(ref, layer_features(net, images))


def spaced(rows: np.ndarray, limit: int) -> np.ndarray:
    """At most ``limit`` of ``rows``, evenly spaced (every object's views stay represented)."""
    if len(rows) > limit:
        rows = rows[np.linspace(0, len(rows) - 1, limit).round().astype(int)]
    return rows


def build_reference(net, data) -> Reference:
    """The reference of one class (``training.data.ClassData``) for its HBEONet ``net``: the
    train views' features as the bank, the dev renders' median and threshold."""
    train = spaced(data.views_of("train"), MAX_TRAIN_VIEWS)
    dev = spaced(data.views_of("dev"), MAX_DEV_VIEWS)
    if len(train) < 2:
        raise FamiliarityError(f"{data.class_name}: {len(train)} train views, at least 2 needed")
    if not len(dev):
        raise FamiliarityError(f"{data.class_name}: no dev renders to choose the familiarity "
                               f"threshold on")
    return fit_reference(features_of_rows(net, data.depth, train),
                         features_of_rows(net, data.depth, dev))


def features_of_rows(net, depth: np.ndarray, rows: np.ndarray, chunk: int = 1024) -> np.ndarray:
    """``layer_features`` of ``depth[rows]``, ``chunk`` images at a time (bounded memory: the
    bank's 16,384 renders would be gigabytes as float32 at once)."""
    out = [layer_features(net, np.asarray(depth[rows[i:i + chunk]], np.float32))
           for i in range(0, len(rows), chunk)]
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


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
    path = _cache_path(run, class_name)
    ref = Reference.from_file(path) if path.is_file() else None
    if ref is None:
        net = net if net is not None else run.hbeonet(class_name)
        ref = build_reference(net, run.class_data(class_name))
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, ref.to_bytes())
    return ref


@dataclass
class ShapeReference:
    """Full-view familiarity: how well the run's BEO subspace reconstructs a voxel grid.

    A full-view model reads a shape's BEO coefficients, which say nothing about what the
    subspace could not hold; a shape unlike the training objects is what the subspace
    reconstructs badly (issue 27.5's "BEO reconstruction error"). Score ``(1 - IoU) / median
    over the run's dev objects of (1 - IoU)``, threshold the ``QUANTILE`` of the dev objects'
    scores, as for images."""
    dev_median: float = 1.0
    threshold: float = np.inf
    n_dev: int = 0
    quantile: float = QUANTILE


def shape_scores(ref: ShapeReference, reconstruction_iou: np.ndarray) -> np.ndarray:
    """Familiarity of shapes from their reconstruction IoU (1 = a typical dev object's)."""
    return (1.0 - np.asarray(reconstruction_iou, np.float64)) / max(ref.dev_median, 1e-12)


def fit_shape_reference(dev_iou: np.ndarray, quantile: float = QUANTILE) -> ShapeReference:
    """The shape reference from the dev objects' reconstruction IoUs."""
    dev_iou = np.asarray(dev_iou, np.float64)
    if not len(dev_iou):
        raise FamiliarityError("no dev objects to choose the shape familiarity threshold on")
    ref = ShapeReference(float(np.median(1.0 - dev_iou)), np.inf, len(dev_iou), quantile)
    ref.threshold = float(np.quantile(shape_scores(ref, dev_iou), quantile, method="higher"))
    return ref


def shape_reference(run, class_name: str, reconstruction_iou, data=None) -> ShapeReference:
    """The shape reference of a run's class: its own snapshot's dev objects, their stored BEO
    coefficients reconstructed (``reconstruction_iou(beo, coefficients, voxels)``, the
    evaluation's batched IoU). ``data``: that snapshot's class data when already loaded."""
    from training.data import hold_out
    data = (run.class_data(class_name, max_views=1) if data is None
            else hold_out(data, run.config.holdout))
    dev = data.objects_in("dev")
    coeffs = run.coefficients(class_name)
    if len(coeffs) != len(data.object_ids):
        raise FamiliarityError(f"{class_name}: {len(coeffs)} stored coefficients for "
                               f"{len(data.object_ids)} objects of snapshot {run.snapshot_version}")
    return fit_shape_reference(reconstruction_iou(run.beo(class_name), coeffs[dev],
                                                  data.voxels[dev]))


def warning(class_name: str, score: float | None = None, threshold: float | None = None,
            reference=None) -> str:
    """The plain warning every surface (CLI, API, Ground page) shows for an unfamiliar image,
    with its score and the threshold when given and what the run was fitted on (``reference``:
    an ``evaluation.reference_set.ReferenceSet``, which owns the wording)."""
    from evaluation.reference_set import image_warning
    return image_warning(class_name, score, threshold, reference)
