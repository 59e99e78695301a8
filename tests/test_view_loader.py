"""Streamed depth views (training.loader): the same batches as in memory, reads bounded by what
is asked for, one class resident at a time (issue 35.1)."""
from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch

from dataset import snapshot
from training.config import HBEONetConfig
from training.loader import (ArrayViews, DepthViews, Preprocess, Preprocessing, Selection,
                             ViewCache, stream_inputs)
from training.object.hbeonet import fit_hbeonet, predict
from training.object.preprocess import preprocess_depth

SMALL = dict(image_size=16, conv_widths=(4, 8), fc_sizes=(16,), num_threads=1, progress=False,
             device="cpu", max_epochs=3, batch_size=8, patience=5)


@pytest.fixture(scope="module")
def couch(tiny_demo):
    from training.data import load_class
    store, _ = tiny_demo
    return load_class(snapshot.load("demo-v1", store), "couch")


def test_load_class_reads_no_depth_and_indexing_reads_only_the_objects_asked(couch):
    views = couch.depth
    assert isinstance(views, DepthViews)
    start = views.blobs_read   # has_intrinsics reads the first object's blob, nothing else
    assert start <= 1
    rows = np.flatnonzero(couch.view_object == 3)[[2, 0]]
    got = views[rows]
    assert got.dtype == np.float16 and got.shape == (2,) + views.image_shape
    blob = couch.depth.snap.depth_views(couch.object_ids[3], dtype=np.float16)["depth"]
    local = rows - views.starts[3]
    assert np.array_equal(got, blob[local])
    assert views.blobs_read - start <= 1


def test_streamed_inputs_equal_the_whole_set_preprocessed(couch):
    views = couch.depth
    whole = preprocess_depth(np.asarray(views), 16)
    rows = np.arange(len(views))
    for workers in (0, 2):
        got = np.concatenate(list(stream_inputs(views, Preprocess(16), rows, 7, workers)))
        assert np.array_equal(got, whole)
    odd = np.array([9, 3, 3, len(views) - 1, 0])
    assert np.array_equal(np.concatenate(list(stream_inputs(views, Preprocess(16), odd, 2))),
                          whole[odd])


def test_cache_batches_are_the_in_memory_inputs_bit_for_bit(couch, tmp_path):
    views = couch.depth
    rows = couch.views_of("train")
    whole = preprocess_depth(views[rows], 16)
    with ViewCache(views, rows, Preprocessing(size=16), tmp_path) as cache:
        perm = np.random.default_rng(0).permutation(len(rows))
        x, fell = cache.batch(perm[:13])
        assert fell == 0 and np.array_equal(x, whole[perm[:13]])
        # an epoch's batches cover every view once: the same multiset as the in-memory set
        seen = np.concatenate([cache.batch(perm[i:i + 8])[0] for i in range(0, len(perm), 8)])
        assert np.array_equal(seen, whole[perm])
        assert cache.path.stat().st_size == len(rows) * (16 * 16 * 2 + 4)
    assert not cache.path.exists()   # deleted on close


def test_streamed_fit_gives_the_in_memory_fit_exactly(couch, tmp_path):
    """Same seed -> same permutation -> same batches, read from the cache: the same losses and
    weights, bit for bit, as the whole training set preprocessed into memory."""
    views = couch.depth
    tr, dv = couch.views_of("train"), couch.views_of("dev")
    rng = np.random.default_rng(1)
    coeffs = rng.normal(size=(len(couch.object_ids), 4)).astype(np.float32)
    cfg = HBEONetConfig(**SMALL)
    y_tr, y_dv = coeffs[couch.view_object[tr]], coeffs[couch.view_object[dv]]
    m_mem, h_mem = fit_hbeonet(cfg, views[tr], y_tr, views[dv], y_dv, log=None)
    m_str, h_str = fit_hbeonet(cfg, Selection(views, tr), y_tr, Selection(views, dv), y_dv,
                               log=None, cache_dir=tmp_path / "cache")
    assert h_mem["train_loss"] == h_str["train_loss"]
    assert h_mem["dev_loss"] == h_str["dev_loss"]
    for (k, a), b in zip(m_mem.state_dict().items(), m_str.state_dict().values()):
        assert torch.equal(a, b), k
    assert not list((tmp_path / "cache").iterdir())   # the caches are gone
    # prediction streamed from the blobs equals prediction of the arrays
    assert np.array_equal(predict(m_mem, np.asarray(views)), predict(m_mem, views))


