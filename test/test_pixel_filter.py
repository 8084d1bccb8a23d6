"""
The pixel-space stereo estimator (``estimation/pixel_filter.py``) against exact posteriors.

Its estimates and covariances after one or two measurements are compared with the exact
posterior of the pixel model, prior N(x0, P0) times prod_k N(z_k; h_k(x), sigma^2 I),
evaluated on a fine grid (the model written out again with StereoModel.project and
world_to_camera; mode, mean and covariance are sums over the grid); its gate, input checks,
bounded history and restart are checked on seeded cases. Plain pytest, no rclpy. The
consistency checks (Hessian, gate false-alarm rate, restarts after fusions, NEES):
``test_pixel_filter_consistency.py``.
"""

import math

from activeloc_ros.estimation.kalman import chi2_gate, FilterInputError
from activeloc_ros.estimation.pixel_filter import (
    make_target_filter, pixels_from_point, PixelStereoFilter,
)
from activeloc_ros.estimation.stereo import camera_to_world, StereoModel, world_to_camera
from activeloc_ros.mission.model import SensorConfig
import numpy as np
import pytest

SENSOR = SensorConfig(pixel_sigma_px=1.25)  # f = 731 px, b = 0.05 m, d_min = 1 px; sigma != 1
# so that a wrong power or product of sigma shows
STEREO = StereoModel(SENSOR)


def _grid_posterior(x0, P0, measurements, centre, axes, half, n=401):
    """
    Return (mode (2,), mean (2,), cov (2, 2), border) of the exact posterior on a grid.

    The grid has n x n points centre + s axes[:, 0] + t axes[:, 1], |s| <= half[0],
    |t| <= half[1]; `border` is the largest weight on its edge relative to the mode.
    """
    s = np.linspace(-half[0], half[0], n)
    t = np.linspace(-half[1], half[1], n)
    S, T = np.meshgrid(s, t, indexing='ij')
    pts = centre + S[..., None] * axes[:, 0] + T[..., None] * axes[:, 1]  # (n, n, 2)
    d = pts - x0
    log_p = -0.5 * np.einsum('...i,ij,...j->...', d, np.linalg.inv(P0), d)
    for z, c, h in measurements:
        cam = world_to_camera(pts, c, h)
        front = cam[..., 1] > 0.0
        uv = STEREO.project(np.where(front[..., None], cam, [0.0, 1.0]))
        log_p = np.where(front, log_p - 0.5 * np.sum((z - uv) ** 2, -1) / SENSOR.pixel_sigma_px
                         ** 2, -np.inf)
    w = np.exp(log_p - log_p.max())
    border = max(w[0].max(), w[-1].max(), w[:, 0].max(), w[:, -1].max())
    mode = pts[np.unravel_index(np.argmax(w), w.shape)]
    w /= w.sum()
    mean = np.einsum('ij,ijk->k', w, pts)
    dev = pts - mean
    return mode, mean, np.einsum('ij,ijk,ijl->kl', w, dev, dev), border


def _scenario(rng, depth_range, prior_sigma_range, n_measurements):
    """Return (x0, P0, measurements) of a seeded close-range case, from random bearings."""
    depth = rng.uniform(*depth_range)
    sigma0 = rng.uniform(*prior_sigma_range)
    truth = rng.uniform(-5.0, 5.0, size=2)
    x0 = truth + sigma0 * rng.standard_normal(2)
    measurements = []
    for _ in range(n_measurements):
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        centre = truth + depth * np.array([math.cos(bearing), math.sin(bearing)])
        to_prior = x0 - centre
        heading = math.atan2(to_prior[1], to_prior[0]) + rng.uniform(-0.2, 0.2)
        z = STEREO.project(world_to_camera(truth, centre, heading)) + rng.normal(0.0, 1.0, 2)
        measurements.append((z, centre, heading))
    return x0, sigma0 ** 2 * np.eye(2), measurements


