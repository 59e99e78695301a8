"""HBEONet and its depth preprocessing, on analytically rendered spheres and boxes."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from training.object.hbeonet import (HBEONet, HBEONetConfig, attribute_metric, encode_views,
                                     fit_hbeonet, load_model, metric_basis, predict, save_model)
from training.object.preprocess import preprocess_depth


@pytest.fixture(autouse=True)
def _few_threads():
    """The test machine is small and shared; restore torch's setting for other test files."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def render(kind: str = "sphere", ppu: float = 80.0, centre=(64.0, 64.0), dist: float = 2.0,
           extent=(0.4, 0.4), tilt=(0.3, -0.2), hw=(128, 128)) -> np.ndarray:
    """Orthographic z-depth of a sphere (radius extent[0]) or a tilted box face, background 0.

    ``ppu`` is pixels per scene unit (apparent size); ``centre`` is in pixels (x, y).
    """
    yy, xx = np.mgrid[:hw[0], :hw[1]] + 0.5
    x, y = (xx - centre[0]) / ppu, (yy - centre[1]) / ppu
    if kind == "sphere":
        q = extent[0] ** 2 - x ** 2 - y ** 2
        return np.where(q > 0, dist - np.sqrt(np.maximum(q, 0)), 0).astype(np.float32)
    inside = (np.abs(x) < extent[0]) & (np.abs(y) < extent[1])
    return np.where(inside, dist + tilt[0] * x + tilt[1] * y, 0).astype(np.float32)


