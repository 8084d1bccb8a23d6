"""
Tests of the sample belief against brute-force integration on fine grids.

The exact posterior is written out here, independently of the belief: the Gaussian prior,
times 1 - p_d for each miss (visibility from StereoModel.visible, the pixel-mode factor from
scipy.stats.norm), times 1[visible] and the measurement density for each detection
(gaussian: N(y; x, Q); pixel: N(z; u, sigma^2 I) on a grid of the true pixels u, mapped to
the world by triangulation with a finite-difference Jacobian). Its moments and integral on
the grid are compared with the belief's moments and log_evidence, with tolerances from the
Monte Carlo error: the effective sample size for one large belief, or the spread of
several seeds at the default N (plus a small allowance for bias, stated where used).
"""

import math

from activeloc_ros.estimation.kalman import FilterInputError, kf_update
from activeloc_ros.estimation.sample_belief import DEFAULT_N_SAMPLES, REFINE_ESS, SampleBelief
from activeloc_ros.estimation.stereo import camera_to_world, StereoModel, world_to_camera
from activeloc_ros.mission.model import SensorConfig
import numpy as np
import pytest
from scipy import stats

SENSOR = SensorConfig()  # the paper's rig: f = 731 px, b = 0.05 m, sigma = 1 px, d_min = 1 px
STEREO = StereoModel(SENSOR)
X0 = np.array([0.0, 0.0])
P0 = np.array([[9.0, 2.0], [2.0, 4.0]])
TRUTH = np.array([0.5, 0.3])
# Three views that miss TRUTH: a field-of-view edge, the range limit, a side view.
MISSES = [((-12.0, 0.0), math.radians(40.0)), ((-40.0, 0.0), 0.0),
          ((0.0, -12.0), math.radians(130.0))]
SEEDS = range(6)


# --- the exact posterior, written out -----------------------------------------------------
def _log_prior(x):
    d = x - X0
    return -0.5 * np.einsum('...i,ij,...j->...', d, np.linalg.inv(P0), d) \
        - 0.5 * math.log(np.linalg.det(P0)) - math.log(2.0 * math.pi)


def _p_detect(x, centre, heading, mode, dropout=0.0):
    """p_d = (1 - dropout) 1[visible] (pixel: Phi((f b / Z - d_min) / (sqrt(2) sigma)))."""
    p = STEREO.visible(x, np.asarray(centre, dtype=float), heading).astype(float)
    if mode == 'pixel':
        Z = world_to_camera(x, np.asarray(centre, dtype=float), heading)[..., 1]
        with np.errstate(divide='ignore'):
            disparity = STEREO.f * STEREO.b / Z
        p *= stats.norm.cdf((disparity - STEREO.d_min) / (math.sqrt(2.0) * STEREO.sigma))
    return (1.0 - dropout) * p


def _log_misses(x, misses, mode, dropout=0.0):
    out = np.zeros(x.shape[:-1])
    with np.errstate(divide='ignore'):
        for centre, heading in misses:
            out = out + np.log(1.0 - _p_detect(x, centre, heading, mode, dropout))
    return out


def _box(centre, P, k, n_minor, n_major):
    """Return (points, log cell area) of a grid over +- k sigma of N(centre, P) (eigen axes)."""
    lam, U = np.linalg.eigh(P)  # ascending: minor axis first
    s, t = np.linspace(-k, k, n_minor), np.linspace(-k, k, n_major)
    a, b = np.meshgrid(s * math.sqrt(lam[0]), t * math.sqrt(lam[1]), indexing='ij')
    points = centre + a.reshape(-1, 1) * U[:, 0] + b.reshape(-1, 1) * U[:, 1]
    return points, math.log((s[1] - s[0]) * (t[1] - t[0]) * math.sqrt(lam[0] * lam[1]))


def _moments(points, log_w):
    """Return (mean (2,), covariance (2, 2), log integral) of a log density on a grid."""
    log_w = np.where(np.isnan(log_w), -np.inf, log_w)
    top = np.max(log_w)
    w = np.exp(log_w - top)
    log_z = top + math.log(np.sum(w))
    w /= np.sum(w)
    m = w @ points
    d = points - m
    return m, (w[:, None] * d).T @ d, log_z


