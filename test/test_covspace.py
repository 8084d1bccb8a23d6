"""
Tests of the covariance set C and its projection against its definition (paper eqs. 6-10).

L, A, T and beta are recomputed here from their definitions; the projection is compared
with a brute force built on numpy.linalg.eigh and plain nearest-value loops.
"""

import math

from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.model import CovSpaceConfig
from activeloc_ros.solver import covspace
from activeloc_ros.solver.covspace import CovarianceSet
from activeloc_ros.solver.local_dp import LocalProblem
import numpy as np
import pytest
from scipy import stats


@pytest.fixture(scope='module')
def paper():
    return load_mission('paper_single')


@pytest.fixture(scope='module')
def problem(paper):
    return LocalProblem(paper.sensor, paper.grid, paper.cov_space, paper.planner.rho,
                        paper.planner.gamma_local)


def _grids(cfg: CovSpaceConfig, beta: float):
    """Return L, A, T from paper eqs. 7-9, with plain Python loops."""
    n_l, n_a, n_t = cfg.n_lambda, cfg.n_alpha, cfg.n_theta
    lams = [beta * math.exp(cfg.kappa_lambda * (j - n_l) / n_l) for j in range(1, n_l + 1)]
    alps = [math.exp(cfg.kappa_alpha * (j - n_a) / n_a) for j in range(1, n_a + 1)]
    ths = [math.pi * (j - 1) / n_t for j in range(1, n_t + 1)]
    return lams, alps, ths


def _member(lam, alpha, theta):
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return rot @ np.diag([lam, alpha * lam]) @ rot.T


def _nearest(value, grid):
    """Index of the smallest |value - g|, first index on ties (plain loop)."""
    best, best_d = 0, abs(value - grid[0])
    for k in range(1, len(grid)):
        d = abs(value - grid[k])
        if d < best_d:
            best, best_d = k, d
    return best


def _brute_project(cov, cfg, lams, alps, ths):
    """Projection Pi by eigh and per-feature nearest values (paper eq. 10)."""
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    lam1, lam2 = float(w[1]), float(w[0])
    major = v[:, 1]
    theta = math.atan2(major[1], major[0]) % math.pi
    if lam1 == lam2:
        theta = 0.0
    lgrid = list(lams) + [0.0]
    li = _nearest(lam1, lgrid)
    if li == len(lams):
        return 0
    ai = _nearest(lam2 / lam1, alps)
    ti = _nearest(theta, list(ths) + [math.pi])
    if ti == len(ths):
        ti = 0
    return 1 + (li * cfg.n_alpha + ai) * cfg.n_theta + ti


# ---------------------------------------------------------------------------------------------
# sizes and beta


def test_paper_single_sizes(paper, problem):
    assert problem.n_cov == 1 + 10 * 10 * 15 == 1501
    assert paper.cov_space.size == 1501
    assert problem.n_views == 100
    assert problem.n_views * problem.n_cov == 150_100
    assert problem.covset.matrices.shape == (1501, 2, 2)
    assert problem.next_cov.shape == (1501, 100)


def test_beta_is_on_axis_trace_at_outer_ring(paper, problem):
    s = paper.sensor
    f = 0.5 * s.image_width_px / math.tan(0.5 * s.fov_rad)
    b, sigma, r = s.baseline_m, s.pixel_sigma_px, paper.grid.radius_m
    assert f * b / r >= s.min_disparity_px  # the outer ring is (just) within range
    beta = sigma ** 2 * r ** 2 / (2.0 * f ** 2) + 2.0 * sigma ** 2 * r ** 4 / (f ** 2 * b ** 2)
    assert problem.covset.beta == pytest.approx(beta, rel=1e-9)
    assert beta == pytest.approx(2513.3, rel=1e-3)  # order of magnitude cross-check
    # beta is the max over all views of tr Q: every view's trace is at most beta
    for k in range(problem.n_views):
        rad = float(np.hypot(*problem.grid.offsets[k]))
        tr = sigma ** 2 * rad ** 2 / (2 * f ** 2) + 2 * sigma ** 2 * rad ** 4 / (f * b) ** 2
        assert np.trace(problem.view_cov[k]) == pytest.approx(tr, rel=1e-9)
        assert tr <= beta * (1.0 + 1e-12)


