"""
Pixel-space estimator for a static 2-D target seen by a stereo rig (README, 'How it works').

State: the target's world position x (2,) with covariance P (2, 2). Observation: the pixel
columns z = (u_L, u_R) (2,) with independent N(0, sigma^2) noise on each. Model, from the
rig centre c (2,) and heading h:

    [X, Z] = R(h)^T (x - c),   h(x) = (f (X + b/2) / Z, f (X - b/2) / Z)

with Jacobian H = J_cam R(h)^T, J_cam = (1 / Z) [[f, -u_L], [f, -u_R]].

Both methods find the MAP estimate by (Gauss-)Newton iterations and gate in pixel space on
the innovation at the prior, nu = z - h(x), S = H P H^T + sigma^2 I (2 dof):

* ``iekf``: iterated EKF. Minimises the cost of one update,
  J(x) = 1/2 |x - x_prior|^2_{P^-1} + 1/2 |z - h(x)|^2 / sigma^2, with the Jacobian at the
  iterate; P from the Joseph form at the converged iterate.
* ``batch`` (default): the same iterations on the cost of the ORIGINAL prior and every fused
  measurement, all re-linearised at the current iterate (a static target makes this exact
  and cheap); P is the inverse Hessian of that cost at the optimum (the Laplace
  approximation; the Gauss-Newton information if the exact Hessian is not positive
  definite). A far view linearised where the target was once believed to be stops
  distorting P once closer views have moved the estimate. The history is bounded: beyond
  ``max_batch`` measurements the oldest is folded into the prior, linearised at the
  current estimate.

Lock-out recovery as in StaticTargetKF: after ``max_rejections`` gate rejections in a row
the filter restarts from its initial prior and the rejected measurement alone.

A UKF (5 sigma points, kappa = 1) was measured too and is not provided: linearised once at
the prior it misses the ray direction of an off-axis target, and on paper_single (200
seeds, pixel noise) 62 % of its final estimates were beyond their 99.9 % ellipse.

A triangulated stereo point y and the rig pose give back the pixels exactly:
``pixels_from_point(stereo, y, c, h) = project(world_to_camera(y, c, h))``.

Rig pose uncertainty (``update_point(..., pose_cov=S)``, S (3, 3) over (c_x, c_y, h)): the
pixel noise of that measurement becomes R = sigma^2 I + J_u S J_u^T, J_u = d u / d(c, h)
at the prior estimate (:func:`~activeloc_ros.estimation.rig_pose.pixel_pose_jacobian`),
and every sum over measurements above weighs its residual with R^-1 instead of
1 / sigma^2. Without it (None) the updates are exactly the ones above.
"""

import math
from typing import List, Optional, Tuple

from activeloc_ros.estimation.kalman import (
    check_cov, check_vector, FilterInputError, MAX_CONSECUTIVE_REJECTIONS, state_cov,
    StaticTargetKF, UpdateResult,
)
from activeloc_ros.estimation.rig_pose import filter_pose_cov, pixel_pose_covariance
from activeloc_ros.estimation.stereo import rotation, StereoModel, world_to_camera
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.persistence import StateError, StateReader, to_json
import numpy as np

METHODS = ('batch', 'iekf')

MIN_DEPTH_M = 1e-6
"""Points with a camera depth Z at or below this (m) count as behind the camera."""

# (z (2,), centre (2,), heading, pixel covariance R (2, 2) or None for sigma^2 I)
Measurement = Tuple[np.ndarray, np.ndarray, float, Optional[np.ndarray]]


def pixels_from_point(stereo: StereoModel, y, centre, heading) -> np.ndarray:
    """
    Recover the pixel columns (u_L, u_R) (2,) that triangulate to world point y (2,).

    Triangulation inverts projection for a positive disparity, so this is
    project(world_to_camera(y, centre, heading)), exact up to rounding.
    """
    return stereo.project(world_to_camera(y, centre, heading))