def _grid_posterior(mode, y, Q, centre, heading, misses=()):
    """Moments of prior x misses x 1[visible] x measurement density, on a grid."""
    centre = np.asarray(centre, dtype=float)
    if mode == 'gaussian':
        # fine along the needle, which sharp miss edges cross (401 cells: mean 2 % of a sd off)
        x_kf, P_kf = kf_update(X0, P0, y, Q)
        points, log_cell = _box(x_kf, P_kf, 10.0, 161, 2401)
        d = points - y
        log_l = -0.5 * np.einsum('ni,ij,nj->n', d, np.linalg.inv(Q), d)
    else:  # a grid over the true pixels u within 9 sigma of the measured z
        z = STEREO.project(world_to_camera(y, centre, heading))
        t = np.linspace(-9.0, 9.0, 481) * STEREO.sigma
        u = np.stack(np.meshgrid(z[0] + t, z[1] + t, indexing='ij'), -1).reshape(-1, 2)
        u = u[u[:, 0] - u[:, 1] > 0.05]  # a positive disparity (vis needs d >= d_min anyway)

        def world(uv):
            return camera_to_world(STEREO.triangulate(uv), centre, heading)

        points, e = world(u), 1e-6
        ju = (world(u + [e, 0.0]) - world(u - [e, 0.0])) / (2 * e)  # d x / d u_L
        jv = (world(u + [0.0, e]) - world(u - [0.0, e])) / (2 * e)  # d x / d u_R
        log_cell = np.log(np.abs(ju[:, 0] * jv[:, 1] - ju[:, 1] * jv[:, 0])) \
            + 2.0 * math.log(t[1] - t[0])
        log_l = -0.5 * np.sum((u - z) ** 2, axis=1) / STEREO.sigma ** 2
    with np.errstate(divide='ignore'):
        log_vis = np.log(STEREO.visible(points, centre, heading).astype(float))
    return _moments(points, log_cell + _log_prior(points) + log_l + log_vis
                    + _log_misses(points, misses, mode))


def _measure(mode, centre, heading, seed=123):
    rng = np.random.default_rng(seed)
    while True:
        meas = STEREO.simulate(TRUTH, np.asarray(centre, dtype=float), heading, rng, mode)
        if meas is not None:
            return meas


def _assert_seeds_match(estimates, m, C, mean_floor=0.02, var_floor=0.02):
    """
    Compare the average over seeds with the grid: 5 standard errors of that average.

    Plus a bias allowance: mean_floor posterior standard deviations on the mean and
    var_floor (relative, of sqrt(C_jj C_kk)) on the covariance (the self-normalised
    importance weights have an O(1/N) bias; measured below 1 % at N = 1000).
    """
    means = np.array([e[0] for e in estimates])
    covs = np.array([e[1] for e in estimates])
    k = len(estimates)
    sd = np.sqrt(np.diag(C))
    tol_m = 5.0 * means.std(axis=0, ddof=1) / math.sqrt(k) + mean_floor * sd
    np.testing.assert_array_less(np.abs(means.mean(axis=0) - m), tol_m)
    tol_c = 5.0 * covs.std(axis=0, ddof=1) / math.sqrt(k) + var_floor * np.outer(sd, sd)
    np.testing.assert_array_less(np.abs(covs.mean(axis=0) - C), tol_c)


# --- construction and moments ---------------------------------------------------------------
def test_the_samples_are_the_prior_and_cov_is_the_unbiased_weighted_covariance():
    belief = SampleBelief(X0, P0, SENSOR, n_samples=20000, seed=5)
    n = belief.n
    assert n == 20000 and belief.ess == pytest.approx(n)
    np.testing.assert_array_less(np.abs(belief.mean - X0), 5.0 * np.sqrt(np.diag(P0) / n))
    np.testing.assert_array_less(np.abs(belief.cov - P0), 5.0 * math.sqrt(2.0 / n) * 3.0)
    np.testing.assert_allclose(belief.cov, np.cov(belief.samples.T, aweights=belief.weights),
                               rtol=1e-12)
    assert SampleBelief(X0, P0, SENSOR).n == DEFAULT_N_SAMPLES


