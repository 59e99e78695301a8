"""VBPCA: exactness of the data-span computation, subspace recovery, pruning, BEO projection."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import subspace_angles
from sklearn.decomposition import PCA

from evaluation.metrics import explained_variance, voxel_iou
from training.object.vbpca import VBPCA


def planted(n, d, rank, noise=0.5, seed=0, draw_seed=None, dtype=np.float64):
    """x = W z + mu + noise with column scales 3..1: a known subspace and noise level.

    ``seed`` fixes the model (W, mu); ``draw_seed`` (default: seed) the samples, so a held-out
    set is the same model with new draws.
    """
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((d, rank)) * np.linspace(3.0, 1.0, rank)
    mu = 2.0 * rng.standard_normal(d)
    draws = np.random.default_rng([seed, seed if draw_seed is None else draw_seed])
    X = draws.standard_normal((n, rank)) @ W.T + mu + noise * draws.standard_normal((n, d))
    return X.astype(dtype), W


def max_angle_deg(A, B) -> float:
    return float(np.degrees(subspace_angles(A, B)).max())


def dense_bishop(X, k, n_iter, a=1e-3, b=1e-3, beta=1e-3):
    """Bishop's (1999) updates written directly in D dimensions, with explicit q(z_n).

    Started where VBPCA's "pca" init starts (PPCA in the eigenbasis of the centred data), so
    after the same number of sweeps the two must agree up to the sign of each column of W.
    """
    n, d = X.shape
    xbar = X.mean(0)
    Xc = X - xbar
    lam, U = np.linalg.eigh(Xc @ Xc.T)
    lam, U = lam[::-1][:k], U[:, ::-1][:, :k]
    V = Xc.T @ U / np.sqrt(lam)
    sigma2 = (np.sum(Xc**2) - lam.sum()) / (n * (d - k))
    scale = np.sqrt(np.maximum(lam / n - sigma2, 1e-3 * lam / n))
    W, mu, tau = V * scale, xbar.copy(), 1.0 / sigma2
    Sw = np.zeros((k, k))
    alpha = (a + d / 2) / (b + scale**2 / 2)
    for _ in range(n_iter):
        EWW = d * Sw + W.T @ W
        Sz = np.linalg.inv(np.eye(k) + tau * EWW)
        Mz = tau * (X - mu) @ W @ Sz                               # rows: E[z_n]
        EZZ = n * Sz + Mz.T @ Mz
        s_mu = 1.0 / (beta + n * tau)
        mu = tau * s_mu * (X - Mz @ W.T).sum(0)
        Sw = np.linalg.inv(np.diag(alpha) + tau * EZZ)
        W = tau * (X - mu).T @ Mz @ Sw
        alpha = (a + d / 2) / (b + (d * np.diag(Sw) + (W**2).sum(0)) / 2)
        EWW = d * Sw + W.T @ W
        R = (np.sum(X**2) + n * (d * s_mu + mu @ mu) + np.sum(EWW * EZZ)
             + 2 * mu @ W @ Mz.sum(0) - 2 * np.sum((X @ W) * Mz) - 2 * n * xbar @ mu)
        tau = (a + n * d / 2) / (b + R / 2)
    return W, mu, tau, alpha


@pytest.mark.parametrize("n,d,k", [(25, 40, 6), (60, 12, 5)])
def test_span_computation_matches_dense_bishop_updates(n, d, k):
    X, _ = planted(n, d, 3, seed=1)
    model = VBPCA(k, max_iter=12, tol=0, prune_tol=0).fit(X)
    W, mu, tau, alpha = dense_bishop(X, k, 12)
    order = np.argsort(-(W**2).sum(0), kind="stable")
    W, alpha = W[:, order], alpha[order]
    assert model.W_.shape == (k, d)                       # rows, like components_
    signs = np.sign(np.sum(W * model.W_.T, axis=0))
    np.testing.assert_allclose(model.W_.T * signs, W, rtol=1e-6, atol=1e-8 * np.abs(W).max())
    np.testing.assert_allclose(model.mean_, mu, rtol=1e-8)
    np.testing.assert_allclose(model.noise_precision_, tau, rtol=1e-8)
    np.testing.assert_allclose(model.alpha_, alpha, rtol=1e-6)


def test_lower_bound_never_decreases():
    X, _ = planted(80, 300, 4, seed=2)
    for init in ("pca", "random"):
        model = VBPCA(10, init=init, random_state=0, prune_tol=0, max_iter=200, tol=0)
        lb = model.fit(X).lower_bound_
        assert len(lb) == 200
        assert np.all(np.diff(lb) >= -1e-10 * np.abs(lb).max()), init
        assert lb[-1] > lb[0]


@pytest.mark.parametrize("n,d", [(400, 60), (150, 3000)])
def test_recovers_planted_subspace_and_prunes_extra_components(n, d):
    rank = 4
    X, W_true = planted(n, d, rank, seed=3)
    model = VBPCA(15).fit(X)
    assert model.active_.size == 15
    if n > d:
        assert model.n_components_ == rank
    else:  # D >> N: components at the noise edge can hover just above the pruning test
        assert rank <= model.n_components_ <= rank + 2
    strongest = model.W_[:rank].T
    assert max_angle_deg(strongest, W_true) < 3.0
    assert model.noise_precision_ == pytest.approx(1 / 0.25, rel=0.05)
    assert np.all(model.alpha_[:rank] < 0.01 * model.alpha_[rank:].min(initial=np.inf))


def test_large_n_limit_is_maximum_likelihood_ppca():
    """With N >> D the posterior concentrates and the broad priors vanish: Tipping & Bishop's ML
    solution, which sklearn's PCA reports as get_covariance() = W W^T + sigma^2 I."""
    X, _ = planted(4000, 20, 3, seed=4)
    vb = VBPCA(3, prune_tol=0).fit(X)
    ppca = PCA(3, svd_solver="full").fit(X)
    assert vb.noise_variance_ == pytest.approx(ppca.noise_variance_, rel=1e-3)
    cov_vb = vb.W_.T @ vb.W_ + vb.noise_variance_ * np.eye(20)
    cov_ml = ppca.get_covariance()
    assert np.linalg.norm(cov_vb - cov_ml) / np.linalg.norm(cov_ml) < 5e-3
    np.testing.assert_allclose(vb.mean_, ppca.mean_, atol=1e-3 * np.abs(ppca.mean_).max())