def _check_heading(heading) -> float:
    try:
        value = float(heading)
    except (TypeError, ValueError):
        raise FilterInputError(f'heading must be a number, got {heading!r}') from None
    if not math.isfinite(value):
        raise FilterInputError(f'heading must be finite, got {value!r}')
    return value


def _inverse_spd(A) -> np.ndarray:
    """Return A^-1 (2, 2) of an SPD A via Cholesky, symmetric by construction."""
    L_inv = np.linalg.inv(np.linalg.cholesky(A))  # raises LinAlgError if A is not PD
    return L_inv.T @ L_inv  # A^-1 = (L L^T)^-1 = L^-T L^-1


class PixelStereoFilter:
    """
    Static 2-D target filter fed with stereo pixels: state x (2,), covariance P (2, 2).

    :param x: prior mean (2,).
    :param P: prior covariance (2, 2), symmetric positive definite.
    :param sensor: the stereo rig (SensorConfig or StereoModel); sigma is its pixel noise.
    :param gate: chi-square threshold (2 dof) on the pixel innovation's squared Mahalanobis
        distance, or None to fuse everything.
    :param method: 'batch' or 'iekf' (see the module docstring).
    :param max_iterations: MAP iterations before an update is refused.
    :param step_tol: convergence threshold on the MAP step, in the posterior metric
        sqrt(dx^T A dx) with A the Gauss-Newton information (a fraction of a posterior
        standard deviation).
    :param max_batch: measurements kept by the batch method before the oldest is folded
        into the prior.
    :param max_rejections: consecutive gate rejections after which the filter restarts
        from its initial prior and the rejected measurement alone (the lock-out recovery
        of :class:`~activeloc_ros.estimation.kalman.StaticTargetKF`; None: never).
    """

    def __init__(self, x, P, sensor, gate: Optional[float] = None, method: str = 'batch',
                 max_iterations: int = 50, step_tol: float = 1e-9, max_batch: int = 64,
                 max_rejections: Optional[int] = MAX_CONSECUTIVE_REJECTIONS):
        self.x = check_vector('prior mean', x)
        self.P = check_cov('prior covariance', P)
        if gate is not None and not (np.isfinite(gate) and gate > 0.0):
            raise ValueError(f'gate must be a positive finite threshold, got {gate}')
        if method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {method!r}')
        if max_iterations < 1:
            raise ValueError(f'max_iterations must be >= 1, got {max_iterations}')
        if not (math.isfinite(step_tol) and step_tol > 0.0):
            raise ValueError(f'step_tol must be positive and finite, got {step_tol}')
        if max_batch < 1:
            raise ValueError(f'max_batch must be >= 1, got {max_batch}')
        if max_rejections is not None and max_rejections < 1:
            raise ValueError(f'max_rejections must be >= 1 or None, got {max_rejections}')
        self.stereo = sensor if isinstance(sensor, StereoModel) else StereoModel(sensor)
        if not (math.isfinite(self.stereo.sigma) and self.stereo.sigma > 0.0):
            raise ValueError(f'pixel sigma must be positive and finite, got {self.stereo.sigma}')
        self.gate = gate
        self.method = method
        self.max_iterations = int(max_iterations)
        self.step_tol = float(step_tol)
        self.max_batch = int(max_batch)
        self.max_rejections = max_rejections
        self.n_fused = 0
        self.consecutive_rejections = 0
        self.n_reinitialised = 0
        self.iterations = 0  # MAP iterations of the last update
        self._initial = (self.x.copy(), self.P.copy())
        self._x0, self._P0 = self.x.copy(), self.P.copy()  # batch: prior of the history
        self._history: List[Measurement] = []

    @property
    def sigma(self) -> float:
        """Return the pixel noise standard deviation (px)."""
        return self.stereo.sigma

    # --- model ----------------------------------------------------------------------------
    def measure(self, x, centre, heading) -> Tuple[np.ndarray, np.ndarray, float]:
        """
        Return (h(x) (2,), H (2, 2), Z) of the pixel model at world point x (2,).

        h and H are NaN when x is behind the camera (Z <= MIN_DEPTH_M).
        """
        cam = world_to_camera(x, centre, heading)
        depth = float(cam[1])
        if not depth > MIN_DEPTH_M:
            return np.full(2, np.nan), np.full((2, 2), np.nan), depth
        uv = self.stereo.project(cam)  # u = f (X +- b/2) / Z
        j_cam = np.array([[self.stereo.f, -uv[0]],
                          [self.stereo.f, -uv[1]]]) / depth  # d(u_L, u_R) / d(X, Z)
        H = j_cam @ rotation(heading).T  # d(X, Z) / dx = R(h)^T
        return uv, H, depth

    def pixels_from_point(self, y, centre, heading) -> np.ndarray:
        """Recover (u_L, u_R) (2,) from a triangulated world point y (2,) and the rig pose."""
        return pixels_from_point(self.stereo, y, centre, heading)

    def innovation(self, z, centre, heading, R=None) -> Tuple[np.ndarray, np.ndarray]:
        """
        Return (nu (2,), S (2, 2)) at the prior: nu = z - h(x), S = H P H^T + R.

        R (2, 2) is the pixel noise covariance, sigma^2 I if None. Both are NaN when the
        prior mean is behind the camera.
        """
        uv, H, _ = self.measure(self.x, centre, heading)
        R = self.sigma ** 2 * np.eye(2) if R is None else R
        S = H @ self.P @ H.T + R  # S = H P H^T + R
        return np.asarray(z, dtype=float) - uv, 0.5 * (S + S.T)

    # --- updates --------------------------------------------------------------------------
    def update_point(self, y, centre, heading, pose_cov=None) -> UpdateResult:
        """
        Fuse a triangulated world point y (2,) seen from (centre (2,), heading).

        :param pose_cov: covariance (3, 3) of that rig pose over (c_x, c_y, h), or None
            (exact): R = sigma^2 I + J_u S J_u^T at y (module docstring).

        Raises FilterInputError, leaving the state unchanged, for non-finite inputs, a bad
        pose covariance and a point behind the camera of that pose (no stereo pair
        triangulates there).
        """
        y = check_vector('measurement', y)
        centre = check_vector('rig centre', centre)
        heading = _check_heading(heading)
        if not world_to_camera(y, centre, heading)[1] > MIN_DEPTH_M:
            raise FilterInputError('measurement is behind the camera of its rig pose')
        R = None
        S = filter_pose_cov(pose_cov)
        if S is not None:
            # R = sigma^2 I + J_u S J_u^T, J_u at the prior estimate (at y if it is behind
            # the camera): J_u's position part scales with 1 / depth, and a far y's depth
            # can be off by half
            at = self.x if world_to_camera(self.x, centre, heading)[1] > MIN_DEPTH_M else y
            R = self.sigma ** 2 * np.eye(2) + pixel_pose_covariance(self.stereo, at, centre,
                                                                    heading, S)
        return self.update_pixels(self.pixels_from_point(y, centre, heading), centre, heading,
                                  R)

    def update_pixels(self, z, centre, heading, R=None) -> UpdateResult:
        """
        Fuse the pixel columns z = (u_L, u_R) (2,) seen from (centre (2,), heading).

        :param R: pixel noise covariance (2, 2) of this measurement (None: sigma^2 I).

        Raises FilterInputError for a malformed or non-finite z, centre or heading (the
        state is left unchanged). Returns accepted=False, without changing the state, when
        the gate rejects it, the prior mean is behind the camera, the iterations find no
        descent step in front of the cameras or do not converge, or the posterior is not
        finite and positive definite. The `max_rejections`-th gate rejection in a row
        restarts the filter instead (accepted=True, reinitialised=True).
        """
        z = check_vector('pixels', z)
        centre = check_vector('rig centre', centre)
        heading = _check_heading(heading)
        if R is not None:
            R = check_cov('pixel covariance', R)
        self.iterations = 0
        nu, S = self.innovation(z, centre, heading, R)
        if not np.all(np.isfinite(S)):
            return UpdateResult(False, math.nan, 'prior mean behind the camera')
        m2 = float(nu @ np.linalg.solve(S, nu))  # d^2 = nu^T S^-1 nu
        new = (z, centre, heading, R)
        if self.gate is not None and m2 > self.gate:
            self.consecutive_rejections += 1
            if self.max_rejections is not None and \
                    self.consecutive_rejections >= self.max_rejections:
                return self._restart(new, m2)
            return UpdateResult(False, m2, f'outside gate: d^2 = {m2:.3g} > {self.gate:.3g}')
        if self.method == 'iekf':
            post = self._solve_map(self.x, self.P, [new], self.x)
        else:
            post = self._solve_map(self._x0, self._P0, self._history + [new], self.x)
        reason = self._check_posterior(post)
        if reason:
            return UpdateResult(False, m2, reason)
        self.x, self.P = post[0], 0.5 * (post[1] + post[1].T)
        if self.method == 'batch':
            self._history.append(new)
            if len(self._history) > self.max_batch:
                self._fold_oldest()
        self.n_fused += 1
        self.consecutive_rejections = 0
        return UpdateResult(True, m2)

    @staticmethod
    def _check_posterior(post) -> str:
        """Return why a (x, P) result or refusal string is unusable ('' if it is usable)."""
        if isinstance(post, str):
            return post
        x_new, P_new = post
        if not (np.all(np.isfinite(x_new)) and np.all(np.isfinite(P_new))):
            return 'posterior not finite'
        if not _is_pd(0.5 * (P_new + P_new.T)):
            return 'posterior covariance not positive definite'
        return ''

    def _restart(self, new: Measurement, m2: float) -> UpdateResult:
        """Lock-out recovery: restart from the initial prior and measurement `new` alone."""
        x0, P0 = self._initial
        post = self._solve_map(x0, P0, [new], x0)
        reason = self._check_posterior(post)
        if reason:
            return UpdateResult(False, m2, f'restart after {self.max_rejections} consecutive '
                                f'gate rejections failed: {reason}')
        self.x, self.P = post[0], 0.5 * (post[1] + post[1].T)
        self._x0, self._P0 = x0.copy(), P0.copy()
        self._history = [new] if self.method == 'batch' else []
        self.consecutive_rejections = 0
        self.n_reinitialised += 1
        return UpdateResult(True, m2, f're-initialised from the prior and the measurement after '
                            f'{self.max_rejections} consecutive gate rejections',
                            reinitialised=True)

    def rebase(self, x, P) -> None:
        """
        Replace the state by N(x, P), which becomes the prior of the batch.

        For an update the pixel cost cannot hold (a miss's moment match): the history is
        folded into the new prior. The lock-out recovery still restarts from the initial
        prior.
        """
        self.x = check_vector('rebased mean', x)
        self.P = check_cov('rebased covariance', P)
        self._x0, self._P0 = self.x.copy(), self.P.copy()
        self._history = []

    # --- crash-safe state (activeloc_ros.persistence) -------------------------------------
    def state(self) -> dict:
        """Return the filter's state as a JSON tree (restore() continues from it exactly)."""
        return to_json({
            'type': 'pixel_filter', 'method': self.method, 'gate': self.gate,
            'max_iterations': self.max_iterations, 'step_tol': self.step_tol,
            'max_batch': self.max_batch, 'max_rejections': self.max_rejections,
            'sigma': self.sigma, 'x': self.x.tolist(), 'P': self.P.tolist(),
            'initial_x': self._initial[0].tolist(), 'initial_P': self._initial[1].tolist(),
            'prior_x': self._x0.tolist(), 'prior_P': self._P0.tolist(),
            'history': [{'z': m[0].tolist(), 'centre': m[1].tolist(), 'heading': m[2],
                         'R': None if m[3] is None else m[3].tolist()}
                        for m in self._history],
            'n_fused': self.n_fused, 'consecutive_rejections': self.consecutive_rejections,
            'n_reinitialised': self.n_reinitialised, 'iterations': self.iterations,
        }, 'pixel_filter')

    def restore(self, state, where: str = 'filter') -> None:
        """
        Continue from `state` (of :meth:`state`), validated whole before anything changes.

        Raises StateError (a ValueError) naming the field for a malformed state, or one
        written by a filter configured otherwise (method, gate, iterations, sigma, ...).
        """
        r = StateReader(state, where)
        r.same('type', 'pixel_filter', 'this filter (a pixel-space filter)')
        for key in ('method', 'gate', 'max_iterations', 'step_tol', 'max_batch',
                    'max_rejections', 'sigma'):
            r.same(key, getattr(self, key))
        x, P = r.numbers('x', (2,)), state_cov(r, 'P')
        initial = (r.numbers('initial_x', (2,)), state_cov(r, 'initial_P'))
        x0, P0 = r.numbers('prior_x', (2,)), state_cov(r, 'prior_P')
        history = []
        for item in r.readers('history'):
            history.append((item.numbers('z', (2,)), item.numbers('centre', (2,)),
                            item.number('heading'), state_cov(item, 'R', optional=True)))
        if self.method == 'iekf' and history:
            raise StateError(f'{r.path("history")}: the iekf method keeps no history')
        bound = None if self.max_rejections is None else self.max_rejections - 1
        counts = [r.integer('n_fused', 0), r.integer('consecutive_rejections', 0, bound),
                  r.integer('n_reinitialised', 0),
                  r.integer('iterations', 0, self.max_iterations)]
        self.x, self.P, self._initial, self._x0, self._P0 = x, P, initial, x0, P0
        self._history = history
        self.n_fused, self.consecutive_rejections, self.n_reinitialised, self.iterations = \
            counts

    def _fold_oldest(self) -> None:
        """Fold the oldest batch measurement into the prior, linearised at the estimate x."""
        z, centre, heading, R = self._history[0]
        uv, H, _ = self.measure(self.x, centre, heading)
        info0 = _inverse_spd(self._P0)
        r2 = self.sigma ** 2
        M = np.eye(2) if R is None else r2 * _inverse_spd(R)  # sigma^2 R^-1
        if R is None:
            info = info0 + H.T @ H / r2  # P0'^-1 = P0^-1 + H^T H / sigma^2
        else:
            info = info0 + H.T @ M @ H / r2  # P0'^-1 = P0^-1 + H^T R^-1 H
        try:
            P0 = _inverse_spd(0.5 * (info + info.T))
        except np.linalg.LinAlgError:
            return  # keep the measurement in the history instead
        # x0' = P0' (P0^-1 x0 + H^T (z - h(x) + H x) / sigma^2): the EKF update at x
        self._x0 = P0 @ (info0 @ self._x0 + H.T @ M @ (z - uv + H @ self.x) / r2)
        self._P0 = P0
        self._history.pop(0)

    # --- MAP by Newton / Gauss-Newton -----------------------------------------------------
    # Measurements are stacked here: z (n, 2), centres (n, 2), headings (n,), and the
    # weights M = sigma^2 R^-1 (n, 2, 2) of the residuals, None when every R is sigma^2 I.
    def _cost(self, x, x0, L0, stack) -> float:
        """Return 1/2 |x - x0|^2_{P0^-1} + 1/2 sum r^T R^-1 r, r = z - h(x) (inf if behind)."""
        z, centres, headings, M = stack
        w = np.linalg.solve(L0, x - x0)  # |x - x0|^2_{P0^-1} = |L0^-1 (x - x0)|^2
        cam = world_to_camera(x, centres, headings)  # (n, 2)
        if not np.all(cam[:, 1] > MIN_DEPTH_M):
            return math.inf
        r = z - self.stereo.project(cam)  # r = z - h(x), (n, 2)
        if M is not None:
            r_m = np.einsum('nij,nj->ni', M, r)  # M r
            return 0.5 * float(w @ w) + 0.5 * float(np.sum(r * r_m)) / self.sigma ** 2
        return 0.5 * float(w @ w) + 0.5 * float(np.sum(r * r)) / self.sigma ** 2

    def _linearise(self, x, x0, info0, stack):
        """
        Return (grad (2,), A_GN (2, 2), A (2, 2)) of the MAP cost at x (in front of all).

        A = A_GN - sum_k sum_j r_kj grad^2 h_kj / sigma^2 is the exact Hessian. With
        a = X +- b/2 and u = f a / Z: d2u/dX2 = 0, d2u/dXdZ = -f / Z^2, d2u/dZ2 =
        2 f a / Z^3; in the world frame grad^2 h = R(h) grad^2_cam h R(h)^T. With weights
        M = sigma^2 R^-1, r becomes M r in the gradient and the curvature, and H^T H
        becomes H^T M H.
        """
        z, centres, headings, M = stack
        r2, f, half_b = self.sigma ** 2, self.stereo.f, 0.5 * self.stereo.b
        cam = world_to_camera(x, centres, headings)  # (n, 2)
        X, Z = cam[:, 0], cam[:, 1]
        uv = self.stereo.project(cam)
        r = z - uv  # (n, 2)
        rot = rotation(headings)  # (n, 2, 2)
        j_cam = np.stack([np.stack([np.full_like(Z, f), -uv[:, 0]], -1),
                          np.stack([np.full_like(Z, f), -uv[:, 1]], -1)], -2) / Z[:, None, None]
        H = j_cam @ np.swapaxes(rot, -1, -2)  # H = J_cam R(h)^T, (n, 2, 2)
        Ht = np.swapaxes(H, -1, -2)
        HtH = Ht @ H
        if M is not None:
            r = np.einsum('nij,nj->ni', M, r)  # sigma^2 R^-1 r
            HtH = Ht @ M @ H  # H^T sigma^2 R^-1 H
        grad = info0 @ (x - x0) - np.einsum('nij,nj->i', Ht, r) / r2  # P0^-1 dx - H^T r / s^2
        info = info0 + np.sum(HtH, axis=0) / r2  # A_GN = P0^-1 + sum H^T H / sigma^2
        off = f / Z ** 2 * (r[:, 0] + r[:, 1])  # -sum_j r_j d2u_j/dXdZ
        zz = -2.0 * f / Z ** 3 * (r[:, 0] * (X + half_b) + r[:, 1] * (X - half_b))
        hess_cam = np.stack([np.stack([np.zeros_like(Z), off], -1),
                             np.stack([off, zz], -1)], -2)
        curvature = np.sum(rot @ hess_cam @ np.swapaxes(rot, -1, -2), axis=0) / r2
        info = 0.5 * (info + info.T)
        return grad, info, info + 0.5 * (curvature + curvature.T)

    def _solve_map(self, x0, P0, measurements, start):
        """
        Minimise the MAP cost of prior N(x0, P0) and `measurements` (z, centre, heading).

        Each iteration solves A dx = -grad with the exact (Newton) Hessian A when it is
        positive definite, else with the Gauss-Newton information A_GN: a far measurement
        that disagrees with the prior is a large-residual problem, where plain Gauss-Newton
        converges only linearly (about 0.85 per iteration, measured on hex10). Both steps
        descend; a backtracking line search halves the step until the cost decreases, so
        no iterate leaves the half-plane in front of any camera. Converged when the step
        is below `step_tol` in the metric of A_GN.

        :return: (x (2,), P (2, 2)) at the optimum, or a refusal reason (str).
        """
        try:
            L0 = np.linalg.cholesky(P0)
            info0 = _inverse_spd(P0)
        except np.linalg.LinAlgError:
            return 'prior covariance not positive definite'
        weights = None
        if any(m[3] is not None for m in measurements):
            weights = np.array([np.eye(2) if m[3] is None else
                                self.sigma ** 2 * _inverse_spd(m[3]) for m in measurements])
        stack = (np.array([m[0] for m in measurements]), np.array([m[1] for m in measurements]),
                 np.array([m[2] for m in measurements]), weights)
        x = np.array(start, dtype=float)
        cost = self._cost(x, x0, L0, stack)
        if not math.isfinite(cost):
            return 'starting point behind the camera'
        for it in range(1, self.max_iterations + 1):
            self.iterations = it
            grad, info, hessian = self._linearise(x, x0, info0, stack)
            try:
                step = -np.linalg.solve(hessian, grad) if _is_pd(hessian) else \
                    -np.linalg.solve(info, grad)  # A dx = -grad
            except np.linalg.LinAlgError:
                return 'singular information matrix'
            size = math.sqrt(max(float(step @ info @ step), 0.0))  # |dx| in the A_GN metric
            if size <= self.step_tol:
                x = x + step
                break
            alpha, new_cost = 1.0, math.inf
            while alpha >= 1e-10:
                new_cost = self._cost(x + alpha * step, x0, L0, stack)
                if new_cost <= cost:
                    break
                alpha *= 0.5
            if not new_cost <= cost:
                if size <= 1e3 * self.step_tol:
                    break  # at the rounding floor of the cost: converged
                return 'no descent step in front of the camera'
            x, cost = x + alpha * step, new_cost
            if alpha * size <= self.step_tol:
                break
        else:
            return f'MAP iterations did not converge in {self.max_iterations}'
        return x, self._posterior_cov(x, x0, P0, info0, stack)

    def _posterior_cov(self, x, x0, P0, info0, stack) -> np.ndarray:
        """Return P (2, 2) at the optimum x (see the module docstring for each method)."""
        if self.method == 'iekf':
            r2 = self.sigma ** 2
            _, H, _ = self.measure(x, stack[1][0], stack[2][0])
            if stack[3] is None:
                S = H @ P0 @ H.T + r2 * np.eye(2)  # S = H P H^T + R
                K = np.linalg.solve(S.T, (P0 @ H.T).T).T  # K = P H^T S^-1
                A = np.eye(2) - K @ H
                return A @ P0 @ A.T + r2 * K @ K.T  # Joseph: (I - K H) P (I - K H)^T + K R K^T
            R = r2 * _inverse_spd(stack[3][0])  # R = sigma^2 M^-1
            S = H @ P0 @ H.T + R  # S = H P H^T + R
            K = np.linalg.solve(S.T, (P0 @ H.T).T).T  # K = P H^T S^-1
            A = np.eye(2) - K @ H
            return A @ P0 @ A.T + K @ R @ K.T  # Joseph: (I - K H) P (I - K H)^T + K R K^T
        _, info, hessian = self._linearise(x, x0, info0, stack)
        return _inverse_spd(hessian if _is_pd(hessian) else info)  # P = A^-1