def shapes(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        kind = "sphere" if i % 2 == 0 else "box"
        out.append(render(kind, ppu=rng.uniform(50, 100), centre=rng.uniform(48, 80, 2),
                          dist=rng.uniform(1.5, 2.5), extent=rng.uniform(0.15, 0.5, 2),
                          tilt=rng.uniform(-0.5, 0.5, 2)))
    return np.stack(out)


SMALL = dict(image_size=32, conv_widths=(8, 16, 32), fc_sizes=(64,), num_threads=1,
             progress=False, device="cpu")


# ---------------------------------------------------------------- preprocessing

def test_preprocess_shapes_and_channels():
    one = preprocess_depth(render(), size=64)
    assert one.shape == (1, 2, 64, 64) and one.dtype == np.float32
    many = preprocess_depth(shapes(5), size=48)
    assert many.shape == (5, 2, 48, 48)
    assert set(np.unique(many[:, 1])) == {0.0, 1.0}
    # depth is centred on the object's median, so about half the surface is on each side of 0
    for img in many:
        vals = img[0][img[1] > 0]
        assert abs(np.median(vals)) < 1e-6 and vals.min() < 0 < vals.max()


def test_preprocess_shift_and_distance_invariance():
    base = preprocess_depth(render(centre=(50.0, 60.0), dist=2.0))
    shifted = preprocess_depth(render(centre=(77.0, 41.0), dist=2.0))  # integer pixel shift
    farther = preprocess_depth(render(centre=(50.0, 60.0), dist=2.5))
    np.testing.assert_array_equal(base, shifted)
    np.testing.assert_allclose(base, farther, atol=1e-5)


def test_preprocess_scale_invariance():
    small = preprocess_depth(render("sphere", ppu=60.0, centre=(40.0, 70.0)))
    large = preprocess_depth(render("sphere", ppu=140.0, centre=(66.0, 60.0)))
    m_s, m_l = small[0, 1] > 0, large[0, 1] > 0
    iou = (m_s & m_l).sum() / (m_s | m_l).sum()
    assert iou > 0.95
    both = m_s & m_l
    assert np.abs(small[0, 0] - large[0, 0])[both].mean() < 0.02
    # and a different object is clearly different, so the thresholds above mean something
    box = preprocess_depth(render("box", ppu=60.0, extent=(0.4, 0.4)))
    assert (box[0, 1] > 0).sum() > 1.15 * m_s.sum()


def test_preprocess_keeps_aspect_ratio():
    out = preprocess_depth(render("box", ppu=80.0, extent=(0.5, 0.25)), size=64)[0, 1]
    cols, rows = out.any(axis=0).sum(), out.any(axis=1).sum()
    assert abs(cols / rows - 2.0) < 0.1
    assert cols >= 56  # the long side fills the crop up to the margin


def test_preprocess_background_values():
    img = render("box")
    bg = img == 0
    variants = []
    for fill in (0.0, np.nan, np.inf, -1.0):
        v = img.copy()
        v[bg] = fill
        variants.append(v)
    out = preprocess_depth(np.stack(variants))
    for o in out[1:]:
        np.testing.assert_array_equal(o, out[0])
    assert np.all(out[:, 0][out[:, 1] == 0] == 0)  # background depth is exactly 0
    assert (out[0, 1] == 0).any()  # the margin leaves a background border
    assert np.isfinite(out).all()


def test_preprocess_empty_image_names_index():
    batch = shapes(3)
    batch[1] = 0.0
    with pytest.raises(ValueError, match="image 1"):
        preprocess_depth(batch)
    with pytest.raises(ValueError, match="image 0"):
        preprocess_depth(np.full((16, 16), np.nan, np.float32))


# ---------------------------------------------------------------- network

def test_predict_over_several_batches_is_the_network_on_each_image():
    """Regression: predict on an array of more images than one batch returned only the first
    batch's rows; the rest were np.empty's leftovers (NaN, 1e27, or numbers of an earlier
    array), which made the evaluation's +mirror rows nondeterministic (53 % and then 92 %
    top-1 on the same trials, in one process). Each row must be the network's own output for that
    image, for raw depth and for preprocessed inputs, and mirror_averaged must average each
    image with its own mirror image."""
    from training.object.hbeonet import mirror_averaged
    model = HBEONet(HBEONetConfig(conv_widths=(4, 8), fc_sizes=(16,)), 5).eval()
    depth = shapes(11, seed=3)
    x = preprocess_depth(depth)
    with torch.no_grad():
        each = np.concatenate([model(torch.from_numpy(x[i:i + 1])).numpy() for i in range(11)])
        mirror = np.concatenate([model(torch.from_numpy(preprocess_depth(d[..., ::-1].copy())))
                                 .numpy() for d in depth])
    for _ in range(3):   # garbage would differ from call to call; the rows never may
        np.testing.assert_allclose(predict(model, depth, batch_size=4), each, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(predict(model, x, batch_size=3), each, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(mirror_averaged(model, depth, each, np.arange(11)),
                                   (each + mirror) / 2, rtol=1e-5, atol=1e-6)


def test_output_shape_on_real_size_image():
    k = 37
    model = HBEONet(HBEONetConfig(), k).eval()  # the default, full-size architecture
    depth = render("sphere", hw=(128, 128))
    assert depth.shape == (128, 128)
    assert predict(model, depth).shape == (1, k)
    assert predict(model, shapes(3), batch_size=2).shape == (3, k)
    with_views = HBEONet(HBEONetConfig(view_loss_weight=0.1), k).eval()
    coef, view = with_views.forward_standardized(torch.from_numpy(preprocess_depth(depth)))
    assert coef.shape == (1, k) and view.shape == (1, 3)


def test_overfits_tiny_set():
    images = shapes(16)
    targets = np.random.default_rng(1).normal(size=(16, 10)).astype(np.float32) * 3 + 5
    cfg = HBEONetConfig(**SMALL, dropout=0.0, lr=3e-3, weight_decay=0.0, batch_size=16,
                        max_epochs=150)
    model, hist = fit_hbeonet(cfg, images, targets, log=None)
    assert hist["train_loss"][-1] < 0.05 * hist["train_loss"][0]
    # predictions come back in coefficient units, not standardised ones
    pred = predict(model, images)
    assert np.abs(pred - targets).mean() < 0.2 * np.abs(targets - targets.mean(0)).mean()


def _fit_small(seed: int, target_metric=None, **kw):
    images, dev = shapes(16, seed=2), shapes(8, seed=3)
    rng = np.random.default_rng(4)
    cfg = HBEONetConfig(**{**SMALL, "batch_size": 4, "max_epochs": 3, "seed": seed, **kw})
    return fit_hbeonet(cfg, images, rng.normal(size=(16, 6)), dev, rng.normal(size=(8, 6)),
                       log=None, target_metric=target_metric), dev


def test_same_seed_same_model():
    (m1, h1), dev = _fit_small(seed=7)
    (m2, h2), _ = _fit_small(seed=7)
    (m3, _), _ = _fit_small(seed=8)
    s1, s2, s3 = m1.state_dict(), m2.state_dict(), m3.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert h1["train_loss"] == h2["train_loss"]
    np.testing.assert_array_equal(predict(m1, dev), predict(m2, dev))
    assert not all(torch.equal(s1[k], s3[k]) for k in s1)


def test_save_load_round_trip(tmp_path):
    images, dev = shapes(16, seed=2), shapes(8, seed=3)
    views = np.random.default_rng(5).uniform([0, -30], [360, 60], size=(16, 2))
    cfg = HBEONetConfig(**{**SMALL, "max_epochs": 2, "view_loss_weight": 0.5})
    model, _ = fit_hbeonet(cfg, images, np.random.default_rng(6).normal(size=(16, 5)),
                           train_views=views, log=None)
    path = tmp_path / "m" / "hbeonet.pt"
    save_model(path, model, {"snapshot": "v3", "classes": ["chair"]})
    loaded, meta = load_model(path, device="cpu")
    assert meta == {"snapshot": "v3", "classes": ["chair"]}
    assert loaded.config == model.config and loaded.view_head is not None
    np.testing.assert_array_equal(predict(loaded, dev), predict(model, dev))
    pre = preprocess_depth(dev, cfg.image_size, cfg.margin, cfg.depth_scale)
    np.testing.assert_array_equal(predict(loaded, pre), predict(model, dev))


def test_view_loss_needs_views():
    cfg = HBEONetConfig(**SMALL, view_loss_weight=0.1, max_epochs=1)
    with pytest.raises(ValueError, match="train_views"):
        fit_hbeonet(cfg, shapes(4), np.zeros((4, 3)), log=None)
    enc = encode_views(np.array([[0.0, 0.0], [90.0, 30.0], [360.0, -90.0]]))
    np.testing.assert_allclose(enc, [[0, 1, 0], [1, 0, np.pi / 6], [0, 1, -np.pi / 2]],
                               atol=1e-6)


def test_early_stopping_restores_best(tmp_path):
    ckpt = tmp_path / "best.pt"
    # dev targets are noise unrelated to the images: the dev loss cannot keep improving
    (model, hist), dev = _fit_small(seed=0, max_epochs=60, patience=3, lr=3e-3,
                                    checkpoint_path=str(ckpt))
    assert hist["stopped_early"] and len(hist["train_loss"]) < 60
    assert len(hist["dev_loss"]) == hist["best_epoch"] + 3 + 1
    assert min(hist["dev_loss"]) == hist["best_dev_loss"] == hist["dev_loss"][hist["best_epoch"]]
    best, meta = load_model(ckpt, device="cpu")
    assert meta["epoch"] == hist["best_epoch"]
    np.testing.assert_array_equal(predict(best, dev), predict(model, dev))


def test_fully_connected_units_cannot_all_die():
    """A plain ReLU layer can go silent for an input, so distinct images get the same prediction
    (the head's bias): it happened to a demo airplane net for 2/3 of the views. LeakyReLU keeps
    every input's output distinct."""
    cfg = HBEONetConfig(**SMALL)
    net = HBEONet(cfg, 3).eval()
    with torch.no_grad():
        for layer in net.fc:
            if isinstance(layer, torch.nn.Linear):
                layer.bias.fill_(-1e3)  # every unit negative for every input
        out = net(torch.from_numpy(preprocess_depth(shapes(4), cfg.image_size)))
    assert len({tuple(np.round(o.numpy(), 6)) for o in out}) == 4
    relu = HBEONet(HBEONetConfig(**{**SMALL, "fc_slope": 0.0}), 3).eval()
    relu.load_state_dict(net.state_dict())
    with torch.no_grad():
        out = relu(torch.from_numpy(preprocess_depth(shapes(4), cfg.image_size)))
    assert len({tuple(np.round(o.numpy(), 6)) for o in out}) == 1  # the failure it prevents


# ---------------------------------------------------------------- attribute-aware loss

def test_metric_basis_is_the_symmetric_square_root():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    g = q @ np.diag([0.5, 1.0, 4.0, 9.0]) @ q.T
    root, inverse = metric_basis(g, 4)
    np.testing.assert_allclose(root, root.T, atol=1e-6)
    np.testing.assert_allclose(root @ root, g, atol=1e-5)
    np.testing.assert_allclose(root @ inverse, np.eye(4), atol=1e-5)
    np.testing.assert_allclose(np.linalg.eigvalsh(root), [0.5 ** 0.5, 1, 2, 3], atol=1e-5)
    with pytest.raises(ValueError, match=r"must be \(4, 4\)"):
        metric_basis(np.eye(3), 4)
    with pytest.raises(ValueError, match="symmetric"):
        metric_basis(np.triu(np.ones((4, 4))), 4)
    with pytest.raises(ValueError, match="positive definite"):
        metric_basis(np.diag([1.0, 1.0, 0.0, 1.0]), 4)


def test_attribute_metric_known_answer():
    """One attribute that is 0.3 * c0 + 1 exactly: M is 0.3 e0, and lam is chosen so the
    attribute term's variance is ``weight`` times the total coefficient variance, so
    G = I + weight * (sum var c) / var(c0) * e0 e0^T."""
    rng = np.random.default_rng(1)
    c = rng.normal(size=(400, 5)) * np.array([3.0, 2.0, 1.0, 0.5, 0.25])
    r = np.c_[0.3 * c[:, 0] + 1.0]
    r[::50] = np.nan  # unrated objects are left out, not a crash
    g = attribute_metric(c, r, weight=2.0)
    keep = np.isfinite(r[:, 0])
    expect = np.eye(5)
    expect[0, 0] += 2.0 * c[keep].var(axis=0).sum() / c[keep, 0].var()
    np.testing.assert_allclose(g, expect, rtol=1e-3, atol=1e-3)
    np.testing.assert_array_equal(attribute_metric(c, r, weight=0.0), np.eye(5))
    with pytest.raises(ValueError, match="at least 3 objects"):
        attribute_metric(c[:2], r[:2], 1.0)
    with pytest.raises(ValueError, match="weight"):
        attribute_metric(c, r, -1.0)


def test_identity_metric_is_the_plain_loss():
    (plain, h1), dev = _fit_small(seed=7)
    (same, h2), _ = _fit_small(seed=7, target_metric=np.eye(6))
    assert h1["train_loss"] == pytest.approx(h2["train_loss"], rel=1e-6)
    np.testing.assert_allclose(predict(same, dev), predict(plain, dev), rtol=1e-5, atol=1e-6)


def test_metric_steers_the_fit_and_predictions_stay_in_coefficient_units(tmp_path):
    """Weighting coefficient 0 a hundredfold makes a short fit get it much closer than the
    plain loss does; predictions come back in coefficient units either way, and the checkpoint
    keeps the basis (while one saved before the basis existed still loads)."""
    images = shapes(16)
    targets = np.random.default_rng(1).normal(size=(16, 6)).astype(np.float32) * 3 + 5
    cfg = HBEONetConfig(**SMALL, dropout=0.0, lr=3e-3, weight_decay=0.0, batch_size=16,
                        max_epochs=60)
    errors = {}
    for name, metric in (("plain", None), ("weighted", np.diag([100.0, 1, 1, 1, 1, 1]))):
        model, _ = fit_hbeonet(cfg, images, targets, log=None, target_metric=metric)
        err = ((predict(model, images) - targets) ** 2).mean(axis=0)
        errors[name] = err[0] / err[1:].mean()
        assert (np.sqrt(err) < 0.3 * targets.std(axis=0)).all()  # fitted, in target units
    assert errors["weighted"] < 0.3 * errors["plain"]  # 0.08 against 0.77 when written
    path = tmp_path / "weighted.pt"
    save_model(path, model)
    loaded, _ = load_model(path, device="cpu")
    np.testing.assert_array_equal(predict(loaded, images), predict(model, images))
    payload = torch.load(path, weights_only=True)
    del payload["state_dict"]["output_basis"]
    torch.save(payload, path)
    old, _ = load_model(path, device="cpu")
    assert torch.equal(old.output_basis, torch.eye(6))
