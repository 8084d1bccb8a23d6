"""
Tests of the local DP and its trajectories against a plain-Python value iteration.

The reference rebuilds the problem from the model (README, "How it works") without the
package's numerics: on-axis stereo covariances rotated by hand, the covariance set from its
definition, the KF fusion with numpy.linalg.inv and the projection by numpy.linalg.eigh and
nearest-value loops.
"""

import math

from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.model import CovSpaceConfig, GridConfig, SensorConfig
from activeloc_ros.solver import local_dp
from activeloc_ros.solver.local_dp import LocalProblem, solve_local
from activeloc_ros.solver.trajectories import (
    entry_trajectories, follow_policy, pad_trajectories, TrajectoryCycleError,
)
import numpy as np
import pytest

SMALL_COV = CovSpaceConfig(n_lambda=3, n_alpha=2, n_theta=3, kappa_lambda=6.0,
                           kappa_alpha=3.0)


def _nearest(value, grid):
    """Index of the smallest |value - g|, first index on ties."""
    best, best_d = 0, abs(value - grid[0])
    for k in range(1, len(grid)):
        d = abs(value - grid[k])
        if d < best_d:
            best, best_d = k, d
    return best


class Reference:
    """The local problem rebuilt from the README's model with plain Python and numpy.linalg."""

    def __init__(self, sensor: SensorConfig, grid: GridConfig, cfg: CovSpaceConfig,
                 rho: float, gamma: float):
        self.rho, self.gamma, self.cfg = rho, gamma, cfg
        f = 0.5 * sensor.image_width_px / math.tan(0.5 * sensor.fov_rad)
        b, sigma = sensor.baseline_m, sensor.pixel_sigma_px
        self.views, self.q, self.visible = [], [], []
        for k in range(1, grid.rings + 1):
            r = k * grid.radius_m / grid.rings
            for a in range(grid.bearings):
                phi = 2.0 * math.pi * a / grid.bearings
                self.views.append((r * math.cos(phi), r * math.sin(phi)))
                forward = np.array([-math.cos(phi), -math.sin(phi)])  # facing the centre
                right = np.array([forward[1], -forward[0]])
                var_x = sigma ** 2 * r ** 2 / (2.0 * f ** 2)
                var_z = 2.0 * sigma ** 2 * r ** 4 / (f ** 2 * b ** 2)
                q = var_x * np.outer(right, right) + var_z * np.outer(forward, forward)
                self.q.append(q)
                self.visible.append(f * b / r >= sensor.min_disparity_px)
        self.n_v = len(self.views)
        beta = max(np.trace(q) for q, vis in zip(self.q, self.visible) if vis)
        n_l, n_a, n_t = cfg.n_lambda, cfg.n_alpha, cfg.n_theta
        self.lams = [beta * math.exp(cfg.kappa_lambda * (j - n_l) / n_l)
                     for j in range(1, n_l + 1)]
        self.alps = [math.exp(cfg.kappa_alpha * (j - n_a) / n_a) for j in range(1, n_a + 1)]
        self.ths = [math.pi * (j - 1) / n_t for j in range(1, n_t + 1)]
        self.mats = [np.zeros((2, 2))]
        for lam in self.lams:
            for alp in self.alps:
                for th in self.ths:
                    c, s = math.cos(th), math.sin(th)
                    rot = np.array([[c, -s], [s, c]])
                    self.mats.append(rot @ np.diag([lam, alp * lam]) @ rot.T)
        self.n_c = len(self.mats)
        self.tr = [float(np.trace(m)) for m in self.mats]
        self.dist = [[math.hypot(p[0] - q[0], p[1] - q[1]) for q in self.views]
                     for p in self.views]
        self._next = {}

    def project(self, cov):
        w, v = np.linalg.eigh(0.5 * (cov + cov.T))
        lam1, lam2 = float(w[1]), float(w[0])
        theta = 0.0 if lam1 == lam2 else math.atan2(v[1, 1], v[0, 1]) % math.pi
        li = _nearest(lam1, self.lams + [0.0])
        if li == len(self.lams):
            return 0
        ai = _nearest(lam2 / lam1, self.alps)
        ti = _nearest(theta, self.ths + [math.pi])
        ti = 0 if ti == len(self.ths) else ti
        return 1 + (li * self.cfg.n_alpha + ai) * self.cfg.n_theta + ti

    def next_cov(self, c, a):
        if (c, a) not in self._next:
            if c == 0:
                nxt = 0
            elif not self.visible[a]:
                nxt = c
            else:
                fused = np.linalg.inv(np.linalg.inv(self.mats[c]) + np.linalg.inv(self.q[a]))
                nxt = self.project(fused)
            self._next[c, a] = nxt
        return self._next[c, a]

    def reward(self, p, c, a):
        gain = math.sqrt(max(0.0, self.tr[c] - self.tr[self.next_cov(c, a)]))
        return -self.rho * self.dist[p][a] + (1.0 - self.rho) * gain

    def q_value(self, value, p, c, a):
        return self.reward(p, c, a) + self.gamma * value[a][self.next_cov(c, a)]

    def value_iteration(self, tol=1e-12):
        value = [[0.0] * self.n_c for _ in range(self.n_v)]
        for sweep in range(10000):
            new = [[max(self.q_value(value, p, c, a) for a in range(self.n_v))
                    for c in range(self.n_c)] for p in range(self.n_v)]
            change = max(abs(new[p][c] - value[p][c]) for p in range(self.n_v)
                         for c in range(self.n_c))
            value = new
            if change <= tol:
                return value
        raise AssertionError('reference value iteration did not converge')


