"""
Tests of the static-target Kalman filter against independent forms of the same update.

References: the covariance form K = P (P + Q)^-1, x+ = x + K (y - x), P+ = (I - K) P; the
information form inv(inv(P) + inv(Q)) with numpy.linalg.inv; and, for badly conditioned
pairs, the exact rational value of (P^-1 + Q^-1)^-1 computed with fractions.Fraction.
"""

from fractions import Fraction
import math

from activeloc_ros.estimation import kalman
from activeloc_ros.estimation.kalman import FilterInputError, StaticTargetKF
import numpy as np
import pytest
from scipy import stats

EPS = np.finfo(float).eps


def _spd(rng, cond=None, scale=None):
    """Return a random SPD 2x2 matrix with the given condition number and largest eigenvalue."""
    cond = 10.0 ** rng.uniform(0.0, 3.0) if cond is None else cond
    scale = 10.0 ** rng.uniform(-3.0, 4.0) if scale is None else scale
    theta = rng.uniform(0.0, math.pi)
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    m = rot @ np.diag([scale, scale / cond]) @ rot.T
    return 0.5 * (m + m.T)


def _exact_fused(P, Q):
    """Return (P^-1 + Q^-1)^-1 in exact rational arithmetic, rounded to float at the end."""
    def inv(a):
        det = a[0][0] * a[1][1] - a[0][1] * a[1][0]
        return [[a[1][1] / det, -a[0][1] / det], [-a[1][0] / det, a[0][0] / det]]

    p = [[Fraction(float(v)) for v in row] for row in P]
    q = [[Fraction(float(v)) for v in row] for row in Q]
    pi, qi = inv(p), inv(q)
    out = inv([[pi[r][c] + qi[r][c] for c in range(2)] for r in range(2)])
    return np.array([[float(v) for v in row] for row in out])


def _covariance_form(x, P, y, Q):
    K = P @ np.linalg.inv(P + Q)  # K = P (P + Q)^-1
    return x + K @ (y - x), (np.eye(2) - K) @ P


def _information_form(x, P, y, Q):
    P_new = np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(Q))
    return P_new @ (np.linalg.inv(P) @ x + np.linalg.inv(Q) @ y), P_new


def _is_pd(m):
    try:
        np.linalg.cholesky(m)
    except np.linalg.LinAlgError:
        return False
    return True


# ---------------------------------------------------------------------------------------------
# the update itself


@pytest.mark.parametrize('seed', range(20))
def test_update_matches_covariance_and_information_forms(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        scale = 10.0 ** rng.uniform(-2.0, 3.0)
        P = _spd(rng, scale=scale)
        Q = _spd(rng, scale=scale * 10.0 ** rng.uniform(-1.0, 1.0))
        x = rng.normal(0.0, 10.0, 2)
        y = x + rng.multivariate_normal(np.zeros(2), P + Q)
        kf = StaticTargetKF(x, P)
        result = kf.update(y, Q)
        assert result.accepted
        xc, Pc = _covariance_form(x, P, y, Q)
        xi, Pi = _information_form(x, P, y, Q)
        tol = 1e-9 * np.linalg.norm(Pi)
        np.testing.assert_allclose(kf.P, Pc, rtol=0, atol=tol)
        np.testing.assert_allclose(kf.P, Pi, rtol=0, atol=tol)
        np.testing.assert_allclose(kalman.fuse_cov(P, Q), Pi, rtol=0, atol=tol)
        xtol = 1e-9 * (np.linalg.norm(x) + np.linalg.norm(y))
        np.testing.assert_allclose(kf.x, xc, rtol=0, atol=xtol)
        np.testing.assert_allclose(kf.x, xi, rtol=0, atol=xtol)
        np.testing.assert_array_equal(kf.P, kf.P.T)
        assert _is_pd(kf.P)
        nu = y - x
        assert result.mahalanobis2 == pytest.approx(nu @ np.linalg.inv(P + Q) @ nu, rel=1e-9)
        assert kf.n_fused == 1


@pytest.mark.parametrize('cond', [1e4, 1e6, 1e8, 1e10])
def test_fuse_cov_badly_conditioned_against_exact(cond):
    rng = np.random.default_rng(int(math.log10(cond)))
    for _ in range(200):
        P = _spd(rng, cond=cond * rng.uniform(0.5, 2.0))
        Q = _spd(rng, cond=cond * rng.uniform(0.5, 2.0))
        exact = _exact_fused(P, Q)
        got = kalman.fuse_cov(P, Q)
        kappa = max(np.linalg.cond(P), np.linalg.cond(Q), np.linalg.cond(exact))
        # backward-stable bound: relative error of order eps * condition number
        err = np.linalg.norm(got - exact) / np.linalg.norm(exact)
        assert err <= 10.0 * EPS * kappa, (err, kappa, P, Q)
        # the explicit-inverse form meets the same bound (sanity check of the reference)
        inv_form = np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(Q))
        assert np.linalg.norm(inv_form - exact) / np.linalg.norm(exact) <= 10.0 * EPS * kappa
        np.testing.assert_array_equal(got, got.T)
        if cond <= 1e8:
            assert _is_pd(got), (P, Q, got)


