"""
Consistency of the pixel-space stereo estimator (``estimation/pixel_filter.py``).

Its covariance is the inverse Hessian of the negative log posterior at a stationary MAP
(central differences in whitened coordinates, telling the exact Hessian from
Gauss-Newton); its gate refuses the fraction 1 - p of consistent measurements (exact
binomial bounds); after fused measurements a restart starts from the initial prior; and
over seeded paper_single missions its final NEES is chi-square-like. The pixel model is
written out again here without stereo.py. Plain pytest, no rclpy.
"""

import math

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.estimation.kalman import chi2_gate
from activeloc_ros.estimation.pixel_filter import PixelStereoFilter
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.solver.precompute import precompute
import numpy as np
import pytest
from scipy import stats

SENSOR = SensorConfig(pixel_sigma_px=0.6)  # f = 731 px, b = 0.05 m, d_min = 1 px; sigma != 1
# so that a wrong power or product of sigma shows
STEREO = StereoModel(SENSOR)
F, B, SIGMA = SENSOR.focal_px, SENSOR.baseline_m, SENSOR.pixel_sigma_px


def _h(x, centre, heading) -> np.ndarray:
    """Return h(x) = (u_L, u_R) of world point x, the model written out without stereo.py."""
    dx, dy = np.asarray(x, dtype=float) - centre
    s, c = math.sin(heading), math.cos(heading)
    X, Z = s * dx - c * dy, c * dx + s * dy  # [X, Z] = R(h)^T (x - c)
    return np.array([F * (X + 0.5 * B) / Z, F * (X - 0.5 * B) / Z])  # u = f (X +- b/2) / Z


def _neg_log_posterior(x, x0, P0, measurements) -> float:
    """Return 1/2 (x - x0)^T P0^-1 (x - x0) + sum_k 1/2 |z_k - h_k(x)|^2 / sigma^2."""
    d = x - x0
    cost = 0.5 * float(d @ np.linalg.solve(P0, d))
    for z, centre, heading in measurements:
        r = z - _h(x, centre, heading)
        cost += 0.5 * float(r @ r) / SIGMA ** 2
    return cost


def _whitened_derivatives(fun, x, L, step=1e-3):
    """
    Return (gradient (2,), Hessian (2, 2)) of g(s) = fun(x + L s) at s = 0.

    Central differences with step `step` in s. With P = L L^T the filter's covariance, s is
    in posterior standard deviations: grad_s = L^T grad_x, and P = (grad_x^2)^-1 exactly
    when grad_s^2 = L^T grad_x^2 L = I.
    """
    def g(s):
        return fun(x + L @ s)

    e = step * np.eye(2)
    grad = np.array([(g(e[i]) - g(-e[i])) / (2.0 * step) for i in range(2)])
    hess = np.array([[(g(e[i] + e[j]) - g(e[i] - e[j]) - g(e[j] - e[i]) + g(-e[i] - e[j]))
                      / (4.0 * step ** 2) for j in range(2)] for i in range(2)])
    return grad, hess


def _gauss_newton_information(x, x0, P0, measurements, step=1e-6) -> np.ndarray:
    """Return P0^-1 + sum_k J_k^T J_k / sigma^2, J_k = dh_k/dx by central differences."""
    info = np.linalg.inv(P0)
    for _, centre, heading in measurements:
        J = np.column_stack([(_h(x + e, centre, heading) - _h(x - e, centre, heading))
                             / (2.0 * step) for e in step * np.eye(2)])
        info = info + J.T @ J / SIGMA ** 2
    return info


def _close_views(rng, n_views):
    """
    Return (x0, P0, measurements) of a seeded case with views 0.5-1.2 m from the target.

    The views are off-axis by up to 0.6 rad, from bearings within 0.4 rad of each other,
    and the prior mean is 2 prior stds off the truth. The prior pull leaves pixel residuals
    r at the MAP, and close up the curvature term sum r d2u/dZ2 = sum r 2 f (X +- b/2) / Z^3
    of the Hessian is large.
    """
    truth = rng.uniform(-3.0, 3.0, size=2)
    sigma0 = rng.uniform(0.05, 0.1)
    away = rng.uniform(0.0, 2.0 * math.pi)
    x0 = truth + 2.0 * sigma0 * np.array([math.cos(away), math.sin(away)])
    bearing0 = rng.uniform(0.0, 2.0 * math.pi)
    measurements = []
    for _ in range(n_views):
        depth, off_axis = rng.uniform(0.5, 1.2), rng.uniform(-0.6, 0.6)
        bearing = bearing0 + rng.uniform(-0.2, 0.2)
        centre = truth + depth / math.cos(off_axis) * np.array([math.cos(bearing),
                                                                math.sin(bearing)])
        heading = math.atan2(truth[1] - centre[1], truth[0] - centre[0]) + off_axis
        measurements.append((_h(truth, centre, heading) + rng.normal(0.0, SIGMA, 2), centre,
                             heading))
    return x0, sigma0 ** 2 * np.eye(2), measurements