def test_log_target_is_the_prior_times_the_misses():
    belief = SampleBelief(X0, P0, SENSOR, mode='pixel', n_samples=500, seed=1, dropout=0.1)
    for centre, heading in MISSES:
        belief.miss(centre, heading)
    x = np.random.default_rng(0).uniform(-8.0, 8.0, (2000, 2))
    expected = _log_prior(x) + _log_misses(x, MISSES, 'pixel', 0.1)
    finite = np.isfinite(expected)
    np.testing.assert_allclose(belief.log_target(x)[finite], expected[finite], rtol=1e-9,
                               atol=1e-9)
    assert np.all(belief.log_target(x)[~finite] == -np.inf)


# --- misses -----------------------------------------------------------------------------------
@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
@pytest.mark.parametrize('view, dropout', [
    (((-12.0, 0.0), math.radians(40.0)), 0.0),  # a field-of-view edge through the prior
    (((-40.0, 0.0), 0.0), 0.0),  # the range limit through the prior
    (((-12.0, 0.0), math.radians(25.0)), 0.0),  # sees 80 %: resample-moves
    (((-12.0, 0.0), math.radians(40.0)), 0.3),
])
def test_a_miss_matches_the_grid(mode, view, dropout):
    n = 20000
    belief = SampleBelief(X0, P0, SENSOR, mode=mode, n_samples=n, seed=2, dropout=dropout)
    prob = belief.miss(*view)
    points, log_cell = _box(X0, P0, 7.0, 401, 401)
    m, C, log_z = _moments(points, log_cell + _log_prior(points)
                           + _log_misses(points, [view], mode, dropout))
    assert belief.log_evidence == pytest.approx(math.log(prob))
    assert (belief.n_resampled == 1) == (view[1] == math.radians(25.0))
    z = math.exp(log_z)
    ess = 0.5 * n * z  # weights (1 - p_d) <= 1 keep an ESS of at least N z; resampling halves
    assert abs(belief.log_evidence - log_z) <= 5.0 * math.sqrt((1.0 - z) / (z * n))
    np.testing.assert_array_less(np.abs(belief.mean - m), 5.0 * np.sqrt(np.diag(C) / ess))
    sd = np.sqrt(np.diag(C))
    tol = 5.0 * np.sqrt(1.5 * (np.outer(sd, sd) ** 2 + C ** 2) / ess)  # kurtosis allowance
    np.testing.assert_array_less(np.abs(belief.cov - C), tol)
    assert belief.ess >= 0.5 * n


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_resample_move_keeps_the_posterior(mode):
    view = ((-12.0, 0.0), math.radians(25.0))  # leaves 17 % (pixel: 23 %): resamples
    points, log_cell = _box(X0, P0, 7.0, 401, 401)
    m, C, _ = _moments(points, log_cell + _log_prior(points) + _log_misses(points, [view], mode))
    estimates = []
    for seed in SEEDS:
        belief = SampleBelief(X0, P0, SENSOR, mode=mode, seed=seed)
        belief.miss(*view)
        assert belief.n_resampled == 1 and 0.5 < belief.acceptance < 0.95
        assert len(np.unique(belief.samples, axis=0)) > 0.9 * belief.n
        estimates.append((belief.mean, belief.cov))
    _assert_seeds_match(estimates, m, C)


def test_the_misses_accumulate_the_log_evidence():
    n = 20000
    belief = SampleBelief(X0, P0, SENSOR, mode='pixel', n_samples=n, seed=3)
    for centre, heading in MISSES:
        belief.miss(centre, heading)
    assert belief.n_resampled >= 1 and belief.acceptance > 0.5
    points, log_cell = _box(X0, P0, 7.0, 401, 401)
    m, C, log_z = _moments(points, log_cell + _log_prior(points)
                           + _log_misses(points, MISSES, 'pixel'))
    z = math.exp(log_z)
    assert abs(belief.log_evidence - log_z) <= 5.0 * math.sqrt((1.0 - z) / (z * n)) * 2.0
    ess = 0.5 * n * z
    np.testing.assert_array_less(np.abs(belief.mean - m), 5.0 * np.sqrt(np.diag(C) / ess))
    sd = np.sqrt(np.diag(C))
    tol = 5.0 * np.sqrt(1.5 * (np.outer(sd, sd) ** 2 + C ** 2) / ess)
    np.testing.assert_array_less(np.abs(belief.cov - C), tol)


