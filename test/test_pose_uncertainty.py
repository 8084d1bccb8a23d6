"""
Rig pose and mount uncertainty in the estimators and the direct loop (issue 13, item 3).

Jacobians against finite differences, J S J^T against a Monte Carlo of perturbed poses, the
world fusion against a hand-written information update, the pixel filter against a
numerical minimisation of its cost, the pixel-mode sample belief against a grid posterior,
the simulator's believed pose, and the NEES of a small direct-loop Monte Carlo with white
pose noise (matched: within a binomial bound; told zero: far outside it). No rclpy.
"""

import math

from activeloc_ros.direct_loop import draw_truths, PoseNoise, run_mission
from activeloc_ros.estimation.kalman import chi2_gate, FilterInputError
from activeloc_ros.estimation.pixel_filter import PixelStereoFilter
from activeloc_ros.estimation.rig_pose import (
    measurement_pose_jacobian, pixel_pose_covariance, pixel_pose_jacobian,
    pose_measurement_covariance, rig_covariance, rig_from_base,
)
from activeloc_ros.estimation.sample_belief import SampleBelief
from activeloc_ros.estimation.stereo import (
    camera_to_world, heading_towards, StereoModel, world_to_camera,
)
from activeloc_ros.estimation.target_belief import TargetBelief
from activeloc_ros.mission.config import load_mission
from activeloc_ros.planners.registry import make_planner
import mission_harness as h
import numpy as np
import pytest
from scipy import optimize, stats

CHI2_999 = chi2_gate(0.999)
MOUNT = (0.4, -0.15, 0.2)
S_BASE = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.003], [0.002, -0.003, 0.0004]])


@pytest.fixture(scope='module')
def stereo():
    return StereoModel(load_mission('paper_single').sensor)


def _fd_jacobian(fun, p, eps=1e-6):
    """Central differences of fun (R^3 -> R^k) at p: (k, 3)."""
    p = np.asarray(p, dtype=float)
    cols = []
    for i in range(p.size):
        dp = np.zeros_like(p)
        dp[i] = eps
        cols.append((np.asarray(fun(p + dp)) - np.asarray(fun(p - dp))) / (2.0 * eps))
    return np.stack(cols, -1)


def _rig(p, mount=MOUNT):
    centre, heading = rig_from_base(p[:2], p[2], mount)
    return np.array([*centre, heading])


def test_rig_covariance_is_the_mount_jacobian_of_finite_differences():
    base = np.array([3.0, -2.0, 0.7])
    J = _fd_jacobian(_rig, base)
    np.testing.assert_allclose(rig_covariance(base[2], MOUNT, S_BASE), J @ S_BASE @ J.T,
                               rtol=1e-7, atol=1e-12)
    # No mount: the rig pose is the base pose.
    np.testing.assert_array_equal(rig_covariance(0.7, (0.0, 0.0, 0.0), S_BASE), S_BASE)


def test_measurement_pose_jacobian_matches_finite_differences():
    cam = np.array([1.2, 9.0])  # the point in the camera frame, fixed by the picture

    def y_of(pose):  # y = c + R(h) [X, Z]
        return camera_to_world(cam, pose[:2], pose[2])

    pose = np.array([1.0, 2.0, 0.4])
    y = y_of(pose)
    np.testing.assert_allclose(measurement_pose_jacobian(y, pose[:2]), _fd_jacobian(y_of, pose),
                               atol=1e-8)


def test_pixel_pose_jacobian_matches_finite_differences_and_is_minus_h_j(stereo):
    x = np.array([4.0, 13.0])  # the target (world)
    pose = np.array([1.0, -3.0, 1.2])

    def pixels(p):
        return stereo.project(world_to_camera(x, p[:2], p[2]))

    J_u = pixel_pose_jacobian(stereo, x, pose[:2], pose[2])
    np.testing.assert_allclose(J_u, _fd_jacobian(pixels, pose), rtol=1e-6, atol=1e-6)
    # Moving the rig by dp moves the point by -J dp in the rig's eyes: J_u = -H J.
    H = PixelStereoFilter(x, np.eye(2), stereo).measure(x, pose[:2], pose[2])[1]
    np.testing.assert_allclose(J_u, -H @ measurement_pose_jacobian(x, pose[:2]), rtol=1e-12,
                               atol=1e-9)
    with pytest.raises(ValueError, match='not in front'):
        pixel_pose_jacobian(stereo, pose[:2] - [0.0, 5.0], pose[:2], pose[2])