@pytest.mark.parametrize('n_views', [1, 2, 3])
@pytest.mark.parametrize('seed', range(4))
def test_batch_covariance_is_the_inverse_hessian_at_a_stationary_map(seed, n_views):
    x0, P0, meas = _close_views(np.random.default_rng(400 + seed), n_views)
    filt = PixelStereoFilter(x0, P0, SENSOR)
    for z, c, h in meas:
        assert filt.update_pixels(z, c, h).accepted
    L = np.linalg.cholesky(filt.P)
    grad, hess = _whitened_derivatives(lambda x: _neg_log_posterior(x, x0, P0, meas),
                                       filt.x, L)
    # grad_s is the distance to the optimum in posterior stds (central differences are good
    # to ~1e-8 here: step 1e-3 std, costs of order 10).
    assert np.max(np.abs(grad)) < 1e-6
    # P = A^-1 <=> L^T A L = I; the differences are good to ~1e-7.
    np.testing.assert_allclose(hess, np.eye(2), rtol=0.0, atol=1e-6)
    # The test can tell the exact Hessian from Gauss-Newton: here they differ by >= 100 tol.
    gn = L.T @ _gauss_newton_information(filt.x, x0, P0, meas) @ L
    assert np.max(np.abs(gn - np.eye(2))) > 1e-4


@pytest.mark.parametrize('p', [0.99, 0.999])
def test_gate_false_alarm_rate_matches_probability(p):
    # A consistent state: truth ~ N(x0, P0), z = h(truth) + N(0, sigma^2 I). P0 (3-5 mm at
    # 2-4 m) puts H P0 H^T near sigma^2 across the ray, and h is linear over it to 0.01 px,
    # so d^2 = nu^T S^-1 nu ~ chi-square(2) and the gate refuses a fraction 1 - p.
    n = 2000
    rng = np.random.default_rng(int(1e4 * p))
    x0, P0 = np.array([1.0, -2.0]), 1e-5 * np.array([[2.0, 0.6], [0.6, 1.0]])
    truths = x0 + rng.standard_normal((n, 2)) @ np.linalg.cholesky(P0).T
    noise = rng.normal(0.0, SIGMA, (n, 2))
    ranges, bearings = rng.uniform(2.0, 4.0, n), rng.uniform(0.0, 2.0 * math.pi, n)
    off_axis = rng.uniform(-0.4, 0.4, n)
    # max_iterations=1 refuses every gated-in update after one iteration, unfused, so the
    # state stays at the prior and one filter serves every draw (a fused one costs ~1 ms).
    gate = chi2_gate(p)
    filt = PixelStereoFilter(x0, P0, STEREO, gate=gate, max_iterations=1, max_rejections=None)
    refused, m2 = 0, np.empty(n)
    for k in range(n):
        c = x0 + ranges[k] * np.array([math.cos(bearings[k]), math.sin(bearings[k])])
        heading = bearings[k] + math.pi + off_axis[k]  # x0 off-axis by off_axis[k]
        result = filt.update_pixels(_h(truths[k], c, heading) + noise[k], c, heading)
        assert not result.accepted
        refused += result.reason.startswith('outside gate')
        m2[k] = result.mahalanobis2
    assert filt.n_fused == 0
    np.testing.assert_array_equal(filt.x, x0)
    assert refused == int(np.sum(m2 > gate))
    # exact binomial bounds, each tail 1e-5
    low, high = stats.binom.ppf(1e-5, n, 1.0 - p), stats.binom.isf(1e-5, n, 1.0 - p)
    assert low <= refused <= high, f'{refused} of {n} refused, expected {low:.0f}-{high:.0f}'
    # chi-square(2): mean 2, standard error 2 / sqrt(n)
    assert abs(m2.mean() - 2.0) < 5.0 * 2.0 / math.sqrt(n), f'mean d^2 = {m2.mean():.3f}'