def test_an_impossible_miss_marks_the_belief_searched_out():
    belief = SampleBelief([0.0, 0.0], 0.01 * np.eye(2), SENSOR, n_samples=200, seed=4)
    samples, weights = belief.samples, belief.weights
    assert belief.miss((-5.0, 0.0), 0.0) == 0.0  # every sample surely in view
    assert belief.searched_out and belief.log_evidence == -math.inf
    np.testing.assert_array_equal(belief.samples, samples)
    np.testing.assert_array_equal(belief.weights, weights)
    assert not np.isnan(belief.mean).any()


# --- detections -------------------------------------------------------------------------------
@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
@pytest.mark.parametrize('centre, heading', [
    ((-12.0, 0.0), 0.0), ((-25.0, 0.0), 0.0), ((-6.0, -5.0), math.radians(40.0)),
    ((-3.0, 0.5), 0.0),  # close range: the likelihood is far narrower than the spacing
])
def test_a_detection_matches_the_grid(mode, centre, heading):
    y, Q = _measure(mode, centre, heading)
    m, C, _ = _grid_posterior(mode, y, Q, centre, heading)
    estimates = []
    for seed in SEEDS:
        belief = SampleBelief(X0, P0, SENSOR, mode=mode, seed=seed)
        assert math.isfinite(belief.detect(y, Q, centre, heading))
        estimates.append((belief.mean, belief.cov))
        # the importance weights stay even (the iterated EKF proposes well): no resampling
        assert belief.ess > 0.75 * belief.n and belief.n_resampled == 0
        assert belief.component_ess > 30.0
        assert len(np.unique(belief.samples, axis=0)) > 0.9 * belief.n  # not collapsed
    _assert_seeds_match(estimates, m, C)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_weighting_the_samples_directly_would_degenerate_at_close_range(mode):
    centre, heading = (-3.0, 0.5), 0.0
    y, Q = _measure(mode, centre, heading)
    belief = SampleBelief(X0, P0, SENSOR, mode=mode, seed=0)
    x = belief.samples
    if mode == 'gaussian':
        log_l = stats.multivariate_normal(y, Q).logpdf(x)
    else:
        z = STEREO.project(world_to_camera(y, np.asarray(centre), heading))
        with np.errstate(divide='ignore', invalid='ignore'):
            uv = STEREO.project(world_to_camera(x, np.asarray(centre), heading))
        log_l = np.where(STEREO.visible(x, np.asarray(centre), heading),
                         -0.5 * np.sum((uv - z) ** 2, axis=1), -np.inf)
    w = np.exp(log_l - np.max(log_l))
    assert np.sum(w) ** 2 / np.sum(w ** 2) < 5.0  # direct weighting: a handful of samples
    belief.detect(y, Q, centre, heading)
    assert belief.ess >= 0.5 * belief.n and belief.component_ess > 30.0


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
@pytest.mark.parametrize('centre, heading', [((-12.0, 0.0), math.radians(-20.0)),
                                             ((-3.0, 0.0), math.radians(-5.0))])
def test_misses_then_a_detection_match_the_grid(mode, centre, heading):
    for view in MISSES:
        assert not STEREO.visible(TRUTH, np.asarray(view[0]), view[1])
    y, Q = _measure(mode, centre, heading)
    m, C, _ = _grid_posterior(mode, y, Q, centre, heading, MISSES)
    estimates = []
    for seed in SEEDS:
        belief = SampleBelief(X0, P0, SENSOR, mode=mode, seed=seed)
        for view in MISSES:
            belief.miss(*view)
        belief.detect(y, Q, centre, heading)
        estimates.append((belief.mean, belief.cov))
    _assert_seeds_match(estimates, m, C)