# ---------------------------------------------------------------------------------------------
# layout


@pytest.mark.parametrize('cfg', [
    CovSpaceConfig(),
    CovSpaceConfig(n_lambda=3, n_alpha=2, n_theta=3, kappa_lambda=4.0, kappa_alpha=3.0),
    CovSpaceConfig(n_lambda=1, n_alpha=1, n_theta=1),
])
def test_layout(cfg):
    beta = 7.25
    cs = CovarianceSet(cfg, beta)
    lams, alps, ths = _grids(cfg, beta)
    np.testing.assert_allclose(cs.lambdas, lams, rtol=1e-14)
    np.testing.assert_allclose(cs.alphas, alps, rtol=1e-14)
    np.testing.assert_allclose(cs.thetas, ths, rtol=1e-14, atol=0)
    assert cs.lambdas[-1] == pytest.approx(beta) and cs.alphas[-1] == 1.0 and cs.thetas[0] == 0
    assert cs.size == 1 + cfg.n_lambda * cfg.n_alpha * cfg.n_theta
    np.testing.assert_array_equal(cs.matrices[0], np.zeros((2, 2)))
    for li, lam in enumerate(lams):
        for ai, alp in enumerate(alps):
            for ti, th in enumerate(ths):
                k = 1 + (li * cfg.n_alpha + ai) * cfg.n_theta + ti
                assert int(cs.index(li, ai, ti)) == k
                np.testing.assert_allclose(cs.matrices[k], _member(lam, alp, th), rtol=0,
                                           atol=1e-13 * lam)
                np.testing.assert_array_equal(cs.matrices[k], cs.matrices[k].T)
    np.testing.assert_allclose(cs.traces, np.trace(cs.matrices, axis1=1, axis2=2), rtol=1e-14)


def test_invalid_beta_rejected():
    for beta in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            CovarianceSet(CovSpaceConfig(), beta)


# ---------------------------------------------------------------------------------------------
# projection