def _compare(filt, x0, P0, measurements):
    """Fuse `measurements`; return (mean error, mode error) in posterior stds, cov ratios."""
    for z, c, h in measurements:
        assert filt.update_pixels(z, c, h).accepted
    vals, vecs = np.linalg.eigh(filt.P)
    mode, mean, cov, border = _grid_posterior(x0, P0, measurements, filt.x, vecs,
                                              12.0 * np.sqrt(vals))
    assert border < 1e-8, 'grid too small'
    L = np.linalg.cholesky(cov)
    err_mean = float(np.max(np.abs(np.linalg.solve(L, filt.x - mean))))
    err_mode = float(np.max(np.abs(np.linalg.solve(L, filt.x - mode))))
    whitened = np.linalg.solve(L, np.linalg.solve(L, filt.P).T)  # L^-1 P L^-T
    return err_mean, err_mode, np.linalg.eigvalsh(0.5 * (whitened + whitened.T))


@pytest.mark.parametrize('seed', range(6))
def test_two_measurements_match_the_grid_posterior(seed):
    # Target 3-8 m away, prior sigma 0.5-2 m: the batch estimate is the posterior mean to
    # 2 % of a standard deviation and its covariance within 3 %. (The sequential IEKF gets
    # the mean as well, but its P is up to 2.4x too large on these cases: the first update
    # stays linearised where the first iterate was.)
    x0, P0, meas = _scenario(np.random.default_rng(100 + seed), (3.0, 8.0), (0.5, 2.0), 2)
    err_mean, _, ratios = _compare(PixelStereoFilter(x0, P0, SENSOR), x0, P0, meas)
    assert err_mean < 0.02
    np.testing.assert_allclose(ratios, 1.0, atol=0.03)


@pytest.mark.parametrize('method', ['batch', 'iekf'])
@pytest.mark.parametrize('seed', range(4))
def test_one_measurement_with_a_tight_prior_matches_the_grid_posterior(seed, method):
    # One view 5-8 m away, prior sigma 0.4-0.5 m: the disparity likelihood is close to
    # Gaussian over the prior, so the MAP is the mean to within 0.15 std, P within 5 %.
    x0, P0, meas = _scenario(np.random.default_rng(200 + seed), (5.0, 8.0), (0.4, 0.5), 1)
    err_mean, err_mode, ratios = _compare(PixelStereoFilter(x0, P0, SENSOR, method=method),
                                          x0, P0, meas)
    assert err_mode < 0.05
    assert err_mean < 0.15
    np.testing.assert_allclose(ratios, 1.0, atol=0.05)


@pytest.mark.parametrize('seed', range(4))
def test_one_measurement_with_a_wide_prior_is_the_posterior_mode(seed):
    # One view 3-8 m away, prior sigma 1-2 m: the depth posterior is skewed (disparity is
    # Gaussian, depth = f b / d is not). The estimate is its mode, exactly; the mean lies
    # up to ~0.5 std further out and the Laplace covariance is up to ~20 % too small
    # (measured on these four cases: 0.35-0.43 std, eigenvalue ratios 0.84-1.07).
    x0, P0, meas = _scenario(np.random.default_rng(300 + seed), (3.0, 8.0), (1.0, 2.0), 1)
    err_mean, err_mode, ratios = _compare(PixelStereoFilter(x0, P0, SENSOR), x0, P0, meas)
    assert err_mode < 0.05
    assert err_mean < 0.6
    assert np.all(ratios > 0.75) and np.all(ratios < 1.1)


def test_pixels_from_a_simulated_point_round_trip():
    rng = np.random.default_rng(7)
    worst, n = 0.0, 0
    while n < 500:
        centre = rng.uniform(-300.0, 300.0, size=2)
        heading = rng.uniform(-math.pi, math.pi)
        cam = np.array([rng.uniform(-10.0, 10.0), rng.uniform(1.0, 36.0)])
        truth = camera_to_world(cam, centre, heading)
        seed = int(rng.integers(1 << 30))
        meas = STEREO.simulate(truth, centre, heading, np.random.default_rng(seed), 'pixel')
        if meas is None:
            continue
        # The simulator's draw, replayed: u = project(true point) + N(0, sigma^2).
        noise = np.random.default_rng(seed).normal(0.0, SENSOR.pixel_sigma_px, 2)
        drawn = STEREO.project(cam) + noise
        worst = max(worst, float(np.max(np.abs(
            pixels_from_point(STEREO, meas[0], centre, heading) - drawn))))
        n += 1
    assert worst < 1e-9


