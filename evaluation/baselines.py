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


def nearest_neighbour(database, queries: np.ndarray, batch: int = 512) -> np.ndarray:
    """Index of the database row closest (Euclidean) to each query row (the first on a tie).

    ``database`` is an array, or an iterable of arrays that are its rows in order: a streamed
    database (``training.loader.stream_inputs``) is searched one chunk at a time, keeping only
    each query's best distance so far, so memory stays bounded whatever its size. A 600-view
    class's training views are 525,000 images (17 GB preprocessed); held whole, they killed the
    evaluation for memory.
    """
    import torch
    if len(queries) == 0:
        return np.zeros(0, np.int64)
    q = torch.from_numpy(np.ascontiguousarray(queries.reshape(len(queries), -1), dtype=np.float32))
    best = torch.full((len(q),), float("inf"))
    where = torch.zeros(len(q), dtype=torch.int64)
    chunks = [database] if isinstance(database, np.ndarray) else database
    offset = 0
    for chunk in chunks:
        if len(chunk) == 0:
            continue
        db = torch.from_numpy(np.ascontiguousarray(chunk.reshape(len(chunk), -1),
                                                   dtype=np.float32))
        for i in range(0, len(q), batch):
            d, j = torch.cdist(q[i:i + batch], db).min(dim=1)
            better = d < best[i:i + batch]   # strictly: an earlier row keeps a tie
            best[i:i + batch] = torch.where(better, d, best[i:i + batch])
            where[i:i + batch] = torch.where(better, j + offset, where[i:i + batch])
        offset += len(db)
    if offset == 0:
        raise ValueError("nearest_neighbour: the database is empty")
    return where.numpy()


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
