"""Issue 40's fast paths of the query, each against the plain computation it replaces: the gap
statistic's dense shortcut, images of one size preprocessed together, the kNN in torch."""
from __future__ import annotations

import numpy as np
import pytest

from evaluation import familiarity as F
from evaluation.ground import _gaps
from training.object.preprocess import preprocess_depth, preprocess_many


def _gaps_listed(points: np.ndarray) -> tuple[int, int]:
    """The statistic as it was computed before: every gap listed, then its upper quartile."""
    out = []
    for p in (points, points.T):
        cols, rows = np.nonzero(p.T)
        g = np.diff(rows)[np.diff(cols) == 0]
        out.append(int(np.ceil(np.percentile(g, 75))) if len(g) else 1)
    return out[0], out[1]


def test_the_dense_shortcut_gives_the_listed_gaps():
    rng = np.random.default_rng(0)
    for trial in range(4000):
        h, w = rng.integers(1, 40, 2)
        kind = trial % 4
        if kind == 0:                                  # random density
            p = rng.random((h, w)) < rng.random()
        elif kind == 1:                                # LiDAR-like scan lines
            p = np.zeros((h, w), bool)
            p[::rng.integers(1, 6)] = True
            p &= rng.random((h, w)) < 0.9
        elif kind == 2:                                # dense with holes
            p = rng.random((h, w)) > 0.05
        else:                                          # a single pixel
            p = np.zeros((h, w), bool)
            p[rng.integers(0, h), rng.integers(0, w)] = True
        assert _gaps(p) == _gaps_listed(p), p.astype(int)
    lidar = np.zeros((60, 80), bool)
    lidar[::4, 10:70] = True
    assert _gaps(lidar) == (4, 1)


def test_images_of_one_size_are_preprocessed_together_as_each_alone():
    rng = np.random.default_rng(1)
    images = []
    for h, w in [(40, 40), (30, 50), (40, 40), (64, 48), (30, 50)]:
        d = np.zeros((h, w), np.float32)
        d[5:h - 5, 7:w - 3] = 1 + rng.random((h - 10, w - 10)).astype(np.float32)
        images.append(d)
    want = np.concatenate([preprocess_depth(d, 32, 0.05, 0.5) for d in images])
    np.testing.assert_array_equal(preprocess_many(images, 32, 0.05, 0.5), want)
    assert preprocess_many([], 32).shape == (0, 2, 32, 32)
    images[2] = np.zeros((40, 40), np.float32)        # an empty one: the single image's error
    with pytest.raises(ValueError, match="has no object pixels"):
        preprocess_many(images, 32)


def test_knn_in_torch_is_the_numpy_knn():
    rng = np.random.default_rng(2)
    bank = F.unit_rows(rng.normal(size=(700, 24)))
    q = rng.normal(size=(1100, 24))                    # more than one BATCH of rows
    d = 1.0 - F.unit_rows(q).astype(np.float64) @ bank.T.astype(np.float64)
    for k in (1, 5, 700, 900):
        want = np.maximum(np.sort(d, axis=1)[:, min(k, 700) - 1], 0.0)
        np.testing.assert_allclose(F.knn_distance(bank, q, k), want, atol=2e-6)
