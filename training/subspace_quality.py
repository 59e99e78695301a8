"""How well a learned object subspace represents shapes: variance explained and voxel IoU.

Both work with any fitted transformer that has ``transform`` / ``inverse_transform`` (VBPCA, or
scikit-learn's PCA as a baseline), so subspaces are compared by what they reconstruct rather than
by their parameterisation.
"""
from __future__ import annotations

import numpy as np


def explained_variance(model, X, *, batch_size: int = 64) -> float:
    """1 - ||X - X_hat||^2 / ||X - mean(X)||^2, with X_hat = model's projection-reconstruction.

    The denominator uses the evaluated set's own mean, so on held-out data this is the fraction
    of that set's variance the subspace keeps, comparable across models that centre (PCA) and
    models that carry the mean in their basis (the BEO projection). Rows are processed in
    batches so a D = 64^3 evaluation set never needs a second full-size copy.
    """
    X = np.asarray(X)
    if X.ndim != 2 or X.shape[0] < 2:
        raise ValueError("X must be 2-D with at least two rows.")
    mean = X.mean(axis=0, dtype=np.float64)
    residual = total = 0.0
    for s in range(0, X.shape[0], batch_size):
        block = X[s:s + batch_size]
        recon = model.inverse_transform(model.transform(block))
        residual += float(np.sum(np.square(block - recon), dtype=np.float64))
        total += float(np.sum(np.square(block - mean), dtype=np.float64))
    if total == 0.0:
        raise ValueError("X has no variance.")
    return 1.0 - residual / total


def voxel_iou(true_bool, reconstructed_float, threshold: float = 0.5) -> np.ndarray:
    """Per-object intersection-over-union of the thresholded reconstruction with the truth.

    The first axis indexes objects and the rest are voxels (any grid shape); a 1-D input is one
    object. An object empty in both is scored 1, since the reconstruction is then exact.
    """
    truth = np.asarray(true_bool).astype(bool, copy=False)
    recon = np.asarray(reconstructed_float)
    if truth.shape != recon.shape:
        raise ValueError(f"shape mismatch: {truth.shape} vs {recon.shape}")
    if truth.ndim == 1:
        truth, recon = truth[None], recon[None]
    truth = truth.reshape(len(truth), -1)
    pred = recon.reshape(len(recon), -1) > threshold
    inter = np.count_nonzero(truth & pred, axis=1)
    union = np.count_nonzero(truth | pred, axis=1)
    return np.where(union == 0, 1.0, inter / np.maximum(union, 1))
