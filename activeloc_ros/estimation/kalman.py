"""
Kalman filter for a static 2-D point target, in information form.

Update (paper eq. 1b):  P+ = (P^-1 + Q^-1)^-1,   x+ = P+ (P^-1 x + Q^-1 y).

Computed without forming P^-1 or Q^-1 explicitly: with S = P + Q (the innovation
covariance) and gain K = P S^-1, P+ = P - K P = P S^-1 Q, which is the same matrix in
exact arithmetic, and then symmetrised and checked for positive definiteness.
"""

from dataclasses import dataclass
import math
from typing import Optional

from activeloc_ros.mission.spd import (
    is_positive_definite, NotPositiveDefiniteError, NotSymmetricError, symmetrized_spd,
)
from activeloc_ros.persistence import StateError, StateReader, to_json
import numpy as np


class FilterInputError(ValueError):
    """A state, measurement or covariance that the filter refuses to use."""


def check_vector(name: str, v, dim: int = 2) -> np.ndarray:
    """Return v as a finite float vector (dim,) or raise FilterInputError naming it."""
    arr = np.asarray(v, dtype=float)
    if arr.shape != (dim,):
        raise FilterInputError(f'{name} must have shape ({dim},), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise FilterInputError(f'{name} must be finite, got {arr.tolist()}')
    return arr


def check_cov(name: str, cov, dim: int = 2, max_abs: float = 1e12,
              sym_tol: float = 1e-9) -> np.ndarray:
    """
    Return cov, symmetrized, as a symmetric positive-definite (dim, dim) matrix or raise.

    Rejects non-finite entries, entries above `max_abs` (a 1e308 covariance would overflow
    every later product), asymmetry beyond `sym_tol` relative to the largest entry, and
    matrices that are not positive definite by the rule mission files obey too
    (:func:`activeloc_ros.mission.spd.symmetrized_spd`).
    """
    arr = np.asarray(cov, dtype=float)
    if arr.shape != (dim, dim):
        raise FilterInputError(f'{name} must have shape ({dim}, {dim}), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise FilterInputError(f'{name} must be finite, got {arr.tolist()}')
    scale = float(np.max(np.abs(arr)))
    if scale > max_abs:
        raise FilterInputError(f'{name} has an entry of magnitude {scale:g} > {max_abs:g}')
    try:
        return symmetrized_spd(arr, sym_tol)
    except NotSymmetricError:
        raise FilterInputError(f'{name} must be symmetric, got {arr.tolist()}') from None
    except NotPositiveDefiniteError as exc:
        raise FilterInputError(
            f'{name} must be positive definite, got {exc.matrix.tolist()}') from None


def fuse_cov(P, Q):
    """
    Fused covariance (P^-1 + Q^-1)^-1 for stacks of SPD 2x2 matrices.

    Uses the closed-form 2x2 expression P (P + Q)^-1 Q, symmetrised. No input checks: this
    is the solver's vectorised hot path, fed by matrices it built itself.

    :param P: (..., 2, 2) prior covariances.
    :param Q: (..., 2, 2) measurement covariances.
    :return: (..., 2, 2).
    """
    P = np.asarray(P, dtype=float)
    Q = np.asarray(Q, dtype=float)
    p00, p01, p10, p11 = P[..., 0, 0], P[..., 0, 1], P[..., 1, 0], P[..., 1, 1]
    q00, q01, q10, q11 = Q[..., 0, 0], Q[..., 0, 1], Q[..., 1, 0], Q[..., 1, 1]
    s00, s01, s10, s11 = p00 + q00, p01 + q01, p10 + q10, p11 + q11  # S = P + Q
    det = s00 * s11 - s01 * s10
    # A = P S^-1, with S^-1 = [[s11, -s01], [-s10, s00]] / det
    a00 = (p00 * s11 - p01 * s10) / det
    a01 = (p01 * s00 - p00 * s01) / det
    a10 = (p10 * s11 - p11 * s10) / det
    a11 = (p11 * s00 - p10 * s01) / det
    out = np.empty(np.broadcast_shapes(P.shape, Q.shape))
    # P+ = A Q = P (P + Q)^-1 Q = (P^-1 + Q^-1)^-1, symmetrised
    out[..., 0, 0] = a00 * q00 + a01 * q10
    out[..., 1, 1] = a10 * q01 + a11 * q11
    off = 0.5 * ((a00 * q01 + a01 * q11) + (a10 * q00 + a11 * q10))
    out[..., 0, 1] = off
    out[..., 1, 0] = off
    return out


def chi2_gate(probability: float, dof: int = 2) -> float:
    """Return the chi-square threshold that a true Mahalanobis distance^2 stays below."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f'gate probability must be in (0, 1), got {probability}')
    if dof == 2:
        return -2.0 * math.log1p(-probability)  # P(d^2 > x) = exp(-x / 2) for 2 dof
    # scipy.stats takes ~0.4 s to import: only the nodes' rare other dof pay for it.
    from scipy import stats
    return float(stats.chi2.ppf(probability, dof))


# Lock-out recovery: after this many consecutive gate rejections the filter restarts from the
# rejected measurement with its covariance inflated, so a wrong early estimate (e.g. one
# heavy-tailed stereo point) cannot lock a target out for good.
MAX_CONSECUTIVE_REJECTIONS = 5
REINIT_INFLATION = 10.0


@dataclass
class UpdateResult:
    """
    Outcome of one update.

    accepted: fused (or re-initialised from) the measurement; mahalanobis2: squared
    Mahalanobis distance of the innovation; reinitialised: the state was reset from the
    measurement after too many consecutive gate rejections.
    """

    accepted: bool
    mahalanobis2: float
    reason: str = ''
    reinitialised: bool = False


class StaticTargetKF:
    """
    Static 2-D target filter: state x (2,), covariance P (2, 2).

    :param x: prior mean (2,).
    :param P: prior covariance (2, 2), symmetric positive definite.
    :param gate: chi-square threshold on the innovation's squared Mahalanobis distance,
        or None to fuse everything.
    :param max_rejections: consecutive gate rejections after which the filter restarts
        from the measurement, x = y, P = inflation Q (None: never).
    :param inflation: covariance inflation of that restart.
    """

    def __init__(self, x, P, gate: Optional[float] = None,
                 max_rejections: Optional[int] = MAX_CONSECUTIVE_REJECTIONS,
                 inflation: float = REINIT_INFLATION):
        self.x = check_vector('prior mean', x)
        self.P = check_cov('prior covariance', P)
        if gate is not None and not (np.isfinite(gate) and gate > 0.0):
            raise ValueError(f'gate must be a positive finite threshold, got {gate}')
        if max_rejections is not None and max_rejections < 1:
            raise ValueError(f'max_rejections must be >= 1 or None, got {max_rejections}')
        if not (np.isfinite(inflation) and inflation >= 1.0):
            raise ValueError(f'inflation must be finite and >= 1, got {inflation}')
        self.gate = gate
        self.max_rejections = max_rejections
        self.inflation = float(inflation)
        self.n_fused = 0
        self.consecutive_rejections = 0
        self.n_reinitialised = 0

    def innovation(self, y, Q):
        """Return (nu, S): innovation y - x (2,) and its covariance P + Q (2, 2)."""
        return y - self.x, self.P + Q

    def update(self, y, Q) -> UpdateResult:
        """
        Fuse measurement y (2,) with covariance Q (2, 2).

        Raises FilterInputError for a malformed y or Q (the state is left unchanged).
        Returns accepted=False, without changing the state, when the gate rejects it.
        """
        y = check_vector('measurement', y)
        Q = check_cov('measurement covariance', Q)
        nu, S = self.innovation(y, Q)
        m2 = float(nu @ np.linalg.solve(S, nu))  # d^2 = nu^T S^-1 nu
        if self.gate is not None and m2 > self.gate:
            self.consecutive_rejections += 1
            if self.max_rejections is not None and \
                    self.consecutive_rejections >= self.max_rejections:
                P_new = check_cov('re-initialised covariance', self.inflation * Q)
                self.x, self.P = y.copy(), P_new  # x = y, P = inflation Q
                self.consecutive_rejections = 0
                self.n_reinitialised += 1
                return UpdateResult(True, m2, f're-initialised from the measurement after '
                                    f'{self.max_rejections} consecutive gate rejections',
                                    reinitialised=True)
            return UpdateResult(False, m2, f'outside gate: d^2 = {m2:.3g} > {self.gate:.3g}')
        K = np.linalg.solve(S.T, self.P.T).T  # K = P S^-1
        x_new = self.x + K @ nu  # x+ = x + K (y - x)
        P_new = fuse_cov(self.P, Q)  # P+ = (P^-1 + Q^-1)^-1
        if not (np.all(np.isfinite(x_new)) and np.all(np.isfinite(P_new))):
            return UpdateResult(False, m2, 'posterior not finite')
        if not is_positive_definite(P_new):
            return UpdateResult(False, m2, 'posterior covariance not positive definite')
        self.x, self.P = x_new, P_new
        self.n_fused += 1
        self.consecutive_rejections = 0
        return UpdateResult(True, m2)

    # --- crash-safe state (activeloc_ros.persistence) -------------------------------------
    def state(self) -> dict:
        """Return the filter's state as a JSON tree (restore() continues from it exactly)."""
        return to_json({
            'type': 'world_kf', 'gate': self.gate, 'max_rejections': self.max_rejections,
            'inflation': self.inflation, 'x': self.x.tolist(), 'P': self.P.tolist(),
            'n_fused': self.n_fused, 'consecutive_rejections': self.consecutive_rejections,
            'n_reinitialised': self.n_reinitialised,
        }, 'world_kf')

    def restore(self, state, where: str = 'filter') -> None:
        """
        Continue from `state` (of :meth:`state`), validated whole before anything changes.

        Raises StateError (a ValueError) naming the field for a malformed state, or one
        written by a filter configured otherwise (gate, lock-out bound, inflation).
        """
        r = StateReader(state, where)
        r.same('type', 'world_kf', 'this filter (a world-frame KF)')
        r.same('gate', self.gate)
        r.same('max_rejections', self.max_rejections)
        r.same('inflation', self.inflation)
        x, P = r.numbers('x', (2,)), state_cov(r, 'P')
        n_fused = r.integer('n_fused', 0)
        bound = None if self.max_rejections is None else self.max_rejections - 1
        consecutive = r.integer('consecutive_rejections', 0, bound)
        n_reinitialised = r.integer('n_reinitialised', 0)
        self.x, self.P = x, P
        self.n_fused, self.consecutive_rejections = n_fused, consecutive
        self.n_reinitialised = n_reinitialised


def state_cov(reader: StateReader, key: str, optional: bool = False) -> Optional[np.ndarray]:
    """
    Return the covariance (2, 2) in field `key` of a state, exactly as stored.

    It must pass :func:`check_cov` (symmetric, positive definite, bounded); unlike
    check_cov the stored bits are kept, so a restored filter continues bit for bit.
    """
    P = reader.numbers(key, (2, 2), optional)
    if P is not None:
        try:
            check_cov(reader.path(key), P)
        except FilterInputError as exc:
            raise StateError(str(exc)) from None
    return P


def kf_update(x, P, y, Q):
    """
    Procedural form of one information-form update.

    :return: (x+ (2,), P+ (2, 2)).
    """
    kf = StaticTargetKF(x, P)
    kf.update(y, Q)
    return kf.x, kf.P