def test_pose_measurement_covariance_matches_a_monte_carlo_of_perturbed_poses():
    """With y = c + R(h) cam and (c, h) ~ N(pose, S), the sample covariance of y is J S J^T."""
    rng = np.random.default_rng(5)
    cam = np.array([-2.0, 15.0])
    pose = np.array([0.5, 1.0, -0.3])
    S = np.array([[0.01, 0.002, 0.0], [0.002, 0.02, 0.0003], [0.0, 0.0003, 0.0001]])
    n = 40000
    poses = pose + rng.multivariate_normal(np.zeros(3), S, size=n)
    ys = camera_to_world(np.broadcast_to(cam, (n, 2)), poses[:, :2], poses[:, 2])
    y = camera_to_world(cam, pose[:2], pose[2])
    want = pose_measurement_covariance(y, pose[:2], S)
    got = np.cov(ys.T)
    # sample covariance: each entry within ~4 standard errors sqrt((C_ii C_jj + C_ij^2) / n)
    se = np.sqrt((np.outer(np.diag(want), np.diag(want)) + want ** 2) / n)
    assert np.all(np.abs(got - want) < 4.0 * se), (got, want)


def test_world_fusion_with_pose_covariance_is_the_information_update():
    x0, P0 = np.array([0.0, 0.0]), np.array([[1.5, 0.2], [0.2, 1.0]])
    sensor = load_mission('paper_single').sensor
    belief = TargetBelief(x0, P0, sensor, 'gaussian', 'world')
    assert belief.phase == 'filter'
    centre, heading = np.array([-10.0, 1.0]), 0.1
    y, Q = np.array([0.4, -0.3]), np.array([[0.3, 0.05], [0.05, 0.02]])
    S = np.array([[0.01, 0.0, 0.001], [0.0, 0.02, 0.0], [0.001, 0.0, 0.0004]])
    belief.detect(y, Q, centre, heading, pose_cov=S)
    # by hand: J = [[1, 0, -(x - c)_y], [0, 1, (x - c)_x]] at the filter's estimate x,
    # R = Q + J S J^T
    dx, dy = x0 - centre
    J = np.array([[1.0, 0.0, -dy], [0.0, 1.0, dx]])
    R = Q + J @ S @ J.T
    info = np.linalg.inv(P0) + np.linalg.inv(R)  # P+^-1 = P^-1 + R^-1
    P = np.linalg.inv(info)
    x = P @ (np.linalg.solve(P0, x0) + np.linalg.solve(R, y))  # x+ = P+ (P^-1 x + R^-1 y)
    np.testing.assert_allclose(belief.P, P, rtol=1e-10)
    np.testing.assert_allclose(belief.x, x, rtol=1e-10, atol=1e-12)
    # None is the exact pose: the update of Q alone, bit for bit.
    a = TargetBelief(x0, P0, sensor, 'gaussian', 'world')
    b = TargetBelief(x0, P0, sensor, 'gaussian', 'world')
    a.detect(y, Q, centre, heading)
    b.filter.update(y, Q)
    assert a.x.tobytes() == b.x.tobytes() and a.P.tobytes() == b.P.tobytes()
    with pytest.raises(FilterInputError, match='pose covariance'):
        a.detect(y, Q, centre, heading, pose_cov=-S)


@pytest.mark.parametrize('method', ['batch', 'iekf'])
def test_pixel_filter_with_pose_covariance_minimises_the_weighted_pixel_cost(stereo, method):
    x0, P0 = np.array([0.0, 12.0]), np.array([[0.5, 0.1], [0.1, 2.0]])
    centre, heading = np.array([0.5, 0.0]), math.pi / 2
    truth = np.array([0.3, 12.5])
    z = stereo.project(world_to_camera(truth, centre, heading)) + [0.4, -0.3]
    y = camera_to_world(stereo.triangulate(z), centre, heading)
    S = np.diag([0.02 ** 2, 0.03 ** 2, 0.01 ** 2])
    filt = PixelStereoFilter(x0, P0, stereo, method=method)
    assert filt.update_point(y, centre, heading, pose_cov=S).accepted
    # independently: R = sigma^2 I + J_u S J_u^T by finite differences at the prior mean,
    # cost minimised
    J_u = _fd_jacobian(lambda p: stereo.project(world_to_camera(x0, p[:2], p[2])),
                       np.array([*centre, heading]))
    R = stereo.sigma ** 2 * np.eye(2) + J_u @ S @ J_u.T
    R_inv, P0_inv = np.linalg.inv(R), np.linalg.inv(P0)

    def cost(x):
        r = z - stereo.project(world_to_camera(x, centre, heading))
        d = x - x0
        return 0.5 * d @ P0_inv @ d + 0.5 * r @ R_inv @ r

    best = optimize.minimize(cost, x0, method='Nelder-Mead',
                             options={'xatol': 1e-10, 'fatol': 1e-14, 'maxiter': 20000}).x
    np.testing.assert_allclose(filt.x, best, atol=1e-5)
    if method == 'batch':  # P = inverse Hessian of the cost at the optimum
        hess = _fd_jacobian(lambda x: _fd_jacobian(lambda v: [cost(v)], x, 1e-4)[0], best, 1e-4)
        np.testing.assert_allclose(filt.P, np.linalg.inv(0.5 * (hess + hess.T)), rtol=1e-3)
    without = PixelStereoFilter(x0, P0, stereo, method=method)
    without.update_point(y, centre, heading)
    assert np.linalg.det(filt.P) > 1.2 * np.linalg.det(without.P)  # the pose error widens P


