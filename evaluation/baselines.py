"""Baselines scored in the same tables as the models, as pure functions over arrays.

* Nearest neighbour (the object-database approach the paper contrasts with): the training view
  closest to a query view stands for the query's object.
* Attribute-only matching: candidates ranked by how well the attributes predicted from the
  depth image agree with those predicted from the sentence.
* The label-fit yardstick: candidates ranked by how well their *true* binarized human ratings
  fit attribute probabilities predicted from the sentence (it knows the ratings, so it is a
  yardstick for the language side, not a competitor).
"""
from __future__ import annotations

import numpy as np

EPS = 1e-6


def nearest_neighbour(database: np.ndarray, queries: np.ndarray, batch: int = 512) -> np.ndarray:
    """Index of the database row closest (Euclidean) to each query row."""
    import torch
    db = torch.from_numpy(np.ascontiguousarray(database.reshape(len(database), -1),
                                               dtype=np.float32))
    q = np.ascontiguousarray(queries.reshape(len(queries), -1), dtype=np.float32)
    out = [torch.cdist(torch.from_numpy(q[i:i + batch]), db).argmin(dim=1).numpy()
           for i in range(0, len(q), batch)]
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def attribute_agreement(p_text: np.ndarray, p_objects: np.ndarray) -> np.ndarray:
    """Log-probability that sentence and object agree on every attribute.

    ``p_text`` (T, A), ``p_objects`` (T, C, A): per trial and candidate,
    sum_a log(p_t p_o + (1 - p_t)(1 - p_o)).
    """
    pt = np.clip(np.asarray(p_text, dtype=np.float64), EPS, 1 - EPS)[:, None, :]
    po = np.clip(np.asarray(p_objects, dtype=np.float64), EPS, 1 - EPS)
    return np.log(pt * po + (1 - pt) * (1 - po)).sum(axis=-1)


def label_fit(p_text: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Log-likelihood of each candidate's labels under the sentence's probabilities.

    ``p_text`` (T, A), ``labels`` (T, C, A) in [0, 1] or NaN (unknown: contributes nothing):
    sum_a y log p + (1 - y) log(1 - p). Binarized labels give the yardstick's fit; mean ratings
    rescaled to [0, 1] give the same fit without its ties.
    """
    pt = np.clip(np.asarray(p_text, dtype=np.float64), EPS, 1 - EPS)[:, None, :]
    y = np.asarray(labels, dtype=np.float64)
    ll = y * np.log(pt) + (1 - y) * np.log(1 - pt)
    return np.where(np.isnan(y), 0.0, ll).sum(axis=-1)
