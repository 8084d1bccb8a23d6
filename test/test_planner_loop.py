"""
Closed-loop tests: the DP planner in the direct mission loop (no ROS).

Consistency is checked against the chi-square(2) 99.9 % bound -2 ln(0.001); the objective
H, the distance and the path are recomputed here from the result; missed measurements are
provoked with a target whose truth lies far outside its view grid.
"""

import math

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission, mission_from_dict
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver.precompute import precompute
import numpy as np
import pytest

CHI2_999 = -2.0 * math.log(1e-3)  # chi-square, 2 dof: P(d^2 > x) = exp(-x / 2)


def tiny_mission(truth_b=(62.0, 2.0), max_misses=5, name='loop2'):
    return mission_from_dict({
        'name': name,
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 3},
        'covariance_space': {'n_lambda': 3, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 6.0, 'kappa_alpha': 3.0},
        'planner': {'rho': 0.02, 'gamma_local': 0.9, 'gamma_global': 0.99,
                    'max_misses': max_misses},
        'robot': {'start': [-30.0, 0.0]},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]],
             'true_position': [3.0, -4.0]},
            {'name': 'b', 'prior_mean': [60.0, 0.0], 'prior_cov': [[50.0, 5.0], [5.0, 20.0]],
             'true_position': list(truth_b)},
        ],
    }, name)


@pytest.fixture(scope='module')
def paper():
    mission = load_mission('paper_single')
    return mission, precompute(mission)


@pytest.fixture(scope='module')
def tiny():
    mission = tiny_mission()
    return mission, precompute(mission)


class Recorder:
    """on_step callback: records (target, position, heading, measured) of every action."""

    def __init__(self, planner):
        self.planner = planner
        self.steps = []
        self._counts = {}

    def __call__(self, step):
        action = self.planner.last
        log = self.planner.targets[action.target]
        before = self._counts.get(action.target, 0)
        self._counts[action.target] = log.measurements
        self.steps.append((action.target, np.array(action.position), action.heading,
                           log.measurements > before))


def _run(mission, policy, seed, truths=None, noise='gaussian'):
    planner = DPPlanner(policy)
    rec = Recorder(planner)
    result = run_mission(mission, planner, seed=seed, truths=truths, noise=noise,
                         on_step=rec)
    return result, planner, rec


def _check_result_arithmetic(mission, result):
    """Recompute distance, H and NEES from the result's own path and estimates."""
    path = result.path
    assert len(path) == result.steps + 1
    np.testing.assert_allclose(path[0], mission.robot.start)
    distance = 0.0
    for a, b in zip(path[:-1], path[1:]):
        distance += math.hypot(b[0] - a[0], b[1] - a[1])
    assert result.distance_m == pytest.approx(distance, rel=1e-12, abs=1e-9)
    rho = mission.planner.rho
    total = 0.0
    for t in result.targets:
        P = np.array(t.covariance)
        total += math.sqrt(P[0, 0] + P[1, 1])
        err = np.array(t.final_estimate) - np.array(t.true_position)
        assert t.nees == pytest.approx(float(err @ np.linalg.inv(P) @ err), rel=1e-9)
        assert t.error_m == pytest.approx(math.hypot(*err), rel=1e-12)
        assert t.trace == pytest.approx(P[0, 0] + P[1, 1], rel=1e-12)
    h = (1.0 - rho) * total + rho * distance
    assert result.objective_H == pytest.approx(h, rel=1e-12)


def _no_blind_retry(mission, rec, truths):
    """After a miss on an invisible target, the next try is not from the same pose."""
    stereo = StereoModel(mission.sensor)
    last = {}
    for target, pos, heading, measured in rec.steps:
        prev = last.get(target)
        if prev is not None and not prev[2]:
            blind = not stereo.visible(truths[target], prev[0], prev[1])
            same = np.allclose(pos, prev[0], atol=1e-9) and abs(heading - prev[1]) < 1e-12
            assert not (blind and same), f'target {target} retried from the same pose {pos}'
        last[target] = (pos, heading, measured)


# ---------------------------------------------------------------------------------------------
# completion and consistency


@pytest.mark.parametrize('seed', range(5))
def test_paper_single_consistent(paper, seed):
    mission, policy = paper
    truths = draw_truths(mission, seed)
    result, planner, rec = _run(mission, policy, seed, truths=truths)
    assert result.completed and planner.done
    assert result.steps >= 1
    (t,) = result.targets
    assert t.status == 'localized' and t.measurements >= 1
    err = np.array(t.final_estimate) - truths[0]
    P = np.array(t.covariance)
    assert float(err @ np.linalg.solve(P, err)) <= CHI2_999, (seed, t.nees)
    # the filter did localize: the final trace is far below the prior's 200 m^2
    assert np.trace(P) < 1.0
    _check_result_arithmetic(mission, result)
    _no_blind_retry(mission, rec, truths)


@pytest.mark.parametrize('seed', range(6))
def test_two_targets_consistent(tiny, seed):
    mission, policy = tiny
    truths = draw_truths(mission, seed)
    result, planner, rec = _run(mission, policy, seed, truths=truths)
    assert result.completed
    localized = 0
    for i, t in enumerate(result.targets):
        if t.status != 'localized':
            continue
        localized += 1
        err = np.array(t.final_estimate) - truths[i]
        P = np.array(t.covariance)
        assert float(err @ np.linalg.solve(P, err)) <= CHI2_999, (seed, i, t.nees)
        assert np.trace(P) < np.trace(mission.targets[i].prior_cov)
    assert localized >= 1
    _check_result_arithmetic(mission, result)
    _no_blind_retry(mission, rec, truths)


