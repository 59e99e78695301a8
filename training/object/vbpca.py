"""Variational Bayesian PCA (Bishop 1999), the subspace learner behind Bayesian Eigenobjects.

Model (Bishop, "Variational principal components", ICANN 1999)::

    x_n = W z_n + mu + eps,   z_n ~ N(0, I_k),   eps ~ N(0, tau^-1 I_D)
    w_i ~ N(0, alpha_i^-1 I_D)   (ARD: one precision per column of W)
    alpha_i ~ Gamma(a_alpha, b_alpha),   tau ~ Gamma(a_tau, b_tau),   mu ~ N(0, beta^-1 I_D)

with the fully factorised posterior q(Z) q(W) q(alpha) q(mu) q(tau) updated by coordinate ascent,
so every sweep can only raise the evidence lower bound. Components whose alpha_i runs off to
infinity are switched off by the prior; that automatic choice of dimensionality is why BEOs use
VBPCA rather than PCA.

Why it is cheap at D = 64^3. Every update of the means of W and mu is a combination of the data
vectors, so both stay in span{x_1..x_N}; the posterior covariances are shared by the D rows of W
(Sigma_w, k x k) and by the coordinates of mu (scalar), so the part of the model orthogonal to
the data is fixed by those matrices and contributes only D-proportional constants. We therefore

1. make one pass over X (blocks, float64 accumulation, never a centred copy) for the centred
   Gram matrix G = X_c X_c^T and X_c xbar (or for X_c^T X_c when D <= N);
2. eigendecompose G = U diag(lam) U^T, which gives an orthonormal basis Q = [V, q0] of the data
   span with V = X_c^T U lam^-1/2 and q0 the part of xbar outside range(V). In the coordinates
   y_n = Q^T x_n the centred scatter is diag(lam), the mean is ybar = [V^T xbar, rho], and
   sum_n ||x_n||^2 = tr(G) + N ||xbar||^2 exactly;
3. run Bishop's updates exactly on p x k coefficient matrices (p = rank + 1 <= N), keeping the
   true D in every Sigma_w / Sigma_mu / Gamma-shape term. q(z_n) is never materialised: its means
   are m_n = B^T (y_n - mu_z) with B = tau M_W Sigma_z, so the sums the other updates need are
   sum_n m_n = N B^T d,  sum_n m_n m_n^T = B^T (diag(lam) + N d d^T) B  and
   sum_n y_n m_n^T = (diag(lam) + N ybar d^T) B,  with d = ybar - mu_z;
4. map back to D once: the loadings, mean and the paper's basis W' = orth([W, mu]) are all
   Q @ (small matrix) = X_c^T A + xbar h^T, one more blocked pass over X.

Per sweep the cost is O(p k^2 + k^3), independent of D, and the two passes over X cost about as
much as two N x N x D matrix products, less than a randomised SVD with k = 300. The result is
the same as running the updates in D dimensions (tests check this against a dense version).
We start at the PPCA solution in this eigenbasis, where the VB fixed point is nearly diagonal:
the subspace is then right from the first sweep and the rest settle tau, alpha and pruning. A
random start converges to the same subspace but creeps along VB-PCA's slow rotation mode.
"""
from __future__ import annotations

from numbers import Integral, Real

import numpy as np
from scipy.special import digamma, gammaln
from threadpoolctl import threadpool_limits
from sklearn.base import BaseEstimator, ClassNamePrefixFeaturesOutMixin, TransformerMixin
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_is_fitted, validate_data

from dataset.core.progress import Progress

_LOG_2PI = np.log(2.0 * np.pi)
_BLOCK_BYTES = 64 * 2**20  # float64 working block of X for the two passes over the data


def _spd_inverse(precision: np.ndarray) -> tuple[np.ndarray, float]:
    """Inverse and log-determinant of the inverse of an SPD matrix, via Cholesky.

    numpy.linalg only, so the sweep stays inside one BLAS (numpy and scipy bundle separate
    OpenBLAS builds whose thread pools spin against each other when calls alternate).
    """
    chol_inv = np.linalg.inv(np.linalg.cholesky(precision))
    return chol_inv.T @ chol_inv, 2.0 * float(np.log(np.abs(np.diag(chol_inv))).sum())