def test_a_far_measurement_is_handled_in_log_space():
    belief = SampleBelief([0.0, 0.0], 0.01 * np.eye(2), SENSOR, n_samples=300, seed=6)
    centre, heading = np.array([-10.0, 0.0]), 0.0
    y = np.array([0.0, 3.0])  # 30 prior standard deviations away, in view
    log_lik = belief.detect(y, STEREO.world_cov(y, centre, heading), centre, heading)
    assert math.isfinite(log_lik) and log_lik < -300.0
    assert np.all(np.isfinite(belief.samples)) and np.all(np.isfinite(belief.weights))


# --- determinism and errors -------------------------------------------------------------------
def _history(belief, mode):
    y, Q = _measure(mode, (-12.0, 0.0), math.radians(-20.0))
    for view in MISSES:
        belief.miss(*view)
    belief.detect(y, Q, (-12.0, 0.0), math.radians(-20.0))
    belief.miss((-12.0, 0.0), math.radians(60.0))
    return belief


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_the_same_seed_and_inputs_give_bit_identical_beliefs(mode):
    a = _history(SampleBelief(X0, P0, SENSOR, mode=mode, n_samples=400, seed=12), mode)
    b = _history(SampleBelief(X0, P0, SENSOR, mode=mode, n_samples=400, seed=12), mode)
    c = _history(SampleBelief(X0, P0, SENSOR, mode=mode, n_samples=400, seed=13), mode)
    assert a.n_resampled >= 1  # the resample-move's draws are covered too
    np.testing.assert_array_equal(a.samples, b.samples)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.log_evidence == b.log_evidence
    assert not np.array_equal(a.samples, c.samples)


def test_an_impossible_detection_raises_and_leaves_the_belief_unchanged():
    a = SampleBelief(X0, P0, SENSOR, n_samples=300, seed=7)
    b = SampleBelief(X0, P0, SENSOR, n_samples=300, seed=7)
    centre, heading = np.array([-12.0, 0.0]), 0.0
    y = np.array([0.0, 10.0])  # outside the field of view of that pose
    with pytest.raises(ValueError, match='impossible'):
        a.detect(y, STEREO.world_cov(y, centre, heading), centre, heading)
    with pytest.raises(ValueError, match='behind the camera'):
        SampleBelief(X0, P0, SENSOR, mode='pixel', n_samples=50).detect(
            [-20.0, 0.0], np.eye(2), centre, heading)
    for belief in (a, b):  # the failed call consumed no random number
        _history(belief, 'gaussian')
    np.testing.assert_array_equal(a.samples, b.samples)


@pytest.mark.parametrize('kwargs, named', [
    ({'mode': 'Pixel'}, "'Pixel'"), ({'dropout': 1.5}, '1.5'), ({'dropout': math.nan}, 'nan'),
    ({'n_samples': 5}, '5'), ({'n_samples': 100.0}, '100.0'), ({'bandwidth': 0.0}, '0.0'),
    ({'bandwidth': 1e3}, '1000.0'), ({'tight_trace': -1.0}, '-1.0'),
])
def test_bad_settings_are_named(kwargs, named):
    with pytest.raises(ValueError) as info:
        SampleBelief(X0, P0, SENSOR, **kwargs)
    assert named in str(info.value)


@pytest.mark.parametrize('y, Q, named', [
    ([math.nan, 1.0], np.eye(2), 'nan'), ([math.inf, 1.0], np.eye(2), 'inf'),
    ([1.0, 2.0, 3.0], np.eye(2), '(3,)'), ([1.0, 1.0], [[1.0, 2.0], [2.0, 1.0]], '2.0'),
    ([1.0, 1.0], [[1.0, 0.5], [0.0, 1.0]], '0.5'), ([1.0, 1.0], [[math.nan, 0], [0, 1]], 'nan'),
    ([1.0, 1.0], np.eye(3), '(3, 3)'),
])
def test_bad_measurements_are_named(y, Q, named):
    belief = SampleBelief(X0, P0, SENSOR, n_samples=50)
    with pytest.raises(FilterInputError) as info:
        belief.detect(y, Q, (-12.0, 0.0), 0.0)
    assert named in str(info.value)
    with pytest.raises(ValueError, match='heading'):
        belief.miss((-12.0, 0.0), math.nan)