def test_explained_variance_matches_pca_at_k():
    X, _ = planted(300, 500, 6, seed=5)
    X_test, _ = planted(100, 500, 6, seed=5, draw_seed=6)
    for k in (3, 6):
        vb = VBPCA(k, prune_tol=0).fit(X)
        pca = PCA(k, svd_solver="full").fit(X)
        assert vb.explained_variance_ratio_.sum() == pytest.approx(
            pca.explained_variance_ratio_.sum(), abs=0.01)
        for data in (X, X_test):
            ev_vb, ev_pca = explained_variance(vb, data), explained_variance(pca, data)
            # span(W, mu) contains PCA's affine subspace (up to VB shrinkage of W's direction)
            assert ev_pca - 0.01 < ev_vb < ev_pca + 0.03
    # an under-sized k leaves variance unexplained, so the comparison above is not vacuous
    assert explained_variance(VBPCA(3).fit(X), X) < explained_variance(VBPCA(6).fit(X), X) - 0.02


def voxel_like(n, side=16, rank=20, seed=0):
    """Thresholded low-rank fields around a ball: binary, smooth spectrum, no clean rank."""
    rng = np.random.default_rng(seed)
    g = np.linspace(-1, 1, side)
    grid = np.stack(np.meshgrid(g, g, g, indexing="ij")).reshape(3, -1)
    freq = rng.integers(1, 4, size=(rank, 3))
    phase = rng.uniform(0, 2 * np.pi, size=(rank, 3))
    fields = np.prod(np.cos(np.pi * freq[:, :, None] * grid[None] + phase[:, :, None]), axis=1)
    fields *= 0.5 / np.sqrt(np.arange(1, rank + 1))[:, None]
    ball = 0.6 - np.linalg.norm(grid, axis=0)
    return (rng.standard_normal((n, rank)) @ fields + ball > 0).astype(np.float32)


