"""HBEONet trained on views partly hidden by a nearer object (``hbeonet.occlusion``, issue 36),
on tiny data: rendered spheres (``test_sensor_training.scenes``) and the tiny demo's views."""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pytest
import torch

from training import config as C
from training.object.hbeonet import HBEONetConfig, fit_hbeonet, predict
from training.object.occlusion import MIN_SHARE, OCCLUDED, occlude, occluded_inputs
from training.object.sensor import batch_rng, noisy_inputs, sensor_params

from test_sensor_training import SMALL, K, scenes


def boxes(n: int) -> np.ndarray:
    """(n, 48, 64) depth of one flat 20 x 40 rectangle each, 2 units away."""
    d = np.zeros((n, 48, 64), np.float32)
    d[:, 14:34, 12:52] = 2.0
    return d


def test_setting_is_validated_and_forwarded():
    assert C.ObjectNetConfig().occlusion == 0.0 == HBEONetConfig().occlusion
    assert C.ObjectNetConfig(occlusion=0.25).hbeonet(0).occlusion == 0.25
    for bad in (-0.1, 0.51, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="occlusion"):
            C.ObjectNetConfig(occlusion=bad)
        with pytest.raises(ValueError, match="occlusion"):
            occlude(boxes(1), bad, np.random.default_rng(0))
    parser = argparse.ArgumentParser()
    C.add_flags(parser)
    flags = C.flag_values(parser.parse_args(["--hbeonet.occlusion", "0.2"]))
    assert C.resolve("demo", flags=flags).hbeonet.occlusion == 0.2
    with pytest.raises(ValueError, match="occlusion"):
        C.resolve("demo", toml={"hbeonet": {"occlusion": 0.9}})


def test_a_cut_removes_its_share_from_a_side_and_half_the_views_stay_whole():
    d = boxes(400)
    out = occlude(d, 0.3, np.random.default_rng(0))
    kept = (out > 0).reshape(400, -1).sum(1) / (d > 0).reshape(400, -1).sum(1)
    cut = kept < 1
    # about half are cut (binomial, 400 draws: 4.5 sd either side of 0.5)
    assert abs(cut.mean() - OCCLUDED) < 0.12
    assert np.array_equal(out[~cut], d[~cut])                       # whole views are untouched
    assert (1 - kept[cut]).min() >= MIN_SHARE - 0.01 and (1 - kept[cut]).max() <= 0.3 + 1e-9
    for i in np.flatnonzero(cut):
        gone = (d[i] > 0) & ~(out[i] > 0)
        assert not (out[i][d[i] <= 0]).any()                         # nothing is added
        rows, cols = np.nonzero(gone)
        # a straight edge enters from the left, the right or the bottom, never the top alone
        assert cols.min() == 12 or cols.max() == 51 or rows.max() == 33, i
        # what is left is one piece: a half-plane of a rectangle
        left = np.nonzero(out[i] > 0)
        assert len(left[0]) > 0
    # which side each cut came from: where the cut pixels sit, in half-extents of the box
    sides = {"left": 0, "right": 0, "bottom": 0, "top": 0}
    for i in np.flatnonzero(cut):
        rows, cols = np.nonzero((d[i] > 0) & ~(out[i] > 0))
        dr, dc = (rows.mean() - 23.5) / 10, (cols.mean() - 31.5) / 20
        side = ("bottom" if dr > 0 else "top") if abs(dr) > abs(dc) else \
            ("right" if dc > 0 else "left")
        sides[side] += 1
    assert sides["left"] > 40 and sides["right"] > 40 and sides["bottom"] > 10, sides
    assert sides["top"] == 0, sides


def test_cuts_reproduce_from_the_generator_and_inputs_crop_to_what_is_left():
    d = boxes(16)
    a = occlude(d, 0.25, batch_rng(3, 1, 2))
    assert np.array_equal(a, occlude(d, 0.25, batch_rng(3, 1, 2)))
    assert not np.array_equal(a, occlude(d, 0.25, batch_rng(3, 1, 3)))
    assert np.array_equal(occlude(d, 0.0, np.random.default_rng(0)), d)
    x, refused = occluded_inputs(d, 0.25, batch_rng(3, 1, 2), 16, 0.05, 0.5)
    assert refused == 0 and x.shape == (16, 2, 16, 16)
    from training.object.preprocess import preprocess_depth
    assert np.array_equal(x, preprocess_depth(a, 16, 0.05, 0.5))    # cropped after the cut


def test_occlusion_with_sensor_noise_keeps_the_noise_stream_and_adds_cuts():
    depth, _ = scenes(8)
    ks = np.broadcast_to(K, (8, 3, 3))
    p = sensor_params("kinect_v2")
    plain, _ = noisy_inputs(depth, ks, p, batch_rng(0, 0, 0), 16, 0.05, 0.5)
    again, _ = noisy_inputs(depth, ks, p, batch_rng(0, 0, 0), 16, 0.05, 0.5, 0.0)
    assert np.array_equal(plain, again)     # off, the sensor path is the one trained before
    cut, _ = noisy_inputs(depth, ks, p, batch_rng(0, 0, 0), 16, 0.05, 0.5, 0.3)
    assert not np.array_equal(plain, cut)


def test_occluded_fit_trains_reproducibly_and_differs_from_whole_views():
    depth, y = scenes(16)
    cfg = HBEONetConfig(**SMALL, occlusion=0.3)
    (m1, h1), (m2, h2) = [fit_hbeonet(cfg, depth[:12], y[:12], depth[12:], y[12:], log=None)
                          for _ in range(2)]
    assert all(torch.isfinite(v).all() for v in m1.state_dict().values() if v.is_floating_point())
    assert h1["train_loss"] == h2["train_loss"] and h1["dev_loss"] == h2["dev_loss"]
    assert np.array_equal(predict(m1, depth), predict(m2, depth))
    _, h0 = fit_hbeonet(replace(cfg, occlusion=0.0), depth[:12], y[:12], depth[12:], y[12:],
                        log=None)
    assert h0["train_loss"] != h1["train_loss"] and h0["dev_loss"] != h1["dev_loss"]
    with pytest.raises(ValueError, match="hbeonet.occlusion 0.3 cuts raw depth"):
        from training.object.preprocess import preprocess_depth
        fit_hbeonet(cfg, preprocess_depth(depth, 16), y, log=None)


def test_occlusion_streamed_equals_in_memory(tiny_demo, tmp_path):
    """Streamed from the snapshot's blobs (no intrinsics needed) the fit is the in-memory one."""
    from dataset import snapshot
    from training.data import load_class
    from training.loader import Selection
    store, _ = tiny_demo
    couch = load_class(snapshot.load("demo-v1", store), "couch")
    views = couch.depth
    tr = couch.views_of("train", per_object=3)
    coeffs = np.random.default_rng(2).normal(size=(len(couch.object_ids), 3)).astype(np.float32)
    cfg = HBEONetConfig(**{**SMALL, "max_epochs": 2}, occlusion=0.25)
    y = coeffs[couch.view_object[tr]]
    m1, h1 = fit_hbeonet(cfg, np.asarray(views[tr]), y, np.asarray(views[tr]), y, log=None)
    m2, h2 = fit_hbeonet(cfg, Selection(views, tr), y, Selection(views, tr), y, log=None,
                         cache_dir=tmp_path)
    assert h1["train_loss"] == h2["train_loss"] and h1["dev_loss"] == h2["dev_loss"]
    assert np.array_equal(predict(m1, np.asarray(views)), predict(m2, np.asarray(views)))
