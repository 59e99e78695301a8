"""`hbeonet.max_steps`: a budget of gradient steps for HBEONet (issue 35.7), so runs that see
different numbers of views per object compare at equal work. One source of defaults
(``HBEONetConfig``), checked like every setting, in the stage's fingerprint."""
from __future__ import annotations

import numpy as np
import pytest

from training import config as C
from training.config import HBEONetConfig
from training.object.hbeonet import fit_hbeonet

SMALL = dict(image_size=16, conv_widths=(4,), fc_sizes=(8,), num_threads=1, progress=False,
             device="cpu", batch_size=16, patience=100)


def _data(n: int = 48):
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[:32, :32]
    depth = np.zeros((n, 32, 32), np.float32)
    for i in range(n):
        depth[i][(yy - 16) ** 2 + (xx - 16) ** 2 < (5 + i % 7) ** 2] = 2.5
    return depth, rng.normal(size=(n, 3)).astype(np.float32)


def test_the_budget_stops_the_fit_after_that_many_steps_part_way_through_an_epoch():
    depth, y = _data()   # 48 views, batches of 16: 3 steps an epoch
    _, hist = fit_hbeonet(HBEONetConfig(**SMALL, max_epochs=10, max_steps=5), depth[:48], y[:48],
                          depth[:16], y[:16], log=None)
    assert hist["steps"] == 5 and len(hist["train_loss"]) == 2   # 3 + 2 steps, then stop
    assert len(hist["dev_loss"]) == 2 and np.isfinite(hist["dev_loss"]).all()
    _, plain = fit_hbeonet(HBEONetConfig(**SMALL, max_epochs=4), depth, y, log=None)
    assert plain["steps"] == 12 and len(plain["train_loss"]) == 4   # 0: the epochs alone bound it
    # the first epoch is the same with or without a budget that reaches past it
    assert hist["train_loss"][0] == pytest.approx(fit_hbeonet(
        HBEONetConfig(**SMALL, max_epochs=1), depth, y, depth[:16], y[:16], log=None)[1]
        ["train_loss"][0])


def test_the_run_setting_has_one_default_a_range_and_enters_the_fingerprint():
    assert C.ObjectNetConfig().max_steps == HBEONetConfig().max_steps == 0
    cfg = C.resolve("demo", flags={"hbeonet": {"max_steps": 300}})
    assert cfg.hbeonet.hbeonet(0).max_steps == 300          # forwarded to the network's config
    with pytest.raises(ValueError, match=r"hbeonet.max_steps must be an integer >= 0"):
        C.resolve("demo", flags={"hbeonet": {"max_steps": -1}})
    from training.run import hbeonet_inputs
    from dataclasses import asdict
    base, code = {"snapshot": "s"}, {"hbeonet": "c"}
    plain = hbeonet_inputs(C.resolve("demo"), base, code, "beo", None)
    budget = hbeonet_inputs(cfg, base, code, "beo", None)
    assert plain != budget and budget["hbeonet"]["max_steps"] == 300
    assert asdict(C.resolve("demo").hbeonet)["max_steps"] == 0


def test_the_progress_line_counts_the_epochs_the_budget_allows(capsys):
    """The 20-view study run printed 'epoch 1/25 (4%) ... ETA 4h54m' and then stopped, its
    274-step budget spent: the bar now counts the epochs the budget allows."""
    depth, y = _data()   # 3 steps an epoch: a budget of 5 allows 2 of the 10 epochs
    fit_hbeonet(HBEONetConfig(**{**SMALL, "progress": True}, max_epochs=10, max_steps=5),
                depth, y, depth[:16], y[:16], log=None, desc="budget")
    out = capsys.readouterr()
    text = out.out + out.err
    assert "epoch 1/2" in text and "/10" not in text, text


def test_the_plan_counts_predicting_every_view_whatever_the_budget(tiny_demo, monkeypatch):
    """The HBEONet stage predicts every stored view after its fit, however few it trains on; the
    plan left that pass out, and a 600-view couch run planned at 7 min spent about 2 h in it."""
    from dataset import snapshot as snapshots
    from training import plan as P
    store, _ = tiny_demo
    snap = snapshots.load("demo-v1", store)
    cfg = C.resolve("demo", flags={"hbeonet": {"max_steps": 1, "max_views": 2}})
    rate = P.HBEONET_PREDICT_SECONDS_PER_IMAGE[cfg.hbeonet.arch]

    def couch():
        plan = P.plan_run(cfg, snap, store.root / "no-stages")
        return next(s for s in plan.steps if s.name == "[couch]")

    views = P._class_counts(snap, "couch")["views"]
    with_pass = couch()
    assert f"then predicting all {views:,} views" in with_pass.basis
    monkeypatch.setitem(P.HBEONET_PREDICT_SECONDS_PER_IMAGE, cfg.hbeonet.arch, 0.0)
    nets = 1 + ("frontal" in C.transfer_nets(cfg))
    assert with_pass.seconds - couch().seconds == pytest.approx(nets * views * rate)


def test_the_plan_counts_the_raw_view_cache_of_sensor_noise_and_occlusion(tiny_demo, tmp_path):
    """With sensor noise or occlusion a fit caches each raw render and its intrinsics, not the
    crop; the plan counted the crop for every run and under-stated those runs' disk."""
    from dataset import snapshot as snapshots
    from training import plan as P
    store, _ = tiny_demo
    snap = snapshots.load("demo-v1", store)
    shape = P._class_counts(snap, "couch")["image_shape"]
    assert shape == tuple(snap.depth_views(snap.table("objects")["object_id"][0])["depth"].shape[1:])

    def couch(flags):
        cfg = C.resolve("demo", flags={"hbeonet": flags})
        plan = P.plan_run(cfg, snap, store.root / "no-stages")
        return cfg, next(s for s in plan.steps if s.name == "[couch]")

    cfg, clean = couch({})
    for flags in ({"occlusion": 0.2}, {"sensor_noise": "kinect_v1"}):
        cfg_raw, raw = couch(flags)
        net = cfg_raw.hbeonet.hbeonet(0)
        images = P._class_counts(snap, "couch")
        nets = 1 + ("frontal" in C.transfer_nets(cfg_raw))
        seen = images["split_views"]["train"] + images["split_views"]["dev"]
        per_view = P.cache_bytes_per_view(net, shape)
        assert per_view == 2 * shape[0] * shape[1] + 36
        assert raw.bytes - clean.bytes == pytest.approx(
            nets * seen * (per_view - P.cache_bytes_per_view(net, shape, raw=False)), abs=nets)
    # the per-view figure is the size of a record of the view cache the fit builds
    from training.data import load_class
    from training.loader import Preprocessing, ViewCache
    views = load_class(snap, "couch").depth
    for occlusion in (0.0, 0.2):
        net = C.resolve("demo", flags={"hbeonet": {"occlusion": occlusion}}).hbeonet.hbeonet(0)
        with ViewCache(views, np.arange(2), Preprocessing.of(net), tmp_path) as cache:
            assert P.cache_bytes_per_view(net, shape) == cache.record.itemsize
            assert cache.path.stat().st_size == 2 * cache.record.itemsize