def test_voxel_like_data_matches_pca_with_default_pruning():
    data = voxel_like(400)
    X, X_test = data[:300], data[300:]
    vb = VBPCA(40).fit(X)                                # D = 4096 >> N = 300, defaults
    pca = PCA(vb.n_components_, svd_solver="full").fit(X)
    assert 30 <= vb.n_components_ <= 40
    for data_set in (X, X_test):
        assert explained_variance(vb, data_set) == pytest.approx(
            explained_variance(pca, data_set), abs=0.02)
    iou_vb = voxel_iou(X_test > 0.5, vb.inverse_transform(vb.transform(X_test))).mean()
    iou_pca = voxel_iou(X_test > 0.5, pca.inverse_transform(pca.transform(X_test))).mean()
    assert iou_vb > iou_pca - 0.01 and iou_vb > 0.7


def test_round_trip_exact_in_span_and_consistent_with_explained_variance():
    X, _ = planted(120, 400, 5, seed=7)
    model = VBPCA(5, prune_tol=0).fit(X)
    C = model.transform(X)
    assert C.shape == (120, model.components_.shape[0]) == (120, 6)
    X_hat = model.inverse_transform(C)
    resid = np.sum((X - X_hat) ** 2) / np.sum((X - X.mean(0)) ** 2)
    assert resid == pytest.approx(1 - explained_variance(model, X), rel=1e-9)
    assert 0.0 < resid < 0.1
    # anything in span(W, mu), e.g. mean_ + z @ W_, is reproduced exactly
    inside = model.mean_ + np.random.default_rng(8).standard_normal((10, 5)) @ model.W_
    np.testing.assert_allclose(model.inverse_transform(model.transform(inside)), inside,
                               atol=1e-9 * np.abs(inside).max())
    # noiseless rank-5 data with its mean lies in the basis: training reconstruction is exact
    X0 = planted(50, 400, 5, noise=0.0, seed=9)[0]
    exact = VBPCA(5, prune_tol=0).fit(X0)
    np.testing.assert_allclose(exact.inverse_transform(exact.transform(X0)), X0,
                               atol=1e-8 * np.abs(X0).max())


def test_projection_is_of_raw_vectors_through_an_orthonormal_basis_containing_mu():
    X, _ = planted(60, 200, 3, seed=10)
    model = VBPCA(8).fit(X)
    B = model.components_                                 # scikit-learn's layout: rows
    assert B.shape == (model.n_components_ + 1, 200)
    assert model.W_.shape == (model.n_components_, 200)
    np.testing.assert_allclose(B @ B.T, np.eye(B.shape[0]), atol=1e-10)
    for v in (model.mean_, *model.W_):
        np.testing.assert_allclose(B.T @ (B @ v), v, atol=1e-9 * np.linalg.norm(v))
    Z = model.transform(X)
    np.testing.assert_allclose(Z, X @ B.T)                 # no centring
    np.testing.assert_allclose(model.inverse_transform(Z), Z @ B)
    names = model.get_feature_names_out()
    assert names.tolist() == [f"vbpca{i}" for i in range(B.shape[0])] and len(names) == Z.shape[1]