def _view(target, looking_at, distance, bearing, rng):
    """Return a noisy measurement (z, c, h) of `target` from a rig aimed at `looking_at`."""
    c = looking_at + distance * np.array([math.cos(bearing), math.sin(bearing)])
    heading = math.atan2(looking_at[1] - c[1], looking_at[0] - c[0])
    return _h(target, c, heading) + rng.normal(0.0, SIGMA, 2), c, heading


@pytest.mark.parametrize('method', ['batch', 'iekf'])
def test_restart_after_fused_measurements_is_from_the_initial_prior(method):
    rng = np.random.default_rng(3)
    x0, P0 = np.zeros(2), 0.25 * np.eye(2)
    first, moved = np.array([0.3, -0.2]), np.array([-0.4, 0.5])  # the target jumps 0.9 m
    filt = PixelStereoFilter(x0, P0, SENSOR, gate=chi2_gate(0.999), method=method,
                             max_rejections=3)
    for k in range(4):
        assert filt.update_pixels(*_view(first, filt.x, 5.0, 1.3 * k, rng)).accepted
    assert not filt.update_pixels(*_view(moved, filt.x, 5.0, 0.4, rng)).accepted
    assert filt.update_pixels(*_view(first, filt.x, 5.0, 2.0, rng)).accepted  # count reset
    x, P = filt.x.copy(), filt.P.copy()  # 3 mm std: 0.9 m is far outside the gate
    for k in range(3):
        last = _view(moved, filt.x, 5.0, 0.5 + 0.7 * k, rng)
        result = filt.update_pixels(*last)
        if k < 2:
            assert not result.accepted and result.reason.startswith('outside gate')
            np.testing.assert_array_equal(filt.x, x)
            np.testing.assert_array_equal(filt.P, P)
    assert result.accepted and result.reinitialised
    # As in StaticTargetKF the restart counts in n_reinitialised, not in n_fused.
    assert filt.n_reinitialised == 1 and filt.consecutive_rejections == 0 and filt.n_fused == 5
    # The rule: the initial prior N(x0, P0) updated by the last rejected measurement alone.
    reference = PixelStereoFilter(x0, P0, SENSOR, method=method)
    assert reference.update_pixels(*last).accepted
    np.testing.assert_allclose(filt.x, reference.x, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(filt.P, reference.P, rtol=1e-12)
    # ... which is the MAP of that posterior (checked without the filter's cost).
    grad, hess = _whitened_derivatives(lambda y: _neg_log_posterior(y, x0, P0, [last]),
                                       filt.x, np.linalg.cholesky(filt.P))
    assert np.max(np.abs(grad)) < 1e-6
    if method == 'batch':
        np.testing.assert_allclose(hess, np.eye(2), rtol=0.0, atol=1e-6)
    # A restart from the current state N(x, P) would stay tens of stds away.
    current = PixelStereoFilter(x, P, SENSOR, method=method)
    assert current.update_pixels(*last).accepted
    L = np.linalg.cholesky(reference.P)
    assert np.max(np.abs(np.linalg.solve(L, current.x - filt.x))) > 20.0
    # Afterwards the filter carries on as a fresh one that saw only `last`.
    following = _view(moved, filt.x, 5.0, 2.5, rng)
    assert filt.update_pixels(*following).accepted
    assert reference.update_pixels(*following).accepted
    np.testing.assert_allclose(filt.x, reference.x, rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(filt.P, reference.P, rtol=1e-12)


def test_seeded_single_target_missions_are_consistent():
    # paper_single, DP policy, pixel noise, pixel estimator, 20 seeds: the mean NEES of the
    # final estimates (2 for a consistent filter; chi2(40)/20 has a 99 % band of about
    # [1.1, 3.3]) stays within a generous [0.8, 4]; the world-frame KF's is far above.
    mission = load_mission('paper_single')
    policy = precompute(mission)
    nees = {'world': [], 'pixel': []}
    for estimator in nees:
        for seed in range(20):
            result = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                                 noise='pixel', truths=draw_truths(mission, seed),
                                 estimator=estimator)
            nees[estimator].extend(t.nees for t in result.targets)
    assert 0.8 < np.mean(nees['pixel']) < 4.0
    assert np.mean(nees['world']) > np.mean(nees['pixel'])