def test_sensor_noise_streamed_equals_in_memory(couch, tmp_path):
    views, k = couch.depth, couch.intrinsics
    tr = couch.views_of("train", per_object=3)
    coeffs = np.random.default_rng(2).normal(size=(len(couch.object_ids), 3)).astype(np.float32)
    cfg = HBEONetConfig(**{**SMALL, "max_epochs": 2}, sensor_noise="kinect_v1")
    y = coeffs[couch.view_object[tr]]
    m1, h1 = fit_hbeonet(cfg, views[tr], y, views[tr], y, log=None, train_intrinsics=k[tr],
                         dev_intrinsics=k[tr])
    m2, h2 = fit_hbeonet(cfg, Selection(views, tr), y, Selection(views, tr), y, log=None,
                         cache_dir=tmp_path)
    assert h1["train_loss"] == h2["train_loss"] and h1["dev_loss"] == h2["dev_loss"]
    assert h1["sensor_fallbacks"] == h2["sensor_fallbacks"]


def test_max_views_reads_fewer_views(tiny_demo, tmp_path):
    """Drawing 2 views per object reads 2 per training object, and no blob of another split."""
    from training.data import load_class
    store, _ = tiny_demo
    counts = {}
    for per in (0, 2):
        data = load_class(snapshot.load("demo-v1", store), "couch")
        views = data.depth
        before_blobs, before_views = views.blobs_read, views.views_read
        rows = data.views_of("train", per_object=per)
        ViewCache(views, rows, Preprocessing(size=16), tmp_path).close()
        counts[per] = (views.blobs_read - before_blobs, views.views_read - before_views)
    n_train = len(data.objects_in("train"))
    per_object = int(np.bincount(data.view_object)[0])
    assert per_object > 2
    assert counts[2][1] == 2 * n_train < counts[0][1] == per_object * n_train
    assert counts[0][0] <= n_train and counts[2][0] <= n_train   # train objects' blobs only


def test_array_views_need_sorted_objects():
    with pytest.raises(ValueError, match="sorted by object"):
        ArrayViews(np.zeros((3, 4, 4), np.float16), np.array([1, 0, 1]))


def test_one_class_resident_at_a_time(tiny_demo, monkeypatch, tmp_path):
    """The run drops a class's data before it loads the next one."""
    import shutil

    import training.run as R
    from dataset.core.store import Store
    from training import config as C
    store = Store(shutil.copytree(tiny_demo[0].root, tmp_path / "store"))
    loaded, alive_at_load = [], []
    real = R._load

    def watch(snap, cls, log, holdout=()):
        gc.collect()
        alive_at_load.append(sum(r() is not None for r in loaded))
        data = real(snap, cls, log, holdout)
        loaded.append(weakref.ref(data))
        return data

    monkeypatch.setattr(R, "_load", watch)
    monkeypatch.setattr(R.ClassTraining, "run", lambda self: {})
    cfg = C.resolve("demo", None, {"snapshot": "demo-v1", "classes": ["couch", "car"]})
    R.train(cfg, snapshot.load("demo-v1", store), log=lambda _: None)
    assert len(loaded) == 2 and alive_at_load == [0, 0]


def test_monolithic_inputs_streamed_equal_in_memory(couch, tmp_path):
    """The monolithic CNN reading its images per batch from a cache trains as on the arrays."""
    from training.language.fit import grounding_data
    from training.language.joint import GroundingModel
    from training.loader import CachedInputs
    views = couch.depth
    rows = couch.views_of("train", per_object=3)
    cnn = HBEONetConfig(image_size=16, conv_widths=(4, 8), fc_sizes=(16,))
    histories = []
    with ViewCache(views, rows, Preprocessing(size=16), tmp_path) as cache:
        for inputs in (preprocess_depth(views[rows], 16), CachedInputs(cache)):
            d = grounding_data(couch, "train", inputs, couch.view_object[rows])
            m = GroundingModel(object_input="image", cnn=cnn, max_epochs=2, progress=False,
                               random_state=0).fit(d, d)
            histories.append((m.history_["train_loss"], m.history_["dev_loss"]))
    assert histories[0] == histories[1]


def test_per_object_targets_train_like_per_view_ones(couch, tmp_path, monkeypatch):
    """Targets kept per object (what a class of millions of views needs) give the per-view fit:
    exactly below ``RESIDENT_TARGETS``, within float rounding of the statistics above it."""
    import training.object.hbeonet as H
    views = couch.depth
    tr = couch.views_of("train", per_object=4)
    coeffs = np.random.default_rng(3).normal(size=(len(couch.object_ids), 4)).astype(np.float32)
    cfg = HBEONetConfig(**{**SMALL, "max_epochs": 2})
    per_view = fit_hbeonet(cfg, views[tr], coeffs[couch.view_object[tr]], log=None)[1]
    small = fit_hbeonet(cfg, Selection(views, tr), H.ObjectTargets(coeffs, couch.view_object[tr]),
                        log=None, cache_dir=tmp_path)[1]
    assert small["train_loss"] == per_view["train_loss"]
    monkeypatch.setattr(H, "RESIDENT_TARGETS", 0)
    large = fit_hbeonet(cfg, Selection(views, tr), H.ObjectTargets(coeffs, couch.view_object[tr]),
                        log=None, cache_dir=tmp_path)[1]
    assert np.allclose(large["train_loss"], per_view["train_loss"], rtol=1e-4)