def test_deterministic_with_seed_and_init_independent_optimum():
    X, W_true = planted(100, 300, 4, seed=11)
    runs = [VBPCA(10, init="random", random_state=0).fit(X) for _ in range(2)]
    for name in ("W_", "mean_", "alpha_", "components_", "lower_bound_"):
        assert np.array_equal(getattr(runs[0], name), getattr(runs[1], name)), name
    other = VBPCA(10, init="random", random_state=1).fit(X)
    assert not np.array_equal(other.lower_bound_, runs[0].lower_bound_)
    pca_init = VBPCA(10).fit(X)
    assert max_angle_deg(other.W_[:4].T, pca_init.W_[:4].T) < 0.5
    # as close to the truth as the sample allows (PCA's own error at N=100, D=300 is ~3 degrees)
    pca = PCA(4, svd_solver="full").fit(X).components_.T
    assert max_angle_deg(runs[0].W_[:4].T, W_true) < max_angle_deg(pca, W_true) + 0.5
    # the random start creeps along VB-PCA's slow rotation mode; the PCA start is not worse
    assert pca_init.lower_bound_[-1] >= other.lower_bound_[-1]


def test_float32_input_keeps_float32_and_matches_float64():
    X64, _ = planted(150, 2000, 5, seed=12)
    X32 = X64.astype(np.float32)
    m32, m64 = VBPCA(8).fit(X32), VBPCA(8).fit(X64)
    for name in ("components_", "W_", "mean_"):
        assert getattr(m32, name).dtype == np.float32, name
    assert m32.transform(X32).dtype == np.float32
    assert m32.inverse_transform(m32.transform(X32)).dtype == np.float32
    B = m32.components_.astype(np.float64)
    np.testing.assert_allclose(B @ B.T, np.eye(B.shape[0]), atol=1e-5)
    assert m32.n_components_ == m64.n_components_
    assert max_angle_deg(m32.W_.T.astype(np.float64), m64.W_.T) < 0.1
    assert explained_variance(m32, X32) == pytest.approx(explained_variance(m64, X64), abs=1e-4)


def test_n_components_capped_and_validation():
    X, _ = planted(12, 50, 3, seed=13)
    model = VBPCA(300, prune_tol=0).fit(X)
    assert model.active_.size == 11 and model.n_components_ == 11
    with pytest.raises(ValueError):
        VBPCA(0).fit(X)
    with pytest.raises(ValueError):
        VBPCA(3).fit(np.ones((10, 5)))
    with pytest.raises(ValueError):
        model.transform(X[:, :10])


@pytest.mark.parametrize("param,bad", [
    ("n_components", 0), ("n_components", 2.5), ("n_components", True), ("max_iter", 0),
    ("tol", -1e-3), ("tol", np.nan), ("prune_tol", -0.1), ("alpha_shape", 0.0),
    ("alpha_rate", -1.0), ("noise_shape", np.inf), ("noise_rate", "1e-3"),
    ("mean_precision", 0), ("init", "svd"), ("random_state", -1), ("random_state", "seed"),
])
def test_invalid_hyper_parameters_raise_at_fit_not_init(param, bad):
    X, _ = planted(20, 8, 2, seed=15)
    model = VBPCA(3).set_params(**{param: bad})          # storing a value never raises
    with pytest.raises(ValueError, match=f"'{param}' parameter of VBPCA must be"):
        model.fit(X)
    assert not hasattr(model, "components_")


def test_voxel_iou_and_explained_variance_helpers():
    truth = np.zeros((3, 2, 2, 2), dtype=bool)
    truth[0, 0] = True                       # 4 voxels
    truth[1, :, 0, 0] = True                 # 2 voxels
    recon = np.zeros((3, 2, 2, 2))
    recon[0] = 0.7                           # all 8 on: IoU 4/8
    recon[1, 0, 0, 0] = 0.9                  # 1 of 2 on: IoU 1/2
    recon[1, 1, 0, 0] = 0.5                  # exactly at threshold: off
    np.testing.assert_allclose(voxel_iou(truth, recon), [0.5, 0.5, 1.0])
    assert voxel_iou(truth[0].ravel(), truth[0].ravel().astype(float)).tolist() == [1.0]
    with pytest.raises(ValueError):
        voxel_iou(truth, recon[:2])

    X, _ = planted(40, 30, 2, noise=0.0, seed=14)
    assert explained_variance(PCA(2).fit(X), X) == pytest.approx(1.0, abs=1e-10)
    assert explained_variance(PCA(1).fit(X), X) < 0.99