def _gamma_entropy(a: float | np.ndarray, b: float | np.ndarray) -> float:
    return float(np.sum(a - np.log(b) + gammaln(a) + (1.0 - a) * digamma(a)))


def _gamma_cross(a0: float, b0: float, a: float | np.ndarray, b: float | np.ndarray) -> float:
    """E_q[ln Gamma(x | a0, b0)] for q = Gamma(a, b)."""
    return float(np.sum(a0 * np.log(b0) - gammaln(a0) + (a0 - 1.0) * (digamma(a) - np.log(b))
                        - b0 * a / b))


class VBPCA(ClassNamePrefixFeaturesOutMixin, TransformerMixin, BaseEstimator):
    """Variational Bayesian PCA with ARD pruning, exact but computed in the N-dimensional data span.

    Parameters
    ----------
    n_components : int, default=300
        Columns of W before pruning; capped by ``n_samples - 1`` and the rank of the centred data
        (directions with no variance cannot be supported and would only be pruned).
    max_iter : int, default=1000
        Maximum number of coordinate-ascent sweeps.
    tol : float, default=1e-8
        Stop when a sweep pruned nothing and raised the lower bound by less than ``tol`` nats per
        data entry (``tol * n_samples * n_features``); per entry because the bound's own value
        shifts with the data's units and can sit near zero, its increments do not.
    alpha_shape, alpha_rate : float, default=1e-3
        Gamma hyperprior on the ARD precisions; broad, as in Bishop (1999).
    noise_shape, noise_rate : float, default=1e-3
        Gamma prior on the noise precision tau.
    mean_precision : float, default=1e-3
        Precision beta of the Gaussian prior on mu.
    prune_tol : float, default=0.1
        A component is removed (alpha -> infinity) once the squared norm of its posterior-mean
        loading falls below ``prune_tol`` times its posterior variance ``D * Sigma_w[i, i]``, i.e.
        when q(w_i) can no longer be told from its ARD prior around zero; 0 disables pruning.
        Why not wait for alpha to diverge: when D >> N, columns on the edge of the noise spectrum
        settle at a fixed point with tiny but non-zero loadings (ratio ~0.01-0.3) instead of
        reaching zero, and only a relative test removes them.
    init : {"pca", "random"}, default="pca"
        Start at the PPCA solution in the data eigenbasis, or at random coefficients drawn with
        ``random_state`` (slower to converge; useful to check the optimum does not depend on it).
    random_state : int, RandomState instance or None, default=None
        Seed for ``init="random"``; the ``"pca"`` start is deterministic.
    verbose : bool, default=False
        Report the sweeps (``dataset.core.progress.Progress``: a bar on a terminal, a plain line
        every 10 % or 30 s otherwise), so a long fit in a log file shows life.

    Attributes
    ----------
    mean_ : ndarray (n_features,)
        Posterior mean of mu.
    W_ : ndarray (n_components_, n_features)
        Posterior mean loadings of the surviving components, one per row by decreasing norm: the
        model's W is ``W_.T`` (x = W z + mu + eps), and ``mean_ + z @ W_`` is E[x | z]. Rows, not
        columns, so that every array of directions here is laid out like scikit-learn's
        ``PCA.components_`` and ``FactorAnalysis.components_`` (n_directions, n_features).
    alpha_ : ndarray (n_components_,)
        Posterior mean ARD precisions of the surviving components.
    active_ : ndarray of bool (n_components_init,)
        Which initial components survived pruning (order of the initial, PCA-sorted columns).
    noise_precision_, noise_variance_ : float
        Posterior mean of tau, and 1 / tau.
    n_components_ : int
        Effective number of components after pruning.
    components_ : ndarray (n_basis, n_features)
        The BEO basis W' = orth([W, mu]) as orthonormal rows (scikit-learn's layout, W'^T in the
        paper's notation); n_basis = n_components_ + 1 unless mu lies in span(W). ``transform``
        is ``X @ components_.T`` (no centring: mu is in the basis) and returns n_basis columns,
        named by ``get_feature_names_out``; ``inverse_transform`` is ``Z @ components_``. Stored
        in Fortran order (the transpose of the n_features x n_basis matrix that ``fit`` builds),
        so neither method copies it.
    explained_variance_, explained_variance_ratio_ : ndarray (n_components_,)
        Training variance (about the data mean) along the orthonormalised directions of W, and
        its fraction of the total; their sum is what span(W) captures.
    n_iter_ : int
    lower_bound_ : ndarray (n_iter_,)
        Evidence lower bound after each sweep (non-decreasing between pruning events).
    """

    def __init__(self, n_components: int = 300, *, max_iter: int = 1000, tol: float = 1e-8,
                 alpha_shape: float = 1e-3, alpha_rate: float = 1e-3, noise_shape: float = 1e-3,
                 noise_rate: float = 1e-3, mean_precision: float = 1e-3, prune_tol: float = 0.1,
                 init: str = "pca", random_state=None, verbose: bool = False):
        self.n_components = n_components
        self.max_iter = max_iter
        self.tol = tol
        self.alpha_shape = alpha_shape
        self.alpha_rate = alpha_rate
        self.noise_shape = noise_shape
        self.noise_rate = noise_rate
        self.mean_precision = mean_precision
        self.prune_tol = prune_tol
        self.init = init
        self.random_state = random_state
        self.verbose = verbose

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.transformer_tags.preserves_dtype = ["float64", "float32"]
        return tags

    def _check_params(self) -> None:
        """Raise ValueError for an invalid hyper-parameter; run by ``fit``, as scikit-learn does,
        so that ``__init__`` and ``set_params`` only store values."""
        def fail(name, what):
            raise ValueError(f"The {name!r} parameter of {type(self).__name__} must be {what}. "
                             f"Got {getattr(self, name)!r} instead.")

        for name in ("n_components", "max_iter"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
                fail(name, "an int >= 1")
        for name, low_ok in (("tol", True), ("prune_tol", True), ("alpha_shape", False),
                             ("alpha_rate", False), ("noise_shape", False), ("noise_rate", False),
                             ("mean_precision", False)):
            value = getattr(self, name)
            if (isinstance(value, bool) or not isinstance(value, Real) or not np.isfinite(value)
                    or value < 0 or (value == 0 and not low_ok)):
                fail(name, "a finite float >= 0" if low_ok else "a finite float > 0")
        if not isinstance(self.init, str) or self.init not in ("pca", "random"):
            fail("init", "'pca' or 'random'")
        if not isinstance(self.verbose, (bool, Integral)):
            fail("verbose", "a bool")
        try:
            check_random_state(self.random_state)
        except ValueError:
            fail("random_state", "None, an int in [0, 2**32 - 1] or a numpy RandomState")

    # ------------------------------------------------------------------ data span
    @staticmethod
    def _data_basis(X: np.ndarray):
        """Eigenbasis V of the centred data, from whichever of X_c X_c^T, X_c^T X_c is smaller.

        Returns the mean, the non-zero scatter eigenvalues lam, c_v = V^T xbar, tr(X_c^T X_c)
        and ``lift(T, h) = V @ T + xbar h^T`` in the dtype of X. One blocked pass over X,
        float64 accumulation, never a centred copy of X.
        """
        n, d = X.shape
        mean = X.mean(axis=0, dtype=np.float64)
        small = min(n, d)
        scatter = np.zeros((small, small))
        if d <= n:
            step = max(1, _BLOCK_BYTES // (8 * d))
            for s in range(0, n, step):
                block = X[s:s + step].astype(np.float64)
                block -= mean
                scatter += block.T @ block
        else:
            xc_mean = np.zeros(n)
            step = max(256, _BLOCK_BYTES // (8 * n))
            for s in range(0, d, step):
                block = X[:, s:s + step].astype(np.float64)
                block -= mean[s:s + step]
                scatter += block @ block.T
                xc_mean += block @ mean[s:s + step]
        trace_c = float(np.trace(scatter))
        if trace_c <= 0.0:
            raise ValueError("VBPCA needs data with non-zero variance.")
        lam, vecs = np.linalg.eigh(scatter)
        lam, vecs = lam[::-1], vecs[:, ::-1]
        rank = int(min(np.sum(lam > 1e-10 * lam[0]), n - 1))
        lam, vecs = lam[:rank], vecs[:, :rank]

        if d <= n:
            V = vecs

            def lift(T, h):
                return (V @ T + np.outer(mean, h)).astype(X.dtype)

            return mean, lam, V.T @ mean, trace_c, lift

        sv = np.sqrt(lam)

        def lift(T, h):  # V = X_c^T U lam^-1/2, applied block by block over features
            coef = vecs @ (T / sv[:, None])
            out = np.empty((d, T.shape[1]), dtype=X.dtype)
            for s in range(0, d, step):
                block = X[:, s:s + step].astype(np.float64)
                block -= mean[s:s + step]
                out[s:s + step] = block.T @ coef + np.outer(mean[s:s + step], h)
            return out

        return mean, lam, (vecs.T @ xc_mean) / sv, trace_c, lift

    # ------------------------------------------------------------------ fit
    def fit(self, X, y=None) -> "VBPCA":
        """Fit by coordinate ascent on the variational posterior; ``y`` is ignored."""
        self._check_params()
        X = validate_data(self, X, dtype=[np.float64, np.float32], ensure_min_samples=2)
        n, d = X.shape
        mean, lam, c_v, trace_c, lift = self._data_basis(X)
        rank = lam.size
        # Basis Q = [V, q0] of span{x_n}: q0 is the part of xbar outside range(V), if any.
        mean_sq = float(mean @ mean)
        rho2 = mean_sq - float(c_v @ c_v)
        rho = np.sqrt(rho2) if rho2 > 1e-10 * mean_sq else 0.0
        ybar = np.append(c_v, rho) if rho > 0 else c_v
        p = ybar.size
        lam_t = np.zeros(p)
        lam_t[:rank] = lam
        energy = trace_c + n * mean_sq                  # sum_n ||x_n||^2, exact

        k = int(min(self.n_components, n - 1, rank))
        # The sweeps only touch p x k and k x k matrices: threaded BLAS buys nothing there and,
        # on a shared machine, spin-waiting threads make each small call many times slower.
        with threadpool_limits(limits=1, user_api="blas"):
            state = self._init_state(lam_t, ybar, k, n, d, trace_c)
            self.lower_bound_, self.active_ = self._iterate(state, lam_t, ybar, energy, n, d)
            M_W, m_mu, alpha, tau = state["M_W"], state["m_mu"], state["alpha"], state["tau"]
            order = np.argsort(-np.einsum("ij,ij->j", M_W, M_W), kind="stable")
            M_W, alpha = M_W[:, order], alpha[order]
            # W' = orth([W, mu]) in span coordinates; Q @ T = V (T_top - c_v T_q0 / rho)
            # + xbar T_q0 / rho because q0 = (xbar - V c_v) / rho.
            Ub, sb, _ = np.linalg.svd(np.column_stack([M_W, m_mu]), full_matrices=False)
            Ub = Ub[:, sb > 1e-10 * sb[0]]
            top, h = Ub[:rank], np.zeros(Ub.shape[1])
            if rho > 0:
                top, h = top - np.outer(c_v, Ub[rank]) / rho, Ub[rank] / rho
            proj = Ub.T @ np.column_stack([M_W, m_mu])
            Uw = np.linalg.svd(M_W, full_matrices=False)[0]
        comps = self._cholesky_qr(lift(top, h))

        # Transposed views, Fortran-ordered: no copy of the n_features x n_basis matrices.
        self.components_ = comps.T
        self.W_ = (comps @ proj[:, :-1].astype(X.dtype)).T
        self.mean_ = comps @ proj[:, -1].astype(X.dtype)
        self.alpha_ = alpha
        self.noise_precision_ = float(tau)
        self.noise_variance_ = 1.0 / float(tau)
        self.n_components_ = M_W.shape[1]

        var = np.einsum("ij,i,ij->j", Uw, lam_t, Uw) / (n - 1)
        self.explained_variance_ = np.sort(var)[::-1]
        self.explained_variance_ratio_ = self.explained_variance_ * (n - 1) / trace_c
        return self

    def _init_state(self, lam_t, ybar, k, n, d, trace_c) -> dict:
        p = lam_t.size
        captured = float(lam_t[:k].sum())
        sigma2 = (trace_c - captured) / (n * max(d - k, 1))
        sigma2 = max(sigma2, 1e-6 * trace_c / (n * d))
        if self.init == "pca":
            scale = np.sqrt(np.maximum(lam_t[:k] / n - sigma2, 1e-3 * lam_t[:k] / n))
            M_W = np.zeros((p, k))
            M_W[np.arange(k), np.arange(k)] = scale
        else:
            rng = check_random_state(self.random_state)
            M_W = rng.standard_normal((p, k)) * np.sqrt(trace_c / (n * p * k))
        col_sq = np.einsum("ij,ij->j", M_W, M_W)
        alpha = (self.alpha_shape + 0.5 * d) / (self.alpha_rate + 0.5 * col_sq)
        return {"M_W": M_W, "Sigma_w": np.zeros((k, k)), "alpha": alpha,
                "m_mu": ybar.copy(), "tau": 1.0 / sigma2}

    def _iterate(self, st: dict, lam_t, ybar, energy, n, d):
        """Coordinate ascent q(Z), q(mu), q(W), q(alpha), q(tau), all in span coordinates."""
        a_alpha_post = self.alpha_shape + 0.5 * d
        a_tau_post = self.noise_shape + 0.5 * n * d
        beta = self.mean_precision
        M_W, Sigma_w, alpha, m_mu, tau = (st[key] for key in ("M_W", "Sigma_w", "alpha", "m_mu",
                                                               "tau"))
        active = np.ones(M_W.shape[1], dtype=bool)
        EWW = d * Sigma_w + M_W.T @ M_W                              # E[W^T W]
        bounds: list[float] = []
        bar = Progress(self.max_iter, "VBPCA", "sweep", enabled=bool(self.verbose))
        for it in range(self.max_iter):
            k = M_W.shape[1]
            # q(z_n) = N(B^T (y_n - mu), Sigma_z); only the sums over n are ever needed.
            Sigma_z, logdet_z = _spd_inverse(np.eye(k) + tau * EWW)
            B = tau * M_W @ Sigma_z
            Bd = B.T @ (ybar - m_mu)
            z_sum = n * Bd                                           # sum_n E[z_n]
            EZZ = n * Sigma_z + B.T @ (lam_t[:, None] * B) + n * np.outer(Bd, Bd)
            YZ = lam_t[:, None] * B + n * np.outer(ybar, Bd)         # sum_n y_n E[z_n]^T
            # q(mu) = N(m_mu, sigma_mu I)
            sigma_mu = 1.0 / (beta + n * tau)
            m_mu = tau * sigma_mu * (n * ybar - M_W @ z_sum)
            # q(W): rows N(., Sigma_w)
            Sigma_w, logdet_w = _spd_inverse(np.diag(alpha) + tau * EZZ)
            M_W = tau * (YZ - np.outer(m_mu, z_sum)) @ Sigma_w
            # q(alpha_i) = Gamma(a_alpha + D/2, b_alpha + E||w_i||^2 / 2)
            col_sq = np.einsum("ij,ij->j", M_W, M_W)
            Eww = d * np.diag(Sigma_w) + col_sq
            b_alpha_post = self.alpha_rate + 0.5 * Eww
            alpha = a_alpha_post / b_alpha_post
            # q(tau) = Gamma(a_tau + ND/2, b_tau + R/2), R = sum_n E||x_n - W z_n - mu||^2
            EWW = d * Sigma_w + M_W.T @ M_W
            Emumu = d * sigma_mu + float(m_mu @ m_mu)
            R = (energy + n * Emumu + float(np.sum(EWW * EZZ)) + 2.0 * float(m_mu @ (M_W @ z_sum))
                 - 2.0 * float(np.sum(M_W * YZ)) - 2.0 * n * float(ybar @ m_mu))
            b_tau_post = self.noise_rate + 0.5 * R
            tau = a_tau_post / b_tau_post

            ln_tau = digamma(a_tau_post) - np.log(b_tau_post)
            ln_alpha = digamma(a_alpha_post) - np.log(b_alpha_post)
            bound = (0.5 * n * d * (ln_tau - _LOG_2PI) - 0.5 * tau * R                # x
                     - 0.5 * float(np.trace(EZZ)) + 0.5 * n * (k + logdet_z)          # Z
                     + float(np.sum(0.5 * d * ln_alpha - 0.5 * alpha * Eww))          # W
                     + 0.5 * d * (k + logdet_w)
                     + 0.5 * d * (np.log(beta) + 1.0 + np.log(sigma_mu)) - 0.5 * beta * Emumu
                     + _gamma_cross(self.alpha_shape, self.alpha_rate, a_alpha_post, b_alpha_post)
                     + _gamma_entropy(np.full(k, a_alpha_post), b_alpha_post)
                     + _gamma_cross(self.noise_shape, self.noise_rate, a_tau_post, b_tau_post)
                     + _gamma_entropy(a_tau_post, b_tau_post))
            bounds.append(float(bound))
            bar.update(components=k, bound=float(bound))

            keep = col_sq >= self.prune_tol * d * np.diag(Sigma_w)
            if not keep.any():  # keep the strongest column so the basis is never empty
                keep[np.argmax(col_sq)] = True
            pruned = not keep.all()
            if pruned:
                active[np.flatnonzero(active)[~keep]] = False
                M_W, alpha = M_W[:, keep], alpha[keep]
                Sigma_w, EWW = Sigma_w[np.ix_(keep, keep)], EWW[np.ix_(keep, keep)]
            elif it > 0 and bounds[-1] - bounds[-2] <= self.tol * n * d:
                break
        self.n_iter_ = it + 1
        bar.close(f"stopped after {self.n_iter_} sweeps" if self.n_iter_ < self.max_iter else "")
        st.update(M_W=M_W, Sigma_w=Sigma_w, alpha=alpha, m_mu=m_mu, tau=tau)
        return np.asarray(bounds), active

    @staticmethod
    def _cholesky_qr(C: np.ndarray) -> np.ndarray:
        """Re-orthonormalise columns that are orthonormal up to round-off (float32, tiny lam)."""
        gram = (C.T @ C).astype(np.float64)
        chol_inv = np.linalg.inv(np.linalg.cholesky(0.5 * (gram + gram.T)))
        return C @ chol_inv.T.astype(C.dtype)

    # ------------------------------------------------------------------ projection
    @property
    def _n_features_out(self) -> int:
        return self.components_.shape[0]

    def transform(self, X) -> np.ndarray:
        """o' = W'^T o on raw (uncentred) vectors, ``X @ components_.T``: mu is in the basis, as
        in the BEO paper. Returns (n_samples, n_basis)."""
        check_is_fitted(self)
        X = validate_data(self, X, dtype=[np.float64, np.float32], reset=False)
        return X @ self.components_.T.astype(X.dtype, copy=False)

    def inverse_transform(self, X) -> np.ndarray:
        """o_hat = W' o', ``X @ components_``: (n_samples, n_basis) back to (n_samples, n_features)."""
        check_is_fitted(self)
        X = np.asarray(X)
        if X.dtype not in (np.float32, np.float64):
            X = X.astype(np.float64)
        return X @ self.components_.astype(X.dtype, copy=False)