def test_gate_rejects_a_pixel_outlier_and_keeps_the_state():
    centre, heading = np.array([0.0, -6.0]), math.pi / 2  # looking along +y at the origin
    filt = PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR, gate=chi2_gate(0.999))
    z_true = STEREO.project(world_to_camera([0.0, 0.0], centre, heading))
    x, P = filt.x.copy(), filt.P.copy()
    result = filt.update_pixels(z_true + [20.0, -20.0], centre, heading)  # d 40 px off
    assert not result.accepted and result.mahalanobis2 > filt.gate
    assert result.reason.startswith('outside gate')
    np.testing.assert_array_equal(filt.x, x)
    np.testing.assert_array_equal(filt.P, P)
    assert filt.n_fused == 0
    nu, S = filt.innovation(z_true + [20.0, -20.0], centre, heading)
    assert math.isclose(result.mahalanobis2, float(nu @ np.linalg.solve(S, nu)))
    assert filt.update_pixels(z_true + [0.5, -0.5], centre, heading).accepted
    assert filt.n_fused == 1


@pytest.mark.parametrize('bad', [
    {'z': [np.nan, 1.0]}, {'z': [np.inf, 1.0]}, {'z': [1.0, 2.0, 3.0]},
    {'centre': [0.0, np.nan]}, {'heading': np.inf}, {'heading': 'north'}])
def test_non_finite_inputs_raise_and_leave_the_state(bad):
    args = {'z': [10.0, 4.0], 'centre': [0.0, -6.0], 'heading': math.pi / 2}
    args.update(bad)
    filt = PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR)
    with pytest.raises(FilterInputError):
        filt.update_pixels(args['z'], args['centre'], args['heading'])
    np.testing.assert_array_equal(filt.x, [0.0, 0.0])
    np.testing.assert_array_equal(filt.P, np.eye(2))
    assert filt.n_fused == 0


def test_points_and_priors_behind_the_camera_are_refused():
    filt = PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR)
    with pytest.raises(FilterInputError, match='behind the camera'):
        filt.update_point([0.0, -10.0], [0.0, -6.0], math.pi / 2)
    with pytest.raises(FilterInputError):
        filt.update_point([0.0, np.nan], [0.0, -6.0], math.pi / 2)
    # Looking away from the prior mean: h(x_prior) does not exist.
    result = filt.update_pixels([10.0, 4.0], [0.0, -6.0], -math.pi / 2)
    assert not result.accepted and 'behind the camera' in result.reason
    np.testing.assert_array_equal(filt.x, [0.0, 0.0])
    np.testing.assert_array_equal(filt.P, np.eye(2))


def test_covariances_stay_symmetric_positive_definite_and_shrink():
    rng = np.random.default_rng(11)
    truth = np.array([2.0, 1.0])
    for method in ('batch', 'iekf'):
        filt = PixelStereoFilter(truth + [3.0, -2.0], 25.0 * np.eye(2), SENSOR, method=method)
        traces = [np.trace(filt.P)]
        for k in range(30):
            bearing = 0.4 * k
            centre = truth + rng.uniform(4.0, 30.0) * np.array([math.cos(bearing),
                                                                math.sin(bearing)])
            to_x = filt.x - centre
            heading = math.atan2(to_x[1], to_x[0])
            meas = STEREO.simulate(truth, centre, heading, rng, 'pixel')
            if meas is None:
                continue
            assert filt.update_point(meas[0], centre, heading).accepted
            np.testing.assert_array_equal(filt.P, filt.P.T)
            np.linalg.cholesky(filt.P)
            traces.append(np.trace(filt.P))
        assert filt.n_fused >= 20
        assert traces[-1] < 1e-3 * traces[0]
        assert np.linalg.norm(filt.x - truth) < 0.05


def test_bounded_history_folds_into_the_prior():
    rng = np.random.default_rng(5)
    truth = np.array([0.0, 0.0])
    full = PixelStereoFilter([1.0, 1.0], 4.0 * np.eye(2), SENSOR)
    short = PixelStereoFilter([1.0, 1.0], 4.0 * np.eye(2), SENSOR, max_batch=3)
    for k in range(12):
        centre = 8.0 * np.array([math.cos(0.5 * k), math.sin(0.5 * k)])
        heading = math.atan2(-centre[1], -centre[0])
        z = STEREO.project(world_to_camera(truth, centre, heading)) + rng.normal(0.0, 1.0, 2)
        assert full.update_pixels(z, centre, heading).accepted
        assert short.update_pixels(z, centre, heading).accepted
    assert len(short._history) == 3 and len(full._history) == 12
    L = np.linalg.cholesky(full.P)
    assert np.max(np.abs(np.linalg.solve(L, short.x - full.x))) < 0.05
    np.testing.assert_allclose(short.P, full.P, rtol=0.05)


