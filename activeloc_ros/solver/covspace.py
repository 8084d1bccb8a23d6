"""
Discrete covariance set C_i and the projection Pi (paper eqs. 6-10, README 'How it works').

L = {beta exp(kappa_L (j - N_L) / N_L)}, A = {exp(kappa_A (j - N_A) / N_A)},
T = {pi (j - 1) / N_T}, j = 1..N. Index 0 is the zero matrix; index
1 + (l N_A + a) N_T + t holds R_theta diag(lambda, alpha lambda) R_theta^T.
"""

from activeloc_ros.mission.model import CovSpaceConfig
import numpy as np


def eig2(cov):
    """
    Closed-form eigen-features of symmetric 2x2 matrices.

    :param cov: (..., 2, 2).
    :return: (lambda1, lambda2, theta), each (...,): lambda1 >= lambda2 and theta in [0, pi)
        the angle of the major eigenvector from the x axis (0 when lambda1 == lambda2).
    """
    cov = np.asarray(cov, dtype=float)
    a, b, d = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    mean = 0.5 * (a + d)
    half = np.hypot(0.5 * (a - d), b)
    lam1 = mean + half
    lam2 = mean - half
    theta = np.mod(0.5 * np.arctan2(2.0 * b, a - d), np.pi)
    theta = np.where(half == 0.0, 0.0, theta)
    # mod can return pi itself for -0.0 rounding; fold it back into [0, pi).
    theta = np.where(theta >= np.pi, 0.0, theta)
    return lam1, lam2, theta


CHI2_95_2DOF = 5.991464547107979  # chi-square(2) 95 % quantile


def ellipse_points(x, P, scale2: float = CHI2_95_2DOF, n: int = 96) -> np.ndarray:
    """
    Return (n + 1, 2) points of the closed ellipse (p - x)^T P^-1 (p - x) = scale2.

    The default scale2 draws the 95 % confidence ellipse of N(x, P).
    """
    vals, vecs = np.linalg.eigh(np.asarray(P, dtype=float))
    t = np.linspace(0.0, 2.0 * np.pi, n + 1)
    circle = np.stack([np.cos(t), np.sin(t)], 1) * np.sqrt(np.maximum(vals, 0.0) * scale2)
    return np.asarray(x, dtype=float) + circle @ vecs.T


def _nearest(values, grid):
    """
    Index of the nearest grid entry (smallest |difference|, first index on ties).

    `grid` is sorted ascending except possibly for its last entry (L u {0} appends 0);
    a binary search on the sorted part then compares the two neighbours, which is what
    an argmin over all entries gives, in O(log n) per value.
    """
    values = np.asarray(values, dtype=float)
    grid = np.asarray(grid, dtype=float)
    order = np.argsort(grid, kind='stable')
    sorted_grid = grid[order]
    hi = np.clip(np.searchsorted(sorted_grid, values), 1, grid.size - 1)
    lo = hi - 1
    d_lo = np.abs(values - sorted_grid[lo])
    d_hi = np.abs(values - sorted_grid[hi])
    i_lo, i_hi = order[lo], order[hi]
    # Nearer neighbour wins; on an exact tie the one with the lower original index.
    pick_hi = (d_hi < d_lo) | ((d_hi == d_lo) & (i_hi < i_lo))
    if grid.size == 1:
        return np.zeros(values.shape, dtype=np.int64)
    return np.where(pick_hi, i_hi, i_lo)


class CovarianceSet:
    """
    The finite set C (size 1 + N_L N_A N_T) and its projection.

    Attributes: lambdas (N_L,), alphas (N_A,), thetas (N_T,), matrices (C, 2, 2),
    traces (C,), beta.
    """

    def __init__(self, config: CovSpaceConfig, beta: float):
        if not (np.isfinite(beta) and beta > 0.0):
            raise ValueError(f'beta must be positive and finite, got {beta}')
        self.config = config
        self.beta = float(beta)
        n_l, n_a, n_t = config.n_lambda, config.n_alpha, config.n_theta
        j_l = np.arange(1, n_l + 1)
        j_a = np.arange(1, n_a + 1)
        j_t = np.arange(1, n_t + 1)
        self.lambdas = beta * np.exp(config.kappa_lambda * (j_l - n_l) / n_l)  # eq. 7
        self.alphas = np.exp(config.kappa_alpha * (j_a - n_a) / n_a)  # eq. 8
        self.thetas = np.pi * (j_t - 1) / n_t  # eq. 9
        self._lambda_grid = np.append(self.lambdas, 0.0)  # L u {0}
        self._theta_grid = np.append(self.thetas, np.pi)  # T u {pi}
        lam, alp, th = np.meshgrid(self.lambdas, self.alphas, self.thetas, indexing='ij')
        lam, alp, th = lam.ravel(), alp.ravel(), th.ravel()
        c, s = np.cos(th), np.sin(th)
        mats = np.zeros((1 + lam.size, 2, 2))
        lam2 = alp * lam
        # R_theta diag(l1, l2) R_theta^T
        mats[1:, 0, 0] = lam * c * c + lam2 * s * s
        mats[1:, 1, 1] = lam * s * s + lam2 * c * c
        mats[1:, 0, 1] = mats[1:, 1, 0] = (lam - lam2) * c * s
        self.matrices = mats
        self.traces = mats[:, 0, 0] + mats[:, 1, 1]
        for arr in (self.lambdas, self.alphas, self.thetas, self.matrices, self.traces):
            arr.setflags(write=False)

    @property
    def size(self) -> int:
        """Return the number of members |C| (the zero matrix included)."""
        return self.matrices.shape[0]

    def index(self, l_idx, a_idx, t_idx):
        """Flat index of (lambda, alpha, theta) grid indices (0-based)."""
        cfg = self.config
        return 1 + (np.asarray(l_idx) * cfg.n_alpha + a_idx) * cfg.n_theta + t_idx

    def project(self, cov):
        """
        Projection Pi of symmetric PSD matrices onto C (paper eq. 10).

        :param cov: (..., 2, 2).
        :return: integer indices (...,) into `matrices`.
        """
        lam1, lam2, theta = eig2(cov)
        l_idx = _nearest(lam1, self._lambda_grid)
        is_zero = l_idx == self.lambdas.size
        with np.errstate(divide='ignore', invalid='ignore'):
            alpha = np.where(lam1 > 0.0, lam2 / np.where(lam1 > 0.0, lam1, 1.0), 1.0)
        a_idx = _nearest(alpha, self.alphas)
        t_idx = _nearest(theta, self._theta_grid)
        t_idx = np.where(t_idx == self.thetas.size, 0, t_idx)  # pi maps to 0
        flat = self.index(np.where(is_zero, 0, l_idx), a_idx, t_idx)
        return np.where(is_zero, 0, flat).astype(np.int64)

    def project_matrix(self, cov):
        """Return the projected matrices Pi(cov) (..., 2, 2)."""
        return self.matrices[self.project(cov)]