def _is_pd(A) -> bool:
    try:
        np.linalg.cholesky(A)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(np.isfinite(A)))


ESTIMATORS = {'world': None, 'pixel': 'batch', 'pixel_iekf': 'iekf'}
"""Estimator names of the direct loop and the bench -> pixel method (None: world-frame KF)."""


def make_target_filter(estimator: str, x, P, sensor: SensorConfig,
                       gate: Optional[float] = None,
                       max_rejections: Optional[int] = MAX_CONSECUTIVE_REJECTIONS):
    """
    Build one target's filter by estimator name (see :data:`ESTIMATORS`).

    'world' gives the world-frame :class:`~activeloc_ros.estimation.kalman.StaticTargetKF`
    (fed (y, Q) with ``update``); the others a :class:`PixelStereoFilter` (fed the
    triangulated point and the rig pose with ``update_point``). `max_rejections` is both
    filters' lock-out recovery bound (None: never restart).
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f'estimator must be one of {tuple(ESTIMATORS)}, got {estimator!r}')
    if ESTIMATORS[estimator] is None:
        return StaticTargetKF(x, P, gate=gate, max_rejections=max_rejections)
    return PixelStereoFilter(x, P, sensor, gate=gate, method=ESTIMATORS[estimator],
                             max_rejections=max_rejections)