def test_make_target_filter_names():
    assert make_target_filter('world', [0.0, 0.0], np.eye(2), SENSOR).__class__.__name__ == \
        'StaticTargetKF'
    assert make_target_filter('pixel', [0.0, 0.0], np.eye(2), SENSOR).method == 'batch'
    assert make_target_filter('pixel_iekf', [0.0, 0.0], np.eye(2), SENSOR).method == 'iekf'
    with pytest.raises(ValueError, match='estimator'):
        make_target_filter('ukf', [0.0, 0.0], np.eye(2), SENSOR)


def test_consecutive_gate_rejections_restart_from_the_prior():
    centre, heading = np.array([0.0, -6.0]), math.pi / 2
    truth = np.array([0.5, 0.0])  # 50 prior standard deviations to the side
    filt = PixelStereoFilter([0.0, 0.0], np.diag([1e-4, 1e-4]), SENSOR, gate=chi2_gate(0.999),
                             max_rejections=3)
    z = STEREO.project(world_to_camera(truth, centre, heading))
    for k in range(2):
        result = filt.update_pixels(z, centre, heading)
        assert not result.accepted and filt.consecutive_rejections == k + 1
    np.testing.assert_array_equal(filt.x, [0.0, 0.0])
    result = filt.update_pixels(z, centre, heading)
    assert result.accepted and result.reinitialised
    assert filt.n_reinitialised == 1 and filt.consecutive_rejections == 0
    # The restart is the update of the initial prior by that one measurement, ungated.
    reference = PixelStereoFilter([0.0, 0.0], np.diag([1e-4, 1e-4]), SENSOR)
    reference.update_pixels(z, centre, heading)
    np.testing.assert_allclose(filt.x, reference.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(filt.P, reference.P, rtol=1e-12)


def _pixel_m2(x, P, z, centre, heading):
    """nu^T S^-1 nu with nu = z - h(x), S = H P H^T + sigma^2 I, H by central differences."""
    def h(p):
        return STEREO.project(world_to_camera(p, centre, heading))
    H = np.stack([(h(x + e) - h(x - e)) / 2e-6 for e in 1e-6 * np.eye(2)], axis=1)
    nu = z - h(x)
    S = H @ P @ H.T + SENSOR.pixel_sigma_px ** 2 * np.eye(2)
    return float(nu @ np.linalg.solve(S, nu))


def test_every_restart_counts_and_reports_its_innovation():
    centre, heading = np.array([0.0, -6.0]), math.pi / 2
    filt = PixelStereoFilter([0.0, 0.0], np.diag([1e-4, 1e-4]), SENSOR, gate=chi2_gate(0.999),
                             max_rejections=2)
    for n, side in enumerate((0.5, -0.5), start=1):
        z = STEREO.project(world_to_camera([side, 0.0], centre, heading))
        expected = _pixel_m2(filt.x, filt.P, z, centre, heading)
        rejected = filt.update_pixels(z, centre, heading)
        assert not rejected.accepted
        assert rejected.mahalanobis2 == pytest.approx(expected, rel=1e-5)
        x_before, P_before = filt.x.copy(), filt.P.copy()
        restarted = filt.update_pixels(z, centre, heading)
        assert restarted.accepted and restarted.reinitialised
        assert restarted.mahalanobis2 == pytest.approx(
            _pixel_m2(x_before, P_before, z, centre, heading), rel=1e-5)
        assert filt.n_reinitialised == n


def test_a_restart_that_cannot_work_is_refused_and_keeps_the_state():
    # The initial prior lies behind the camera of the view that triggers the restart.
    filt = PixelStereoFilter([0.0, 0.0], np.diag([100.0, 100.0]), SENSOR, gate=chi2_gate(0.999),
                             max_rejections=2)
    truth = np.array([10.0, 0.0])
    for c in ([10.0, -6.0], [14.0, -5.0], [6.0, -5.0]):
        c = np.array(c)
        heading = math.atan2(truth[1] - c[1], truth[0] - c[0])
        assert filt.update_pixels(STEREO.project(world_to_camera(truth, c, heading)), c,
                                  heading).accepted
    centre, heading = np.array([5.0, 0.0]), 0.0  # (0, 0) is 5 m behind this camera
    z = STEREO.project(world_to_camera([10.0, 1.5], centre, heading))
    assert not filt.update_pixels(z, centre, heading).accepted
    x_before, P_before = filt.x.copy(), filt.P.copy()
    result = filt.update_pixels(z, centre, heading)
    assert not result.accepted and not result.reinitialised
    assert 'restart after 2 consecutive gate rejections failed' in result.reason
    assert result.mahalanobis2 == pytest.approx(
        _pixel_m2(x_before, P_before, z, centre, heading), rel=1e-5)
    np.testing.assert_array_equal(filt.x, x_before)
    np.testing.assert_array_equal(filt.P, P_before)
    assert filt.n_reinitialised == 0


def test_make_target_filter_passes_the_gate_on():
    for estimator in ('world', 'pixel', 'pixel_iekf'):
        assert make_target_filter(estimator, [0.0, 0.0], np.eye(2), SENSOR, 9.2).gate == 9.2
        assert make_target_filter(estimator, [0.0, 0.0], np.eye(2), SENSOR).gate is None


@pytest.mark.parametrize('kwargs, match', [
    ({'gate': 0.0}, 'gate'), ({'gate': math.inf}, 'gate'), ({'gate': -1.0}, 'gate'),
    ({'step_tol': 0.0}, 'step_tol'), ({'step_tol': math.nan}, 'step_tol'),
    ({'step_tol': math.inf}, 'step_tol'), ({'max_batch': 0}, 'max_batch'),
    ({'max_rejections': 0}, 'max_rejections'), ({'max_iterations': 0}, 'max_iterations'),
    ({'method': 'ukf'}, 'method')])
def test_bad_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR, **kwargs)


