"""HBEONet trained on sensor-like depth (``hbeonet.sensor_noise``, issue 27.4), on tiny data:
rendered spheres and boxes with a pinhole K, and the tiny demo's snapshot."""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pytest
import torch

from training import config as C
from training.object.hbeonet import HBEONetConfig, fit_hbeonet, predict
from training.object.preprocess import preprocess_depth
from training.object.sensor import batch_rng, noisy_inputs, sensor_params


# num_threads=1: the fits use one torch thread on the shared test machine (restored after).
K = np.array([[88.0, 0.0, 32.0], [0.0, 88.0, 32.0], [0.0, 0.0, 1.0]])
SMALL = dict(image_size=16, conv_widths=(4, 8), fc_sizes=(16,), num_threads=1, progress=False,
             device="cpu", max_epochs=3, batch_size=8, patience=5)


def scenes(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 64, 64) z-depth of spheres at 2.2-2.8 units (as the renders are), and (n, 3) targets."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:64, :64] + 0.5
    out, y = [], []
    for _ in range(n):
        r, dist = rng.uniform(0.3, 0.5), rng.uniform(2.2, 2.8)
        cx, cy = rng.uniform(-0.1, 0.1, 2)
        x, v = (xx - 32) / 88 * dist - cx, (yy - 32) / 88 * dist - cy
        q = r ** 2 - x ** 2 - v ** 2
        out.append(np.where(q > 0, dist - np.sqrt(np.maximum(q, 0)), 0))
        y.append([r, dist, cx])
    return np.stack(out).astype(np.float16), np.array(y, dtype=np.float32)


def test_setting_is_validated_and_forwarded():
    assert C.ObjectNetConfig().sensor_noise == "none" == HBEONetConfig().sensor_noise
    assert C.ObjectNetConfig(sensor_noise="kinect_v2").hbeonet(0).sensor_noise == "kinect_v2"
    for bad in ("kinect", "Kinect_v2", ""):
        with pytest.raises(ValueError, match="hbeonet.sensor_noise must be one of none, kinect_v1"):
            C.ObjectNetConfig(sensor_noise=bad)
        with pytest.raises(ValueError, match="hbeonet.sensor_noise"):
            HBEONetConfig(sensor_noise=bad)
    with pytest.raises(ValueError, match="hbeonet.sensor_noise must be a string"):
        C.ObjectNetConfig(sensor_noise=2)
    # the flag and the TOML key come from the field
    parser = argparse.ArgumentParser()
    C.add_flags(parser)
    flags = C.flag_values(parser.parse_args(["--hbeonet.sensor-noise", "realsense_d435"]))
    assert C.resolve("demo", flags=flags).hbeonet.sensor_noise == "realsense_d435"
    with pytest.raises(ValueError, match="sensor_noise"):
        C.resolve("demo", toml={"hbeonet": {"sensor_noise": "kinect_v9"}})


def test_noisy_batches_differ_from_clean_and_reproduce():
    depth, _ = scenes(6)
    p = sensor_params("kinect_v2")
    clean = preprocess_depth(depth, 16)
    a, fa = noisy_inputs(depth, K, p, batch_rng(3, 1, 0), 16, 0.05, 0.5)
    b, _ = noisy_inputs(depth, K, p, batch_rng(3, 1, 0), 16, 0.05, 0.5)
    c, _ = noisy_inputs(depth, K, p, batch_rng(3, 2, 0), 16, 0.05, 0.5)
    assert a.shape == clean.shape and fa == 0
    assert np.array_equal(a, b)                      # same (seed, epoch, batch): same batch
    assert not np.array_equal(a, c)                  # next epoch: fresh noise
    for x in (a, c):
        assert all(not np.array_equal(x[i], clean[i]) for i in range(len(x)))  # every image
    assert np.isfinite(a).all()


def test_image_that_loses_its_object_falls_back_to_clean():
    depth, _ = scenes(3)
    far = depth.astype(np.float32) * 3.0             # 6.6-8.4 m: past the Kinect's 4.5 m range
    x, fell = noisy_inputs(far, K, sensor_params("kinect_v1"), batch_rng(0, 0, 0), 16, 0.05, 0.5)
    assert fell == 3
    assert np.array_equal(x, preprocess_depth(far, 16))


