"""A worker model: each worker's bias and reliability, estimated jointly with each object's true ratings.

The plain label (mean rating > 3) trusts every worker equally, so one worker who reads every
scale one point high, or clicks at random, moves every object they touch. This model is the
standard additive-bias, per-worker-noise model of crowd ratings (the continuous counterpart of
Dawid–Skene; Raykar et al., "Learning from crowds", JMLR 2010, §3 regression with annotator
precisions, plus a per-annotator bias as in Welinder & Perona 2010):

    rating(worker w, object o, attribute a) = t[o, a] + b[w] + e,   e ~ N(0, s[a]² · ν[w])

* t[o, a], the object's true rating, has a flat prior, so when every worker looks alike the
  estimate is exactly the plain mean (the public AMT data, see below, relies on that);
* b[w], the worker's bias, has a normal prior N(0, τ²) whose τ is estimated from the pool
  (empirical Bayes), so a worker seen on a few objects is shrunk toward no bias; the level is
  anchored by the rating-weighted *median* of the biases ("the typical rating comes from an
  unbiased worker"), which a minority of shifted workers cannot move, where a mean anchor would
  let 30 % of +1 workers shift every object by 0.3;
* ν[w], the worker's noise relative to the typical worker (1), has an inverse-gamma-like prior
  worth ``prior_ratings`` ratings at 1, so a spammer's uniform clicks end with a large ν and a
  small weight 1/ν; s[a] is how ambiguous the question is for everyone (per class and attribute).

The fit is coordinate ascent on the variational posterior (EM): t given (b, ν, s) is Gaussian in
closed form; b, ν, s, τ are then set from the expected residuals, including the posterior
variance of t. Each step is a few bincounts over the ratings, so a fit is linear in the number of
ratings and bounded by ``max_iter``.

Workers who rated fewer than ``min_objects`` objects, and the ``anonymous`` ids (the public AMT
release has no worker ids: every response is stored under one anonymous id), are not estimated:
they keep the typical worker's parameters (b = 0, ν = 1). A bias learned from one object cannot
be told from that object's own ratings, and one id standing for the whole crowd has no bias
relative to the crowd. On the public data every rating is such a coder, so the model returns the
plain mean (tests/test_worker_model.py checks that, label for label).

Pure: rating frames in, frames out; nothing here reads or writes the store.
"""
from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.special import ndtr

ANONYMOUS_WORKERS = ("amt:anonymous",)  # dataset.sources.amt stores every public response under it
SCALE = (1, 5)
MIN_OBJECTS = 3        # fewer rated objects: keep the typical worker's parameters
PRIOR_RATINGS = 10.0   # the noise prior weighs as much as this many ratings at the typical noise
MAX_ITER = 200
TOL = 1e-6             # stop when no estimated true rating moves by more than this
_MIN_TAU2 = 1e-4       # bias prior variance floor: a pool of identical workers still converges

# What a snapshot's labels binarize: the plain mean of the ratings, or this model's estimate.
LABEL_SOURCES = ("mean", "model")
MODEL_RULE = ("label = worker-model true rating > 3 (annotation.workers: rating = true + worker bias + "
              f"noise; bias prior N(0, tau^2) by empirical Bayes, median-anchored; workers on fewer than "
              f"{MIN_OBJECTS} objects and {', '.join(ANONYMOUS_WORKERS)} keep bias 0, noise 1)")


@dataclass(frozen=True)
class WorkerModel:
    """The fit: per object and attribute, per worker, per question, and how the fit went.

    ``objects``: object_id, attribute, n (ratings), raw_mean (the plain mean), mean (estimated
    true rating: the column `annotation.binarize.binarize` reads), sd (its posterior sd),
    p_above_3 (posterior probability that the true rating is above 3).
    ``workers``: worker_id, n_ratings, n_objects, estimated (False: typical parameters kept),
    bias (rating points; positive reads high), noise (sd relative to the typical worker, 1),
    reliability (1 / noise², the weight of the worker's ratings relative to the typical one).
    ``questions``: class (when the input has one), attribute, sd (the question's ambiguity, s).
    """

    objects: pd.DataFrame
    workers: pd.DataFrame
    questions: pd.DataFrame
    bias_prior_sd: float
    iterations: int
    converged: bool


def _check(ratings: pd.DataFrame, worker: str) -> None:
    missing = [c for c in ("object_id", worker, "attribute", "value") if c not in ratings.columns]
    if missing:
        raise ValueError(f"ratings lack column(s) {missing}; expected object_id, {worker}, attribute, value")
    if ratings.empty:
        raise ValueError("no ratings to fit a worker model to")
    for c in ("object_id", worker, "attribute", *(["class"] if "class" in ratings.columns else [])):
        if ratings[c].isna().any():
            row = int(np.flatnonzero(ratings[c].isna().to_numpy())[0])
            raise ValueError(f"ratings row {row}: {c} is missing")
    v = pd.to_numeric(ratings["value"], errors="coerce").to_numpy(dtype=float)
    bad = ~np.isfinite(v) | (v < SCALE[0]) | (v > SCALE[1])
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise ValueError(f"ratings row {row}: value {str(ratings['value'].iloc[row])} is not a rating "
                         f"on the {SCALE[0]}..{SCALE[1]} scale")