@pytest.mark.parametrize('seed', range(3))
def test_pixel_mode_completes(paper, seed):
    mission, policy = paper
    result, _, rec = _run(mission, policy, seed, noise='pixel')
    assert result.completed and result.noise == 'pixel'
    _check_result_arithmetic(mission, result)


def test_deterministic_for_a_fixed_seed(tiny):
    mission, policy = tiny
    a, _, _ = _run(mission, policy, seed=11)
    b, _, _ = _run(mission, policy, seed=11)
    c, _, _ = _run(mission, policy, seed=12)
    assert a.path == b.path
    assert a.steps == b.steps and a.objective_H == b.objective_H
    for ta, tb in zip(a.targets, b.targets):
        assert ta.final_estimate == tb.final_estimate
        assert ta.covariance == tb.covariance
        assert (ta.status, ta.measurements, ta.misses) == (tb.status, tb.measurements,
                                                           tb.misses)
    assert any(ta.final_estimate != tc.final_estimate for ta, tc in zip(a.targets, c.targets))


# ---------------------------------------------------------------------------------------------
# missed measurements


@pytest.mark.parametrize('max_misses', [1, 3, 5])
def test_unreachable_target_fails_and_mission_ends(max_misses):
    # b's truth is 540 m from its prior mean: no view of its 20 m grid can see it
    mission = tiny_mission(truth_b=(600.0, 0.0), max_misses=max_misses, name='far')
    policy = precompute(mission)
    truths = np.array([[3.0, -4.0], [600.0, 0.0]])
    result, planner, rec = _run(mission, policy, seed=0)
    assert result.completed, result.done_reason
    a, b = result.targets
    assert b.status == 'failed'
    assert b.measurements == 0
    assert 1 <= b.misses <= max_misses
    # given up when searched out, or at the safety bound
    assert b.reason.startswith('searched out') or (
        b.reason == f'{max_misses} misses in a row' and b.misses == max_misses), b.reason
    tries = [s for s in rec.steps if s[0] == 1]
    assert len(tries) == b.misses and not any(s[3] for s in tries)
    stereo = StereoModel(mission.sensor)
    assert not any(stereo.visible(truths[1], s[1], s[2]) for s in tries)
    # the misses were measurements: b's belief left the prior mean's neighbourhood
    assert np.linalg.norm(np.subtract(b.final_estimate, mission.targets[1].prior_mean)) > 1.0
    # the other target is still localized, and the books balance
    assert a.status == 'localized' and a.measurements >= 1
    assert result.steps == len(rec.steps) == a.measurements + a.misses + b.misses
    _check_result_arithmetic(mission, result)
    _no_blind_retry(mission, rec, truths)


def test_unreachable_first_target_does_not_stop_the_mission():
    mission = mission_from_dict({
        'name': 'farfirst',
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 3},
        'covariance_space': {'n_lambda': 3, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 6.0, 'kappa_alpha': 3.0},
        'planner': {'rho': 0.02, 'gamma_local': 0.9, 'gamma_global': 0.99, 'max_misses': 2},
        'robot': {'start': [-30.0, 0.0]},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]],
             'true_position': [0.0, 700.0]},
            {'name': 'b', 'prior_mean': [60.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]],
             'true_position': [63.0, 1.0]},
        ],
    }, 'farfirst')
    policy = precompute(mission)
    assert int(policy.arrays['start_target']) == 0  # the unreachable target is visited first
    result, _, rec = _run(mission, policy, seed=1)
    assert result.completed
    assert [t.status for t in result.targets] == ['failed', 'localized']
    assert rec.steps[0][0] == 0 and rec.steps[-1][0] == 1


@pytest.mark.parametrize('seed', range(10))
def test_no_retry_from_the_same_pose_after_a_miss(tiny, seed):
    """The design: a missed measurement must not be retried from the same place."""
    mission, policy = tiny
    truths = draw_truths(mission, 100 + seed, max_sigma=2.5)
    result, _, rec = _run(mission, policy, seed, truths=truths)
    assert result.completed
    _no_blind_retry(mission, rec, truths)


def test_planned_path_lists_the_remaining_views_of_the_trajectory(tiny):
    mission, policy = tiny
    planner = DPPlanner(policy)
    estimates = [(np.array(t.prior_mean, dtype=float) + [1.5, -2.0], np.array(t.prior_cov))
                 for t in mission.targets]
    assert planner.planned_path(estimates) == []
    planner.next_action(np.array(mission.robot.start), estimates)
    i, j = planner.current
    views = policy.arrays['views'][policy.arrays['target_local'][i]]
    trajectory = policy.arrays['trajectory_view'][i, j]
    for step in range(len(trajectory)):
        planner.step = step
        expected = []
        for k in range(step, len(trajectory)):
            if k == step or trajectory[k] != trajectory[k - 1]:
                expected.append(estimates[i][0] + views[trajectory[k]])
        path = planner.planned_path(estimates)
        assert len(path) == len(expected)
        np.testing.assert_allclose(np.array(path), np.array(expected), atol=1e-12)