def test_pixel_sample_belief_with_pose_covariance_matches_a_grid_posterior(stereo):
    x0, P0 = np.array([0.0, 10.0]), np.array([[1.0, 0.0], [0.0, 4.0]])
    centre, heading = np.zeros(2), math.pi / 2
    z = stereo.project(world_to_camera([0.2, 10.5], centre, heading)) + [0.3, -0.2]
    y = camera_to_world(stereo.triangulate(z), centre, heading)
    S = np.diag([0.05 ** 2, 0.05 ** 2, 0.02 ** 2])
    R = stereo.sigma ** 2 * np.eye(2) + pixel_pose_covariance(stereo, y, centre, heading, S)
    # grid posterior: N(x; x0, P0) N(z; h(x), R)
    gx, gy = np.meshgrid(np.linspace(-5, 5, 401), np.linspace(2, 18, 641), indexing='ij')
    pts = np.stack([gx.ravel(), gy.ravel()], 1)
    r = z - stereo.project(world_to_camera(pts, centre, heading))
    d = pts - x0
    log_p = -0.5 * np.einsum('ni,ij,nj->n', d, np.linalg.inv(P0), d) - \
        0.5 * np.einsum('ni,ij,nj->n', r, np.linalg.inv(R), r)
    w = np.exp(log_p - log_p.max())
    w /= w.sum()
    mean = w @ pts
    cov = (w[:, None] * (pts - mean)).T @ (pts - mean)
    errors = []
    for seed in range(4):
        belief = SampleBelief(x0, P0, stereo, 'pixel', seed=seed)
        belief.detect(y, np.eye(2), centre, heading, pose_cov=S)
        errors.append(np.sqrt(np.diag(belief.cov) / np.diag(cov)) - 1.0)
        np.testing.assert_allclose(belief.mean, mean, atol=0.3 * math.sqrt(cov[0, 0]))
    assert np.max(np.abs(np.mean(errors, axis=0))) < 0.06, errors
    exact = SampleBelief(x0, P0, stereo, 'pixel', seed=0)
    exact.detect(y, np.eye(2), centre, heading)
    assert exact.cov[0, 0] < 0.8 * cov[0, 0]  # without the pose term: too narrow


def test_gaussian_sample_belief_with_pose_covariance_is_the_detection_of_q_plus_jsj():
    sensor = load_mission('paper_single').sensor
    x0, P0 = np.zeros(2), 9.0 * np.eye(2)
    centre, heading = np.array([-12.0, 0.0]), 0.0
    y, Q = np.array([0.5, 0.2]), np.array([[0.5, 0.0], [0.0, 0.05]])
    S = np.diag([0.01, 0.01, 0.001])
    a = SampleBelief(x0, P0, sensor, 'gaussian', seed=3)
    b = SampleBelief(x0, P0, sensor, 'gaussian', seed=3)
    a.detect(y, Q, centre, heading, pose_cov=S)
    b.detect(y, Q + pose_measurement_covariance(y, centre, S), centre, heading)
    assert a.samples.tobytes() == b.samples.tobytes()


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_simulate_takes_the_truths_picture_and_expresses_it_with_the_belief(stereo, mode):
    truth = np.array([2.0, 20.0])
    c_t, h_t = np.array([0.0, 1.0]), heading_towards([0.0, 1.0], truth) + 0.05
    c_b, h_b = c_t + [0.1, -0.05], h_t + 0.02
    plain = stereo.simulate(truth, c_t, h_t, np.random.default_rng(1), mode)
    same = stereo.simulate(truth, c_t, h_t, np.random.default_rng(1), mode, believed=(c_t, h_t))
    assert plain[0].tobytes() == same[0].tobytes() and plain[1].tobytes() == same[1].tobytes()
    y_b, Q_b = stereo.simulate(truth, c_t, h_t, np.random.default_rng(1), mode,
                               believed=(c_b, h_b))
    # the same camera-frame point, seen from the believed rig
    np.testing.assert_allclose(world_to_camera(y_b, c_b, h_b), world_to_camera(plain[0], c_t, h_t),
                               rtol=1e-12)
    at = truth if mode == 'gaussian' else plain[0]
    want = stereo.world_cov(camera_to_world(world_to_camera(at, c_t, h_t), c_b, h_b), c_b, h_b)
    np.testing.assert_allclose(Q_b, want, rtol=1e-9)