def _small_sensor():
    return SensorConfig()  # the paper's: f b = 36.56 px m, so d = 1 px at 36.56 m


CASES = {
    # outer ring at 20 m: every view sees the centre (d = 1.83 px)
    'in_range': (GridConfig(radius_m=20.0, rings=2, bearings=3), 0.05, 0.9),
    # outer ring at 50 m is beyond the sensing limit (d = 0.73 px): only the inner ring sees
    'outer_blind': (GridConfig(radius_m=50.0, rings=2, bearings=3), 0.01, 0.8),
    'no_motion_cost': (GridConfig(radius_m=20.0, rings=2, bearings=3), 0.0, 0.9),
}


@pytest.fixture(scope='module', params=sorted(CASES))
def small(request):
    grid, rho, gamma = CASES[request.param]
    problem = LocalProblem(_small_sensor(), grid, SMALL_COV, rho, gamma)
    ref = Reference(_small_sensor(), grid, SMALL_COV, rho, gamma)
    return request.param, problem, ref, solve_local(problem)


def test_small_problem_tables_match_reference(small):
    name, problem, ref, _ = small
    assert problem.n_views == ref.n_v == 6 and problem.n_cov == ref.n_c == 19
    np.testing.assert_array_equal(problem.view_visible, ref.visible)
    assert problem.covset.beta == pytest.approx(max(
        np.trace(q) for q, v in zip(ref.q, ref.visible) if v), rel=1e-12)
    for a in range(ref.n_v):
        np.testing.assert_allclose(problem.view_cov[a], ref.q[a], rtol=0,
                                   atol=1e-9 * np.abs(ref.q[a]).max())
    for c in range(ref.n_c):
        np.testing.assert_allclose(problem.covset.matrices[c], ref.mats[c], rtol=0,
                                   atol=1e-12 * max(1.0, ref.tr[c]))
        for a in range(ref.n_v):
            assert problem.next_cov[c, a] == ref.next_cov(c, a), (name, c, a)
            for p in range(ref.n_v):
                expected = ref.reward(p, c, a)
                got = problem.cov_reward[c, a] - problem.rho * problem.grid.dist[p, a]
                assert got == pytest.approx(expected, abs=1e-12)
    if name == 'outer_blind':
        assert not all(ref.visible) and any(ref.visible)


