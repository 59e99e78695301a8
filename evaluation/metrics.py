"""Every score the project reports, as pure functions over arrays: one home, one of each.

* Shapes: explained variance of a subspace and voxel IoU (the only IoU in the project). Both
  work with any fitted transformer with ``transform`` / ``inverse_transform`` (VBPCA, or
  scikit-learn's PCA as a baseline), so subspaces are compared by what they reconstruct.
* Retrieval: top-k accuracy among candidates, with Wilson 95% intervals (scipy's), or, where
  trials share objects (the real probe: every pair of a few real objects), a cluster bootstrap
  over objects, since Wilson's interval assumes independent trials.
* Attributes: weighted and positive-class F1 (scikit-learn's).

Nothing here imports from ``training``: evaluation scores what training produced.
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


def iou(a, b) -> float:
    """IoU of two boolean grids of the same shape (1.0 when both are empty)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"shape mismatch {a.shape} vs {b.shape}")
    return float(voxel_iou(a.reshape(1, -1), b.reshape(1, -1).astype(bool))[0])


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (NaN, NaN when n == 0)."""
    from scipy.stats import binomtest
    if n == 0:
        return float("nan"), float("nan")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence,
                                                          method="wilson")
    return float(ci.low), float(ci.high)


def topk_hits(scores, target_index, k: int, ties: str = "against",
              rng: np.random.Generator | None = None) -> np.ndarray:
    """Per trial: is the target among the k highest scores?

    ``scores`` is (trials, candidates). ``ties`` says how candidates scoring exactly the target's
    score rank: ``"against"`` (the default) puts the target below them, so a scorer that says
    nothing (all equal) gets no credit rather than all of it; ``"random"`` puts it at a uniformly
    drawn place among them (``rng``), the fair rule for scorers with few distinct values, such
    as a fit of binary labels; ``"for"`` puts it above them (optimistic: it reproduces figures
    computed as ``score[target] >= max(score)``).
    """
    s = np.asarray(scores, dtype=np.float64)
    t = np.asarray(target_index, dtype=np.int64)
    if s.ndim != 2 or len(s) != len(t):
        raise ValueError(f"scores must be (trials, candidates) matching {len(t)} targets, "
                         f"got {s.shape}")
    own = s[np.arange(len(s)), t]
    above = (s > own[:, None]).sum(axis=1)
    tied = (s == own[:, None]).sum(axis=1) - 1
    if ties == "against":
        return above + tied < k
    if ties == "for":
        return above < k
    if ties == "random":
        if rng is None:
            raise ValueError("ties='random' needs rng")
        return above + rng.integers(0, tied + 1) < k
    raise ValueError(f"ties must be 'against', 'random' or 'for', got {ties!r}")


def cluster_bootstrap(hits, clusters, n_boot: int = 2000, confidence: float = 0.95,
                      seed: int = 0) -> tuple[float, float]:
    """Percentile interval of the mean of ``hits`` when trials share objects.

    ``clusters`` is (T,) or (T, C): the object(s) each trial depends on (its target, or all
    its candidates). Objects are resampled with replacement; a trial counts as often as the
    product of its objects' multiplicities (the multiway "pigeonhole" bootstrap, Owen 2007), so
    a trial whose object was drawn twice counts twice and one whose object was not drawn does
    not count. With one object per trial and every object in one trial this is the ordinary
    bootstrap; with many trials per object the interval widens to what the number of objects,
    not of trials, supports. Deterministic for a ``seed``; (NaN, NaN) without trials.
    """
    h = np.asarray(hits, dtype=np.float64).ravel()
    c = np.asarray(clusters)
    c = c.reshape(len(c), -1 if len(c) else 1) if c.ndim else c.reshape(1, 1)
    if len(c) != len(h):
        raise ValueError(f"{len(c)} cluster rows for {len(h)} trials")
    if h.size == 0:
        return float("nan"), float("nan")
    _, codes = np.unique(c.ravel(), return_inverse=True)
    codes = codes.reshape(c.shape)
    n_obj = int(codes.max()) + 1
    # A trial's weight depends only on its set of objects: sum hits per set once (13 real cars
    # make 8,580 probe trials but 858 sets), then weigh the sets.
    sets, inverse = np.unique(np.sort(codes, axis=1), axis=0, return_inverse=True)
    inverse = inverse.ravel()
    set_hits = np.bincount(inverse, weights=h, minlength=len(sets))
    set_trials = np.bincount(inverse, minlength=len(sets)).astype(np.float64)
    rng = np.random.default_rng(seed)
    stats = []
    batch = int(max(1, min(100, 2**24 // sets.size)))   # bounds memory at ~128 MiB a batch
    for start in range(0, n_boot, batch):
        b = min(batch, n_boot - start)
        counts = rng.multinomial(n_obj, np.full(n_obj, 1.0 / n_obj), size=b).astype(np.float64)
        w = np.prod(counts[:, sets], axis=2)             # (b, sets)
        total = w @ set_trials
        ok = total > 0
        stats.append((w[ok] @ set_hits) / total[ok])
    stats = np.concatenate(stats)
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(low), float(high)


def accuracy_with_ci(hits, clusters=None, seed: int = 0) -> dict:
    """Mean of boolean hits with its 95% interval and n: Wilson's, or with ``clusters`` (the
    objects each trial depends on) the cluster bootstrap over objects."""
    h = np.asarray(hits, dtype=bool)
    if clusters is None:
        low, high = wilson_interval(int(h.sum()), h.size)
    else:
        low, high = cluster_bootstrap(h, clusters, seed=seed)
    return {"value": float(h.mean()) if h.size else float("nan"), "ci_low": low,
            "ci_high": high, "n": int(h.size)}


def attribute_f1(y_true, y_pred) -> dict:
    """F1 of binary attribute predictions: weighted over both labels, and of the positive class.

    The paper's Table I reports one F1 per attribute; which average it used is not stated, so
    both are given. Degenerate cases (one label only) score 0 for the missing class, as
    scikit-learn does with ``zero_division=0``.
    """
    from sklearn.metrics import f1_score
    yt, yp = np.asarray(y_true).astype(int), np.asarray(y_pred).astype(int)
    return {"f1_weighted": float(f1_score(yt, yp, average="weighted", zero_division=0)),
            "f1_positive": float(f1_score(yt, yp, average="binary", zero_division=0)),
            "n": int(yt.size)}