# --- tightness and detectable mass ------------------------------------------------------------
def test_is_tight():
    assert SampleBelief(X0, 0.5 * np.eye(2), SENSOR, seed=1).is_tight()
    assert not SampleBelief(X0, P0, SENSOR, seed=1).is_tight()  # tr = 13 m^2
    rng = np.random.default_rng(0)
    near = rng.normal(0.0, 0.3, (970, 2))
    belief = SampleBelief(X0, 0.5 * np.eye(2), SENSOR, n_samples=1000)
    # Set the samples directly: 3 % of the weight in a distant lobe (tr(cov) ~ 2 m^2) ...
    belief._x = np.concatenate([near, rng.normal(0.0, 0.3, (30, 2)) + [8.0, 0.0]])
    assert np.trace(belief.cov) < 4.0 and not belief.is_tight()
    # ... or two balanced lobes 1.6 m apart: the moments cover both, which is honest.
    belief._x = np.concatenate([near[:500] - [0.8, 0.0], near[500:] + [0.8, 0.0],
                                rng.normal(0.0, 0.3, (30, 2))])
    assert belief.is_tight()
    # ... but not a set collapsed onto a few points: its covariance is of those points only
    belief._x = np.repeat(rng.normal(0.0, 0.3, (99, 2)), [11] * 10 + [10] * 89, axis=0)
    assert np.trace(belief.cov) < 4.0 and not belief.is_tight()
    belief._x[0] += 1e-3  # 100 distinct samples: TIGHT_DISTINCT of N
    assert belief.is_tight()


def test_refine_spreads_a_weight_one_sample_over_the_peak_it_found():
    # pi L is N(P, 0.01 I) (the prior; the picture looks away: L = 1 - p_d = 1). One
    # sample at P carries all the weight, as after a defensive proposal hit a narrow peak
    # the kernels missed; its component had covariance I.
    peak = np.array([3.0, -2.0])
    belief = SampleBelief(peak, 0.01 * np.eye(2), SENSOR, n_samples=1000, seed=2)
    rng = np.random.default_rng(1)
    x = np.concatenate([[peak], peak + 20.0 + rng.normal(size=(999, 2))])
    iw = np.concatenate([[1.0], np.zeros(999)])
    picture = (np.array([0.0, 30.0]), math.pi / 2.0, 0.0, [])  # looking away
    x, iw, _ = belief._refine(x, iw, 0.0, np.broadcast_to(np.eye(2), (1000, 2, 2)), picture)
    w = iw / iw.sum()
    assert 1.0 / float(w @ w) >= REFINE_ESS * belief.n  # the ESS it refines to
    mean = w @ x
    cov = ((x - mean) * w[:, None]).T @ (x - mean)
    np.testing.assert_allclose(mean, peak, atol=0.03)
    np.testing.assert_allclose(cov, 0.01 * np.eye(2), atol=0.003)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_detectable_mass_is_the_weighted_detection_probability(mode):
    belief = SampleBelief(X0, P0, SENSOR, mode=mode, n_samples=1000, seed=8, dropout=0.2)
    belief.miss(*MISSES[0])  # unequal weights
    rng = np.random.default_rng(9)
    angles = rng.uniform(-math.pi, math.pi, 100)
    centres = np.stack([np.cos(angles), np.sin(angles)], -1) * rng.uniform(2.0, 35.0, (100, 1))
    headings = angles + math.pi + rng.normal(0.0, 0.4, 100)
    mass = belief.detectable_mass(centres, headings)
    expected = [belief.weights @ _p_detect(belief.samples, c, h, mode, 0.2)
                for c, h in zip(centres, headings)]
    np.testing.assert_allclose(mass, expected, rtol=1e-12, atol=1e-15)
    assert 0.05 < np.mean(mass) < 0.8
    with pytest.raises(ValueError, match=r'\(4,\)'):
        belief.detectable_mass(centres[:3], headings[:4].reshape(4))