def test_small_problem_values_match_value_iteration(small):
    name, problem, ref, sol = small
    value = ref.value_iteration()
    for p in range(ref.n_v):
        for c in range(ref.n_c):
            assert abs(sol.value[p, c] - value[p][c]) <= 1e-8, (name, p, c)
    unique = 0
    for p in range(ref.n_v):
        for c in range(ref.n_c):
            q = sorted((ref.q_value(value, p, c, a), a) for a in range(ref.n_v))
            if q[-1][0] - q[-2][0] > 1e-7:
                unique += 1
                assert sol.policy[p, c] == q[-1][1], (name, p, c, q[-3:])
            else:
                # a tie: the chosen action must still be optimal
                chosen = ref.q_value(value, p, c, int(sol.policy[p, c]))
                assert chosen >= q[-1][0] - 1e-8
    if problem.rho > 0:
        # the comparison is not vacuous (with rho = 0 the ring's symmetry makes most
        # actions tie, and only the optimality of the chosen ones is checked)
        assert unique > ref.n_v * ref.n_c // 2


def test_small_problem_residual_and_signs(small):
    name, problem, ref, sol = small
    assert local_dp.bellman_residual(problem, sol.value) <= 1e-8
    assert np.all(sol.value >= 0.0)
    np.testing.assert_array_equal(sol.value[:, 0], 0.0)
    np.testing.assert_array_equal(problem.next_cov[0], 0)
    if problem.rho > 0:
        np.testing.assert_array_equal(sol.policy[:, 0], np.arange(problem.n_views))
    # a perturbed value function has a large residual (the check can fail)
    bumped = sol.value.copy()
    bumped[0, 5] += 1e-3
    assert local_dp.bellman_residual(problem, bumped) >= 1e-3 * (1 - problem.gamma) - 1e-12


# ---------------------------------------------------------------------------------------------
# the paper's local problem


@pytest.fixture(scope='module')
def paper():
    mission = load_mission('paper_single')
    p = mission.planner
    problem = LocalProblem(mission.sensor, mission.grid, mission.cov_space, p.rho,
                           p.gamma_local)
    ref = Reference(mission.sensor, mission.grid, mission.cov_space, p.rho, p.gamma_local)
    return mission, problem, ref, solve_local(problem)


def test_paper_bellman_residual(paper):
    _, problem, _, sol = paper
    assert sol.value.shape == (100, 1501)
    assert local_dp.bellman_residual(problem, sol.value) <= 1e-8
    assert np.all(sol.value >= 0.0)
    np.testing.assert_array_equal(sol.value[:, 0], 0.0)
    np.testing.assert_array_equal(problem.next_cov[0], 0)
    np.testing.assert_array_equal(sol.policy[:, 0], np.arange(100))
    assert sol.policy.min() >= 0 and sol.policy.max() < 100


def test_paper_independent_residual_on_random_states(paper):
    mission, problem, ref, sol = paper
    rng = np.random.default_rng(2024)
    covs = [0] + sorted(rng.choice(np.arange(1, 1501), size=40, replace=False).tolist())
    value = sol.value
    mismatched = []
    worst = 0.0
    for c in covs:
        nxt = [ref.next_cov(c, a) for a in range(100)]
        mismatched += [(c, a) for a in range(100) if nxt[a] != problem.next_cov[c, a]]
        for p in rng.choice(100, size=10, replace=False):
            best = max(ref.reward(p, c, a) + ref.gamma * value[a, nxt[a]] for a in range(100))
            worst = max(worst, abs(best - value[p, c]))
    assert not mismatched, mismatched[:10]
    assert worst <= 1e-8