# --- direct loop --------------------------------------------------------------------------
@pytest.fixture(scope='module')
def small_policy(tmp_path_factory):
    path = h.write_mission(tmp_path_factory.mktemp('pose'))
    mission, policy = h.mission_and_policy(path)
    return mission, policy


def _nees_values(mission, policy, seeds, pose_noise, estimator='world', noise='gaussian'):
    values = []
    for seed in seeds:
        result = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                             noise=noise, truths=draw_truths(mission, seed, mode='full'),
                             estimator=estimator, pose_noise=pose_noise)
        assert result.completed, seed
        values.extend(t.nees for t in result.targets if t.measurements)
    return np.array(values)


def test_zero_pose_noise_is_the_mission_without_pose_noise_bit_for_bit(small_policy):
    mission, policy = small_policy
    for noise in ('gaussian', 'pixel'):
        runs = [run_mission(mission, make_planner('dp', mission, policy), seed=2, noise=noise,
                            truths=draw_truths(mission, 2, mode='full'), estimator='pixel',
                            pose_noise=pose_noise)
                for pose_noise in (None, PoseNoise())]
        assert [t.final_estimate for t in runs[0].targets] == \
            [t.final_estimate for t in runs[1].targets]
        assert [t.covariance for t in runs[0].targets] == \
            [t.covariance for t in runs[1].targets]


def test_pose_noise_validation_names_the_value():
    with pytest.raises(ValueError, match='white_stddev'):
        PoseNoise(white_stddev=(0.1, -0.1, 0.0))
    with pytest.raises(ValueError, match='bias'):
        PoseNoise(bias=(0.1, math.nan, 0.0))
    with pytest.raises(ValueError, match='pose covariance'):
        PoseNoise(told_cov=np.eye(2))


def test_matched_white_pose_noise_keeps_the_nees_consistent(small_policy):
    """
    40 missions (80 targets) with yaw noise that dominates the lateral error at 12 m.

    Told to the filter, the fraction beyond the 99.9 % ellipse stays within the binomial
    bound of a consistent filter (P(k >= 3 | n, 0.001) < 0.001); told zero, it is far
    beyond it, so the test can fail.
    """
    mission, policy = small_policy
    white = (0.05, 0.05, 0.03)
    told = _nees_values(mission, policy, range(40), PoseNoise(white_stddev=white))
    n = told.size
    assert n >= 60
    limit = int(stats.binom.ppf(0.999, n, 0.001))  # a consistent filter exceeds it 0.1 % of runs
    assert int(np.sum(told > CHI2_999)) <= limit, np.sort(told)[-5:]
    assert np.mean(told) < stats.chi2.ppf(0.999, 2 * n) / n  # n mean NEES ~ chi2(2n)
    untold = _nees_values(mission, policy, range(20),
                          PoseNoise(white_stddev=white, told_cov=np.zeros((3, 3))))
    assert np.mean(untold > CHI2_999) > 0.1, np.sort(untold)


def test_bench_pose_options_build_the_pose_noise_told_to_the_filters():
    import argparse
    from activeloc_ros.bench import estimators
    from activeloc_ros.bench.pose_options import add_pose_arguments
    parser = argparse.ArgumentParser()
    add_pose_arguments(parser)
    assert estimators.pose_noise_from_args(parser.parse_args([])) is None
    args = parser.parse_args(['--pose-noise', '0.05,0.05,0.01',
                              '--pose-bias-stddev', '0.1,0.1,0.02', '--pose-told-bias'])
    noise = estimators.pose_noise_from_args(args)
    np.testing.assert_allclose(np.diag(noise.told()), [0.05 ** 2 + 0.1 ** 2] * 2 +
                               [0.01 ** 2 + 0.02 ** 2])
    untold = parser.parse_args(['--pose-noise', '0.05,0.05,0.01', '--pose-told', '0,0,0'])
    assert estimators.pose_noise_from_args(untold).told() is None
    with pytest.raises(SystemExit):
        parser.parse_args(['--pose-noise', '0.05,-1,0'])
    assert estimators.binomial_interval(0, 100)[0] == 0.0
    low, high = estimators.binomial_interval(2, 100)
    assert low < 0.02 < high and stats.binom.cdf(2, 100, high) == pytest.approx(0.025)