@pytest.mark.parametrize('sigma', [0.0, math.nan, math.inf])
def test_a_bad_pixel_sigma_is_refused(sigma):
    with pytest.raises(ValueError, match='pixel sigma'):
        PixelStereoFilter([0.0, 0.0], np.eye(2), _sensor_with_sigma(sigma))


def _sensor_with_sigma(sigma):
    stereo = StereoModel(SENSOR)
    stereo.sigma = sigma  # SensorConfig itself refuses these; the filter must too
    return stereo


def test_the_smallest_valid_settings_are_accepted():
    filt = PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR, gate=0.5, step_tol=1e-300,
                             max_batch=1, max_rejections=1, max_iterations=1)
    assert (filt.gate, filt.max_batch, filt.max_rejections, filt.iterations) == (0.5, 1, 1, 0)
    assert PixelStereoFilter([0.0, 0.0], np.eye(2), SENSOR).max_iterations == 50


def test_results_say_exactly_what_happened():
    centre, heading = np.array([0.0, -6.0]), math.pi / 2
    filt = PixelStereoFilter([0.0, 0.0], np.diag([1e-2, 1e-2]), SENSOR, gate=chi2_gate(0.999))
    z = STEREO.project(world_to_camera([0.05, 0.0], centre, heading))
    expected = _pixel_m2(filt.x, filt.P, z, centre, heading)
    fused = filt.update_pixels(z, centre, heading)
    assert fused.accepted is True and fused.reason == ''
    assert fused.mahalanobis2 == pytest.approx(expected, rel=1e-5)
    assert 1 <= filt.iterations < filt.max_iterations
    far = STEREO.project(world_to_camera([3.0, 0.0], centre, heading))
    rejected = filt.update_pixels(far, centre, heading)
    assert rejected.accepted is False and rejected.reason.startswith('outside gate')
    assert rejected.mahalanobis2 > chi2_gate(0.999)
    behind = filt.update_pixels(z, np.array([0.0, 6.0]), math.pi / 2)  # prior behind it
    assert behind.accepted is False and behind.reason == 'prior mean behind the camera'
    assert math.isnan(behind.mahalanobis2) and filt.iterations == 0