def test_fuse_cov_vectorised_matches_loop():
    rng = np.random.default_rng(100)
    Ps = np.array([_spd(rng) for _ in range(30)]).reshape(5, 6, 2, 2)
    Qs = np.array([_spd(rng) for _ in range(30)]).reshape(5, 6, 2, 2)
    out = kalman.fuse_cov(Ps, Qs)
    assert out.shape == (5, 6, 2, 2)
    for a in range(5):
        for b in range(6):
            ref = np.linalg.inv(np.linalg.inv(Ps[a, b]) + np.linalg.inv(Qs[a, b]))
            np.testing.assert_allclose(out[a, b], ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    # broadcasting one P against many Q
    out = kalman.fuse_cov(Ps[0, 0], Qs[0])
    for b in range(6):
        ref = np.linalg.inv(np.linalg.inv(Ps[0, 0]) + np.linalg.inv(Qs[0, b]))
        np.testing.assert_allclose(out[b], ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_trace_strictly_decreases_lemma_3_1():
    """Lemma 3.1: tr (P^-1 + Q^-1)^-1 < tr P and < tr Q for SPD P, Q."""
    rng = np.random.default_rng(31)
    for _ in range(5000):
        P = _spd(rng, cond=10.0 ** rng.uniform(0.0, 6.0))
        Q = _spd(rng, cond=10.0 ** rng.uniform(0.0, 6.0))
        fused = kalman.fuse_cov(P, Q)
        assert np.trace(fused) < np.trace(P)
        assert np.trace(fused) < np.trace(Q)
        # Loewner order as well: P - P+ is PSD, up to rounding of order eps * cond * |P|
        kappa = max(np.linalg.cond(P), np.linalg.cond(Q))
        assert np.linalg.eigvalsh(P - fused).min() >= -10.0 * EPS * kappa * np.abs(P).max()


def test_sequential_updates_equal_batch_information():
    rng = np.random.default_rng(8)
    x0 = np.array([3.0, -1.0])
    P0 = _spd(rng, scale=100.0)
    kf = StaticTargetKF(x0, P0)
    info = np.linalg.inv(P0)
    info_vec = info @ x0
    for _ in range(25):
        Q = _spd(rng, scale=10.0 ** rng.uniform(-1.0, 2.0))
        y = rng.normal(0.0, 5.0, 2)
        assert kf.update(y, Q).accepted
        info = info + np.linalg.inv(Q)
        info_vec = info_vec + np.linalg.inv(Q) @ y
    P_ref = np.linalg.inv(info)
    np.testing.assert_allclose(kf.P, P_ref, rtol=0, atol=1e-9 * np.abs(P_ref).max())
    np.testing.assert_allclose(kf.x, P_ref @ info_vec, rtol=0, atol=1e-8)
    assert kf.n_fused == 25


def test_kf_update_procedural_matches_class():
    rng = np.random.default_rng(9)
    for _ in range(100):
        x = rng.normal(0.0, 3.0, 2)
        P, Q = _spd(rng), _spd(rng)
        y = rng.normal(0.0, 3.0, 2)
        kf = StaticTargetKF(x, P)
        kf.update(y, Q)
        x2, P2 = kalman.kf_update(x, P, y, Q)
        np.testing.assert_array_equal(x2, kf.x)
        np.testing.assert_array_equal(P2, kf.P)
        xi, Pi = _information_form(x, P, y, Q)
        np.testing.assert_allclose(P2, Pi, rtol=0, atol=1e-9 * np.abs(Pi).max())


# ---------------------------------------------------------------------------------------------
# rejected inputs


GOOD_Y = np.array([1.0, 2.0])
GOOD_Q = np.array([[2.0, 0.3], [0.3, 1.0]])
BAD_Y = {
    'nan': [math.nan, 0.0],
    'inf': [0.0, math.inf],
    'minus_inf': [-math.inf, 0.0],
    'shape3': [1.0, 2.0, 3.0],
    'shape21': [[1.0], [2.0]],
    'scalar': 1.0,
}
BAD_Q = {
    'nan': [[math.nan, 0.0], [0.0, 1.0]],
    'inf': [[math.inf, 0.0], [0.0, 1.0]],
    'asymmetric': [[2.0, 0.5], [0.1, 1.0]],
    'zero': [[0.0, 0.0], [0.0, 0.0]],
    'negative_definite': [[-1.0, 0.0], [0.0, -2.0]],
    'indefinite': [[1.0, 2.0], [2.0, 1.0]],
    'singular': [[1.0, 1.0], [1.0, 1.0]],
    'huge': [[1e308, 0.0], [0.0, 1e308]],
    'shape3': np.eye(3),
    'shape4': [1.0, 0.0, 0.0, 1.0],
    'shape2': [1.0, 1.0],
}


def _filter():
    return StaticTargetKF([5.0, -3.0], [[4.0, 1.0], [1.0, 3.0]])


def _assert_unchanged(kf, x, P):
    np.testing.assert_array_equal(kf.x, x)
    np.testing.assert_array_equal(kf.P, P)
    assert kf.n_fused == 0


@pytest.mark.parametrize('name', sorted(BAD_Y))
def test_bad_measurement_rejected_state_unchanged(name):
    kf = _filter()
    x, P = kf.x.copy(), kf.P.copy()
    with pytest.raises(FilterInputError, match='measurement'):
        kf.update(BAD_Y[name], GOOD_Q)
    _assert_unchanged(kf, x, P)


@pytest.mark.parametrize('name', sorted(BAD_Q))
def test_bad_measurement_covariance_rejected_state_unchanged(name):
    kf = _filter()
    x, P = kf.x.copy(), kf.P.copy()
    with pytest.raises(FilterInputError, match='measurement covariance'):
        kf.update(GOOD_Y, BAD_Q[name])
    _assert_unchanged(kf, x, P)
    # the filter still works afterwards
    assert kf.update(GOOD_Y, GOOD_Q).accepted


@pytest.mark.parametrize('name', sorted(BAD_Q))
def test_bad_prior_covariance_rejected(name):
    with pytest.raises(FilterInputError, match='prior covariance'):
        StaticTargetKF([0.0, 0.0], BAD_Q[name])


@pytest.mark.parametrize('name', sorted(BAD_Y))
def test_bad_prior_mean_rejected(name):
    with pytest.raises(FilterInputError, match='prior mean'):
        StaticTargetKF(BAD_Y[name], GOOD_Q)


def test_filter_input_error_is_value_error():
    assert issubclass(FilterInputError, ValueError)


def test_near_symmetric_covariance_accepted_and_symmetrised():
    kf = _filter()
    q = np.array([[2.0, 0.3], [0.3 * (1.0 + 1e-12), 1.0]])
    assert kf.update(GOOD_Y, q).accepted
    np.testing.assert_array_equal(kf.P, kf.P.T)


# ---------------------------------------------------------------------------------------------
# Mahalanobis gate


def test_chi2_gate_closed_form():
    # chi-square with 2 degrees of freedom: CDF(x) = 1 - exp(-x / 2)
    assert kalman.chi2_gate(0.999) == pytest.approx(-2.0 * math.log(1e-3), rel=1e-12)
    assert kalman.chi2_gate(0.95) == pytest.approx(-2.0 * math.log(0.05), rel=1e-12)
    assert kalman.chi2_gate(0.999, dof=1) == pytest.approx(10.827566170662733, rel=1e-9)
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError):
            kalman.chi2_gate(bad)


def test_gate_refuses_outlier_and_fuses_inlier():
    gate = kalman.chi2_gate(0.999)
    x0, P0 = np.array([10.0, 20.0]), np.array([[4.0, 1.0], [1.0, 2.0]])
    Q = np.array([[1.0, -0.2], [-0.2, 0.5]])
    S = P0 + Q
    # direction of least innovation variance: the smallest step that leaves the gate
    w, v = np.linalg.eigh(S)
    unit = v[:, 0]
    outlier = x0 + 1.05 * math.sqrt(gate * w[0]) * unit  # d^2 = 1.1025 gate
    inlier = x0 + 0.95 * math.sqrt(gate * w[0]) * unit  # d^2 = 0.9025 gate
    kf = StaticTargetKF(x0, P0, gate=gate)
    result = kf.update(outlier, Q)
    assert not result.accepted
    assert result.mahalanobis2 == pytest.approx(1.05 ** 2 * gate, rel=1e-9)
    assert 'gate' in result.reason
    np.testing.assert_array_equal(kf.x, x0)
    np.testing.assert_array_equal(kf.P, P0)
    assert kf.n_fused == 0
    result = kf.update(inlier, Q)
    assert result.accepted
    assert result.mahalanobis2 == pytest.approx(0.95 ** 2 * gate, rel=1e-9)
    xi, Pi = _information_form(x0, P0, inlier, Q)
    np.testing.assert_allclose(kf.x, xi, atol=1e-10)
    np.testing.assert_allclose(kf.P, Pi, atol=1e-12)
    assert kf.n_fused == 1
    # without a gate the outlier is fused
    ungated = StaticTargetKF(x0, P0)
    assert ungated.update(outlier, Q).accepted


def test_gate_false_alarm_rate_matches_probability():
    """Consistent measurements exceed the 99.9 % gate about 0.1 % of the time."""
    gate = kalman.chi2_gate(0.999)
    rng = np.random.default_rng(77)
    x0, P0 = np.zeros(2), np.array([[4.0, 1.0], [1.0, 2.0]])
    Q = np.array([[1.0, 0.0], [0.0, 3.0]])
    ys = rng.multivariate_normal(x0, P0 + Q, size=10_000)
    refused, m2 = 0, []
    for y in ys:
        kf = StaticTargetKF(x0, P0, gate=gate)
        result = kf.update(y, Q)
        refused += not result.accepted
        m2.append(result.mahalanobis2)
    m2 = np.array(m2)
    n = len(ys)
    # exact binomial bounds, each tail 1e-5: refusals at 0.1 %, exceedances of 99 % at 1 %
    assert refused <= stats.binom.isf(1e-5, n, 1e-3)
    assert refused == int(np.sum(m2 > gate))
    above = int(np.sum(m2 > kalman.chi2_gate(0.99)))
    assert stats.binom.ppf(1e-5, n, 1e-2) <= above <= stats.binom.isf(1e-5, n, 1e-2)
    # d^2 ~ chi-square(2): mean 2, standard error 2 / sqrt(n)
    assert abs(m2.mean() - 2.0) < 5.0 * 2.0 / math.sqrt(n)


@pytest.mark.parametrize('gate', [0.0, -1.0, math.nan, math.inf])
def test_invalid_gate_rejected(gate):
    with pytest.raises(ValueError):
        StaticTargetKF([0.0, 0.0], np.eye(2), gate=gate)


def test_reinitialisation_after_consecutive_rejections():
    gate = kalman.chi2_gate(0.999)
    x0, P0 = np.array([0.0, 0.0]), np.eye(2)
    Q = np.array([[0.5, 0.1], [0.1, 0.4]])
    far = np.array([50.0, -20.0])  # d^2 ~ 2e3, far outside the gate
    kf = StaticTargetKF(x0, P0, gate=gate, max_rejections=3, inflation=4.0)
    for _ in range(2):
        assert not kf.update(far, Q).accepted
        np.testing.assert_array_equal(kf.x, x0)
        np.testing.assert_array_equal(kf.P, P0)
    # an inlier in between resets the count
    assert kf.update(np.array([0.1, 0.0]), Q).accepted
    x1, P1 = kf.x.copy(), kf.P.copy()
    for _ in range(2):
        assert not kf.update(far, Q).accepted
        np.testing.assert_array_equal(kf.x, x1)
        np.testing.assert_array_equal(kf.P, P1)
    result = kf.update(far, Q)
    assert result.accepted and result.reinitialised
    np.testing.assert_array_equal(kf.x, far)  # x = y
    np.testing.assert_allclose(kf.P, 4.0 * Q, rtol=1e-15)  # P = inflation Q
    assert kf.n_reinitialised == 1
    # once restarted, measurements near the new state are fused normally
    assert kf.update(far + 0.1, Q).accepted
    # with max_rejections=None the filter never restarts
    never = StaticTargetKF(x0, P0, gate=gate, max_rejections=None)
    for _ in range(20):
        assert not never.update(far, Q).accepted
    np.testing.assert_array_equal(never.x, x0)