def test_unknown_sensor_and_missing_intrinsics_are_clear_errors():
    depth, y = scenes(8)
    with pytest.raises(ValueError, match="no sensor model 'none'"):
        sensor_params("none")
    cfg = HBEONetConfig(**SMALL, sensor_noise="kinect_v2")
    with pytest.raises(ValueError, match="needs the training views' camera intrinsics"):
        fit_hbeonet(cfg, depth, y, log=None)
    with pytest.raises(ValueError, match=r"training intrinsics must be \(8, 3, 3\)"):
        fit_hbeonet(cfg, depth, y, log=None, train_intrinsics=np.eye(3)[None].repeat(5, 0))
    with pytest.raises(ValueError, match="corrupts raw depth"):
        fit_hbeonet(cfg, preprocess_depth(depth, 16), y, log=None, train_intrinsics=K)


def test_noisy_fit_trains_finite_reproducibly_and_differs_from_clean():
    depth, y = scenes(16)
    ks = np.broadcast_to(K, (16, 3, 3))
    noisy = HBEONetConfig(**SMALL, sensor_noise="kinect_v2")
    runs = [fit_hbeonet(noisy, depth[:12], y[:12], depth[12:], y[12:], log=None,
                        train_intrinsics=ks[:12], dev_intrinsics=ks[12:]) for _ in range(2)]
    (m1, h1), (m2, h2) = runs
    assert all(torch.isfinite(v).all() for v in m1.state_dict().values() if v.is_floating_point())
    assert h1["train_loss"] == h2["train_loss"] and h1["dev_loss"] == h2["dev_loss"]
    assert np.array_equal(predict(m1, depth), predict(m2, depth))
    assert h1["sensor_fallbacks"] == 0
    m0, h0 = fit_hbeonet(replace(noisy, sensor_noise="none"), depth[:12], y[:12], depth[12:],
                         y[12:], log=None)
    assert "sensor_fallbacks" not in h0
    assert h0["train_loss"] != h1["train_loss"] and h0["dev_loss"] != h1["dev_loss"]
    # another seed draws other noise
    _, h3 = fit_hbeonet(replace(noisy, seed=1), depth[:12], y[:12], depth[12:], y[12:], log=None,
                        train_intrinsics=ks[:12], dev_intrinsics=ks[12:])
    assert h3["train_loss"] != h1["train_loss"]


def test_switch_off_ignores_intrinsics():
    """Off, the intrinsics change nothing: the clean path is the one trained before the switch."""
    depth, y = scenes(12)
    cfg = HBEONetConfig(**SMALL)
    m1, h1 = fit_hbeonet(cfg, depth[:8], y[:8], depth[8:], y[8:], log=None)
    m2, h2 = fit_hbeonet(cfg, depth[:8], y[:8], depth[8:], y[8:], log=None,
                         train_intrinsics=np.broadcast_to(K, (8, 3, 3)))
    h1.pop("seconds"), h2.pop("seconds")
    assert h1 == h2 and np.array_equal(predict(m1, depth), predict(m2, depth))


def test_tiny_demo_stage_with_sensor_noise(tiny_demo, tmp_path):
    """The stage on the tiny demo's snapshot: the stored intrinsics are loaded per view, the
    noisy network trains to finite predictions and reports its fallbacks; off, none of that."""
    from dataset import snapshot
    from training.data import load_class
    from training.object.fit import fit_hbeonet_stage
    store, _ = tiny_demo
    data = load_class(snapshot.load("demo-v1", store), "couch")
    assert data.intrinsics.shape == (len(data.depth), 3, 3)
    h, w = data.depth.shape[1:]
    assert np.allclose(data.intrinsics[:, 0, 2], w / 2) and np.allclose(data.intrinsics[:, 1, 2], h / 2)
    coeffs = np.random.default_rng(0).normal(size=(len(data.object_ids), 4)).astype(np.float32)
    small = {k: v for k, v in SMALL.items() if k in {f for f in C.ObjectNetConfig.__dataclass_fields__}}
    for noise in ("none", "kinect_v1"):
        cfg = C.RunConfig(hbeonet=C.ObjectNetConfig(**{**small, "max_epochs": 1}, max_views=2,
                                                    attribute_weight=0.0, sensor_noise=noise))
        out = tmp_path / noise
        out.mkdir()
        summary = fit_hbeonet_stage(cfg, data, coeffs, None, out, "couch")
        assert np.isfinite(np.load(out / "predictions.npy")).all()
        assert ("sensor_fallbacks" in summary) == (noise != "none")
    # a snapshot whose depth-view blobs hold no intrinsics: the switch says what to do
    with pytest.raises(ValueError, match="couch: hbeonet.sensor_noise 'kinect_v1' needs each depth "
                                         "view's intrinsics.*--hbeonet.sensor-noise none"):
        fit_hbeonet_stage(cfg, replace(data, intrinsics=None), coeffs, None, tmp_path, "couch")