def _codes(df: pd.DataFrame, cols: list[str]) -> tuple[np.ndarray, pd.DataFrame]:
    """Integer code per row of the distinct ``cols`` combinations, and those combinations."""
    g = df.groupby(cols, sort=True)
    return g.ngroup().to_numpy(), g.size().reset_index()[cols]


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x, kind="stable")
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def fit_worker_model(ratings: pd.DataFrame, *, worker: str = "annotator_id",
                     anonymous: Collection[str] = ANONYMOUS_WORKERS, min_objects: int = MIN_OBJECTS,
                     prior_ratings: float = PRIOR_RATINGS, max_iter: int = MAX_ITER,
                     tol: float = TOL) -> WorkerModel:
    """Fit the model to (object_id, ``worker``, attribute, value[, class]) rows; see the module doc.

    Attribute names are only unique within a class (three classes ask about seats), so a
    ``class`` column, when present, keeps the questions' ambiguities apart; the true ratings are
    keyed by (object_id, attribute), an object being of one class.
    """
    _check(ratings, worker)
    if min_objects < 1 or prior_ratings <= 0 or max_iter < 1 or tol <= 0:
        raise ValueError("min_objects and max_iter must be positive integers, prior_ratings and tol positive")
    r = ratings["value"].to_numpy(dtype=float)
    pair_codes, pairs = _codes(ratings, ["object_id", "attribute"])
    q_cols = ["class", "attribute"] if "class" in ratings.columns else ["attribute"]
    q_codes, questions = _codes(ratings, q_cols)
    w_codes, worker_ids = pd.factorize(ratings[worker].astype(str))
    n_p, n_q, n_w = len(pairs), len(questions), len(worker_ids)

    n_ratings = np.bincount(w_codes, minlength=n_w).astype(float)
    n_objects = (pd.DataFrame({"w": w_codes, "o": ratings["object_id"].to_numpy()})
                 .drop_duplicates().groupby("w").size().reindex(range(n_w), fill_value=0).to_numpy())
    est = (n_objects >= min_objects) & ~np.isin(np.asarray(worker_ids, dtype=object), list(anonymous))

    n_q_ratings = np.bincount(q_codes, minlength=n_q).astype(float)
    b, nu = np.zeros(n_w), np.ones(n_w)
    # start s² at the within-pair spread (every worker typical), so the first t-step is the mean
    pair_mean = np.bincount(pair_codes, r, n_p) / np.bincount(pair_codes, minlength=n_p)
    s2 = np.maximum(np.bincount(q_codes, (r - pair_mean[pair_codes]) ** 2, n_q) / n_q_ratings, 1e-3)
    tau2 = _MIN_TAU2
    m = pair_mean
    converged, it = False, 0
    for it in range(1, max_iter + 1):
        prec = 1.0 / (s2[q_codes] * nu[w_codes])
        den = np.bincount(pair_codes, prec, n_p)
        m_new = np.bincount(pair_codes, prec * (r - b[w_codes]), n_p) / den
        v = 1.0 / den
        delta = float(np.max(np.abs(m_new - m)))
        m = m_new
        if delta < tol and it > 1:
            converged = True
            break
        e = r - m[pair_codes]
        # bias: the shrunk precision-weighted mean residual, then the median anchor
        bw_den = np.bincount(w_codes, prec, n_w) + 1.0 / tau2
        b = np.where(est, np.bincount(w_codes, prec * e, n_w) / bw_den, 0.0)
        if est.any():
            b = np.where(est, b - _weighted_median(b[est], n_ratings[est]), 0.0)
            tau2 = max(float(np.mean(b[est] ** 2 + 1.0 / bw_den[est])), _MIN_TAU2)
        sq = (e - b[w_codes]) ** 2 + v[pair_codes]          # expected squared residual
        nu = np.where(est, (np.bincount(w_codes, sq / s2[q_codes], n_w) + prior_ratings)
                      / (n_ratings + prior_ratings), 1.0)
        s2 = np.maximum(np.bincount(q_codes, sq / nu[w_codes], n_q) / n_q_ratings, 1e-3)

    sd = np.sqrt(v)
    objects = pairs.copy()
    objects["n"] = np.bincount(pair_codes, minlength=n_p)
    objects["raw_mean"] = pair_mean
    objects["mean"] = m
    objects["sd"] = sd
    objects["p_above_3"] = ndtr((m - 3.0) / sd)
    workers = pd.DataFrame({"worker_id": np.asarray(worker_ids, dtype=object),
                            "n_ratings": n_ratings.astype(int), "n_objects": n_objects.astype(int),
                            "estimated": est, "bias": b, "noise": np.sqrt(nu), "reliability": 1.0 / nu})
    qs = questions.copy()
    qs["sd"] = np.sqrt(s2)
    return WorkerModel(objects=objects.sort_values(["object_id", "attribute"], ignore_index=True),
                       workers=workers.sort_values("worker_id", ignore_index=True),
                       questions=qs.sort_values(q_cols, ignore_index=True),
                       bias_prior_sd=float(np.sqrt(tau2)), iterations=it, converged=converged)


MIN_RELIABILITY = 0.3  # a weight under 0.3 of the typical worker's: noise about twice theirs or more
MAX_ABS_BIAS = 0.5     # half a scale point off the crowd on every question


def flag_workers(workers: pd.DataFrame, *, min_reliability: float = MIN_RELIABILITY,
                 max_abs_bias: float = MAX_ABS_BIAS) -> pd.DataFrame:
    """``WorkerModel.workers`` with a ``flag`` column: why a curator should look at a worker, or "".

    Only estimated workers are flagged. Like annotation.quality's and annotation.gold's flags
    this decides nothing: a careful worker with an unusual reading of the scale is worth a talk,
    not a ban, and the model already weighs and corrects them.
    """
    out = workers.copy()
    low = out["estimated"] & (out["reliability"] < min_reliability)
    off = out["estimated"] & (out["bias"].abs() >= max_abs_bias)
    out["flag"] = [("; ".join(r for r, on in ((f"ratings weigh {rel:.2f} of a typical worker's", lo),
                                             (f"reads {b:+.2f} points off the crowd", of)) if on))
                   for rel, b, lo, of in zip(out["reliability"], out["bias"], low, off)]
    return out