def test_paper_solution_beats_simple_policies(paper):
    """V is at least the return of 'stay and observe' from every state (a feasible policy)."""
    _, problem, _, sol = paper
    gamma = problem.gamma
    for c in range(1, 1501, 37):
        for p in (0, 45, 99):
            total, disc, cov = 0.0, 1.0, c
            for _ in range(200):
                nxt = int(problem.next_cov[cov, p])
                total += disc * problem.cov_reward[cov, p]
                disc *= gamma
                cov = nxt
            assert sol.value[p, c] >= total - 1e-9


# ---------------------------------------------------------------------------------------------
# trajectories


def _follow(policy, next_cov, view, cov):
    states = [(view, cov)]
    while True:
        p, c = states[-1]
        a = int(policy[p][c])
        nxt = (a, int(next_cov[c][a]))
        if nxt == (p, c):
            return states
        assert nxt not in states, 'cycle'
        states.append(nxt)


def test_entry_trajectories_steps_and_padding(paper):
    mission, problem, _, sol = paper
    c0 = int(problem.covset.project(mission.targets[0].prior_cov))
    assert c0 == int(problem.covset.project(100.0 * np.eye(2)))
    tr = entry_trajectories(sol.policy, problem.next_cov, problem.grid.entry, c0)
    runs = [_follow(sol.policy, problem.next_cov, int(j), c0) for j in problem.grid.entry]
    steps = [len(r) - 1 for r in runs]
    horizon = max(steps)
    assert tr.steps.tolist() == steps
    assert tr.view.shape == tr.cov.shape == (10, horizon + 1)
    for e, run in enumerate(runs):
        padded = run + [run[-1]] * (horizon + 1 - len(run))
        assert tr.view[e].tolist() == [s[0] for s in padded]
        assert tr.cov[e].tolist() == [s[1] for s in padded]
        # the last state is a fixed point of the policy
        p, c = run[-1]
        assert sol.policy[p, c] == p and problem.next_cov[c, p] == c
        assert tr.view[e, 0] == problem.grid.entry[e] and tr.cov[e, 0] == c0
    assert horizon >= 1


def test_follow_policy_fixed_point_at_start():
    policy = np.array([[0, 1], [0, 0]])  # (V=2, C=2): view 1 moves to view 0
    next_cov = np.array([[0, 0], [1, 1]])  # (C=2, V=2)
    assert follow_policy(policy, next_cov, 0, 0) == [(0, 0)]
    tr = entry_trajectories(policy, next_cov, [0, 1], 0)
    assert tr.steps.tolist() == [0, 1]
    assert tr.view.tolist() == [[0, 0], [1, 0]]
    assert tr.cov.tolist() == [[0, 0], [0, 0]]


@pytest.mark.parametrize('length', [2, 3])
def test_cycle_detected(length):
    # the policy moves around a ring of `length` views; the covariance never changes
    policy = np.array([[(p + 1) % length] for p in range(length)])
    next_cov = np.zeros((1, length), dtype=int)
    with pytest.raises(TrajectoryCycleError, match='cycles'):
        follow_policy(policy, next_cov, 0, 0)
    with pytest.raises(TrajectoryCycleError):
        entry_trajectories(policy, next_cov, [0], 0)


def test_cycle_after_a_transient():
    # view 0 -> 1 -> 2 -> 1 -> ...: the cycle does not contain the start
    policy = np.array([[1], [2], [1]])
    next_cov = np.zeros((1, 3), dtype=int)
    with pytest.raises(TrajectoryCycleError):
        follow_policy(policy, next_cov, 0, 0)
    assert issubclass(TrajectoryCycleError, RuntimeError)


def test_pad_trajectories():
    runs = [[(1, 5), (2, 4)], [(3, 3)], [(0, 9), (1, 8), (2, 7), (2, 6)]]
    tr = pad_trajectories(runs, 3, [1, 0, 3])
    assert tr.view.tolist() == [[1, 2, 2, 2], [3, 3, 3, 3], [0, 1, 2, 2]]
    assert tr.cov.tolist() == [[5, 4, 4, 4], [3, 3, 3, 3], [9, 8, 7, 6]]
    assert tr.steps.tolist() == [1, 0, 3]
