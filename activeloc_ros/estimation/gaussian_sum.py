"""
Gaussian-sum and weighted-sample numerics of the sample belief, for stacks of 2-D points.

Closed-form 2x2 inverses and Cholesky factors, weighted moments, systematic resampling, the
Kalman update of many kernels by one measurement, and the log density of a Gaussian mixture
at many points. No input checks: :mod:`activeloc_ros.estimation.sample_belief` feeds them
arrays it built itself.
"""

import math

from activeloc_ros.estimation.kalman import fuse_cov
import numpy as np

LOG_2PI = math.log(2.0 * math.pi)


def inv2(A):
    """Return the inverses of a stack of 2x2 matrices A (..., 2, 2) in closed form."""
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    out = np.empty(np.shape(A))
    out[..., 0, 0] = A[..., 1, 1] / det  # [[a, b], [c, d]]^-1 = [[d, -b], [-c, a]] / det
    out[..., 0, 1] = -A[..., 0, 1] / det
    out[..., 1, 0] = -A[..., 1, 0] / det
    out[..., 1, 1] = A[..., 0, 0] / det
    return out, det


def chol2(A):
    """Return lower Cholesky factors L (..., 2, 2) of PSD A, clamped so it never fails."""
    l00 = np.sqrt(np.maximum(A[..., 0, 0], 0.0))
    with np.errstate(divide='ignore', invalid='ignore'):
        l10 = np.where(l00 > 0.0, A[..., 1, 0] / l00, 0.0)
    L = np.zeros(np.shape(A))
    L[..., 0, 0] = l00
    L[..., 1, 0] = l10
    L[..., 1, 1] = np.sqrt(np.maximum(A[..., 1, 1] - l10 ** 2, 0.0))  # l11^2 = a11 - l10^2
    return L


def logsumexp(a) -> float:
    """Return log(sum(exp(a))) of a 1-D array, -inf if every entry is -inf."""
    top = float(np.max(a))
    if not math.isfinite(top):
        return top
    return top + math.log(float(np.sum(np.exp(a - top))))


def weighted_moments(x, w):
    """
    Return the weighted mean (2,) and covariance (2, 2) of samples x (N, 2), weights w (N,).

    The covariance is the unbiased one for normalised reliability weights,
    C = sum w_i (x_i - m)(x_i - m)^T / (1 - sum w_i^2) (N / (N - 1) for equal weights).
    """
    m = w @ x  # m = sum w_i x_i
    d = x - m
    C = (w[:, None] * d).T @ d
    denom = 1.0 - float(w @ w)
    if denom > 0.0:
        C /= denom
    return m, 0.5 * (C + C.T)


def systematic_resample(w, n: int, rng: np.random.Generator) -> np.ndarray:
    """Return n indices (n,) drawn by systematic resampling of normalised weights w (one draw)."""
    u = (rng.random() + np.arange(n)) / n
    cs = np.cumsum(w)
    cs[-1] = 1.0  # rounding must not leave u beyond the last index
    return np.searchsorted(cs, u, side='right')


def kalman_components(mu, Sk, y, R):
    """
    Kalman-update kernels N(mu_i, Sk) (mu (N, 2), Sk (2, 2)) by y_i ~ N(x, R_i).

    y (2,) or (N, 2), R (2, 2) or (N, 2, 2). Returns (log N(y_i; mu_i, S_i) (N,), posterior
    means (N, 2), posterior covariances (2, 2) or (N, 2, 2)), S_i = Sk + R_i. A nan y_i
    gives -inf.
    """
    S = Sk + R  # S = h^2 C + R
    S_inv, det = inv2(S)
    nu = y - mu  # innovation
    maha = np.einsum('...i,...ij,...j->...', nu, S_inv, nu)  # nu^T S^-1 nu
    log_pdf = -0.5 * maha - 0.5 * np.log(det) - LOG_2PI
    log_pdf = np.where(np.isnan(log_pdf), -math.inf, log_pdf)
    K = Sk @ S_inv  # K = Sk S^-1
    means = mu + np.einsum('...ij,...j->...i', K, nu)  # m = mu + K nu
    covs = fuse_cov(Sk, R)  # P = (Sk^-1 + R^-1)^-1
    return log_pdf, means, covs


def mixture_logpdf(x, means, covs, log_w, chunk: int = 512):
    """
    Return log sum_k exp(log_w_k) N(x_j; means_k, covs_k) (M,) at points x (M, 2).

    means (K, 2), covs (2, 2) or (K, 2, 2), log_w (K,). The quadratic forms of all pairs
    come from one product of (M, 6) features and (6, K) coefficients: with A = P^-1, d = x - m,
    d^T A d = [x0^2, 2 x0 x1, x1^2, x0, x1, 1] . [A00, A01, A11, -2 (A m)_0, -2 (A m)_1,
    m^T A m], in coordinates centred on the means' mean (no cancellation at large |x|).
    """
    ref = np.mean(means, axis=0)
    x, means = x - ref, means - ref
    inv, det = inv2(np.broadcast_to(covs, (len(means), 2, 2)))
    am = np.einsum('kij,kj->ki', inv, means)  # A m
    coef = np.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1], -2.0 * am[:, 0],
                     -2.0 * am[:, 1], np.sum(means * am, axis=1)])  # (6, K)
    log_c = log_w - 0.5 * np.log(det) - LOG_2PI  # log w_k - log(2 pi sqrt(det P_k))
    feat = np.stack([x[:, 0] ** 2, 2.0 * x[:, 0] * x[:, 1], x[:, 1] ** 2, x[:, 0], x[:, 1],
                     np.ones(len(x))], axis=1)  # (M, 6)
    out = np.empty(len(x))
    for i in range(0, len(x), chunk):
        # einsum, not matmul: a (m, 6) x (6, K) product is too small for threaded BLAS
        maha = np.einsum('mf,fk->mk', feat[i:i + chunk], coef)
        a = log_c - 0.5 * np.maximum(maha, 0.0)  # log w_k N(x_j; ...)
        top = np.max(a, axis=1)
        safe = np.where(np.isfinite(top), top, 0.0)
        with np.errstate(divide='ignore'):
            out[i:i + chunk] = safe + np.log(np.sum(np.exp(a - safe[:, None]), axis=1))
    return out


def gaussian_logpdf(x, m, P):
    """Return log N(x_j; m, P) (...,) at points x (..., 2) for one mean (2,) and P (2, 2)."""
    inv, det = inv2(np.asarray(P, dtype=float))
    d = x - m
    maha = np.einsum('...i,ij,...j->...', d, inv, d)  # d^T P^-1 d
    return -0.5 * maha - 0.5 * math.log(det) - LOG_2PI