def test_projection_idempotent_on_members(problem):
    cs = problem.covset
    cfg = cs.config
    idx = cs.project(cs.matrices)
    assert idx.shape == (cs.size,)
    assert idx[0] == 0
    for k in range(1, cs.size):
        ai = ((k - 1) // cfg.n_theta) % cfg.n_alpha
        # Every member maps to itself as a matrix; alpha = 1 members are isotropic and the
        # same matrix for every theta, so only their matrix (not their index) is unique.
        np.testing.assert_allclose(cs.matrices[idx[k]], cs.matrices[k], rtol=0,
                                   atol=1e-12 * cs.traces[k])
        if cs.alphas[ai] != 1.0:
            assert idx[k] == k, k
    np.testing.assert_array_equal(cs.project(cs.matrices[idx]), idx)


def test_lambda_towards_zero_gives_zero_index(problem):
    cs = problem.covset
    half = 0.5 * cs.lambdas[0]
    assert cs.project(np.zeros((2, 2))) == 0
    assert cs.project(np.diag([1e-300, 1e-300])) == 0
    # isotropic matrices have lambda1 = x exactly
    assert cs.project(math.nextafter(half, 0.0) * np.eye(2)) == 0
    assert cs.project(0.4 * cs.lambdas[0] * np.eye(2)) == 0
    below = _member(0.49 * cs.lambdas[0], 0.3, 1.0)
    assert cs.project(below) == 0
    above = cs.project(math.nextafter(half, 1.0) * np.eye(2))
    assert above == int(cs.index(0, cs.config.n_alpha - 1, 0))
    # exactly half-way between L[0] and 0: a tie, resolved to the first entry of L u {0}
    assert cs.project(half * np.eye(2)) == int(cs.index(0, cs.config.n_alpha - 1, 0))


def test_theta_wraps_at_pi(problem):
    cs = problem.covset
    lam, alp = cs.lambdas[6], cs.alphas[2]
    for th in (math.pi - 1e-6, math.pi - 1e-3, math.nextafter(math.pi, 0.0), -1e-4):
        k = int(cs.project(_member(lam, alp, th)))
        assert k == int(cs.index(6, 2, 0)), (th, k)
    step = math.pi / cs.config.n_theta
    # just below the midpoint between T[-1] and pi: stays at the last theta
    k = int(cs.project(_member(lam, alp, math.pi - 0.5 * step - 1e-6)))
    assert k == int(cs.index(6, 2, cs.config.n_theta - 1))
    k = int(cs.project(_member(lam, alp, math.pi - 0.5 * step + 1e-6)))
    assert k == int(cs.index(6, 2, 0))


def test_isotropic_gives_theta_zero(problem):
    cs = problem.covset
    top = cs.config.n_alpha - 1
    for li, lam in enumerate(cs.lambdas):
        assert cs.project(lam * np.eye(2)) == int(cs.index(li, top, 0))
    lam1, lam2, theta = covspace.eig2(3.0 * np.eye(2))
    assert (lam1, lam2, theta) == (3.0, 3.0, 0.0)


def test_nearest_first_index_on_ties():
    grid = np.array([0.0, 1.0, 2.0, 4.0])
    values = np.array([0.5, 1.5, 3.0, -1.0, 10.0, 1.0, 2.9])
    got = covspace._nearest(values, grid)
    np.testing.assert_array_equal(got, [_nearest(v, list(grid)) for v in values])
    np.testing.assert_array_equal(got, [0, 1, 2, 0, 3, 1, 2])


def test_eig2_matches_eigh():
    rng = np.random.default_rng(21)
    for _ in range(2000):
        a = rng.normal(size=(2, 2)) * 10.0 ** rng.uniform(-3, 3)
        m = a @ a.T
        lam1, lam2, theta = covspace.eig2(m)
        w, v = np.linalg.eigh(m)
        assert lam1 == pytest.approx(w[1], rel=1e-9, abs=1e-12 * w[1])
        assert lam2 == pytest.approx(w[0], rel=1e-7, abs=1e-10 * w[1])
        assert 0.0 <= theta < math.pi
        if w[1] - w[0] > 1e-6 * w[1]:
            ref = math.atan2(v[1, 1], v[0, 1]) % math.pi
            diff = abs(theta - ref)
            assert min(diff, math.pi - diff) < 1e-6, (theta, ref)


@pytest.mark.parametrize('seed', range(5))
def test_projection_matches_brute_force(problem, seed):
    cs = problem.covset
    cfg = cs.config
    lams, alps, ths = _grids(cfg, cs.beta)
    rng = np.random.default_rng(seed)
    n = 400
    lam1 = 10.0 ** rng.uniform(math.log10(0.3 * lams[0]), math.log10(2.0 * lams[-1]), n)
    alpha = 10.0 ** rng.uniform(-6.0, 0.0, n)
    theta = rng.uniform(-math.pi, 2.0 * math.pi, n)
    mats = np.array([_member(lam1[k], alpha[k], theta[k]) for k in range(n)])
    got = cs.project(mats)
    expected = [_brute_project(m, cfg, lams, alps, ths) for m in mats]
    mismatch = [k for k in range(n) if got[k] != expected[k]]
    assert not mismatch, [(k, got[k], expected[k]) for k in mismatch[:5]]
    np.testing.assert_array_equal(cs.project_matrix(mats), cs.matrices[got])
    # generic SPD matrices (random factors), not built from features
    fac = rng.normal(size=(n, 2, 2)) * np.sqrt(10.0 ** rng.uniform(-3.0, 3.5, n))[:, None, None]
    spd = fac @ np.swapaxes(fac, 1, 2)
    got = cs.project(spd)
    expected = [_brute_project(m, cfg, lams, alps, ths) for m in spd]
    assert [int(g) for g in got] == expected
    # the draws cover the set: zero and many distinct members
    assert 0 in expected and len(set(expected)) > 100


def test_ellipse_points_lie_on_the_95_percent_contour():
    rng = np.random.default_rng(11)
    a = rng.normal(size=(2, 2))
    P = a @ a.T + 0.1 * np.eye(2)
    x = np.array([3.0, -2.0])
    pts = covspace.ellipse_points(x, P, n=64)
    d = pts - x
    m2 = np.einsum('ni,ij,nj->n', d, np.linalg.inv(P), d)
    np.testing.assert_allclose(m2, stats.chi2.ppf(0.95, 2), rtol=1e-10)
    np.testing.assert_allclose(pts[0], pts[-1])
