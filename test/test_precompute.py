"""
precompute: what it reports while it runs, the stats it returns, and its arrays' types.

The values themselves are checked against brute force in ``test_global_dp`` and
``test_local_dp``; here the bookkeeping around them is checked against the mission.
"""

import time

from activeloc_ros.mission.config import mission_from_dict
from activeloc_ros.solver.precompute import precompute
from activeloc_ros.solver.trajectories import follow_policy, pad_trajectories
import numpy as np
import pytest


def three_targets():
    return mission_from_dict({
        'name': 'pre3',
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 4},
        'covariance_space': {'n_lambda': 4, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 6.0, 'kappa_alpha': 3.0},
        'planner': {'rho': 0.02, 'gamma_local': 0.9, 'gamma_global': 0.99},
        'robot': {'start': [-40.0, 0.0]},
        'targets': [
            {'name': n, 'prior_mean': [60.0 * k, 0.0],
             'prior_cov': [[100.0 / 10 ** k, 0.0], [0.0, 100.0 / 10 ** k]]}
            for k, n in enumerate('abc')
        ],
    }, 'pre3')


@pytest.fixture  # per test: mutation testing credits a function to the tests that call it
def solved():
    calls = []
    t0 = time.perf_counter()
    policy = precompute(three_targets(), progress=lambda stage, frac: calls.append((stage,
                                                                                    frac)))
    return policy, calls, time.perf_counter() - t0


def test_progress_reports_each_stage_from_0_to_1(solved):
    _, calls, _ = solved
    assert calls[:2] == [('local', 0.0), ('local', 1.0)]
    assert calls[2] == ('global', 0.0)
    fractions = [f for stage, f in calls[3:]]
    assert all(stage == 'global' for stage, _ in calls[3:])
    assert len(fractions) == 3 + 1  # one report per level of the global DP (m + 1 levels)
    assert fractions == sorted(fractions)
    assert 0.0 < fractions[0] and fractions[-1] == pytest.approx(1.0)


def test_stats_describe_the_solve(solved):
    policy, _, wall = solved
    stats = policy.stats
    assert stats['targets'] == 3
    assert stats['global']['actions'] == 3 + 1  # null, and one per target
    n_e = policy.arrays['entry_views'].size
    horizon = policy.arrays['trajectory_view'].shape[-1] - 1
    assert stats['global']['states'] == (1 << 3) * 3 * n_e * (horizon + 1)
    assert stats['local']['K'] == [int(policy.arrays['trajectory_steps'][i].max())
                                   for i in range(3)]
    for seconds in (stats['local']['seconds'], stats['global']['seconds']):
        assert 0.0 <= seconds <= stats['total_seconds']
    assert stats['local']['seconds'] + stats['global']['seconds'] <= stats['total_seconds']
    assert stats['total_seconds'] <= wall


def test_index_arrays_are_integers_and_centres_floats(solved):
    policy, _, _ = solved
    a = policy.arrays
    for name in ('start_target', 'start_entry', 'trajectory_view', 'trajectory_cov',
                 'trajectory_steps', 'entry_views', 'target_local', 'entry_cov'):
        assert a[name].dtype == np.int64, name
    assert a['target_centers'].dtype == np.float64
    np.testing.assert_array_equal(a['target_centers'], [[0.0, 0.0], [60.0, 0.0],
                                                        [120.0, 0.0]])


def test_shorter_trajectories_repeat_their_fixed_point(solved):
    policy, _, _ = solved
    a = policy.arrays
    steps = a['trajectory_steps']
    assert steps.max(axis=1).min() < steps.max(), 'every target has the same horizon'
    for i in range(3):
        for j in range(a['entry_views'].size):
            k = int(steps[i, j])
            for name in ('trajectory_view', 'trajectory_cov'):
                tail = a[name][i, j, k:]
                assert np.all(tail == tail[0]), (name, i, j)


def test_trajectories_pad_with_their_fixed_point():
    runs = [[(3, 7), (1, 4), (1, 2)], [(0, 5)]]
    padded = pad_trajectories(runs, 4, [2, 0])
    assert padded.view.dtype == padded.cov.dtype == padded.steps.dtype == np.int64
    np.testing.assert_array_equal(padded.view, [[3, 1, 1, 1, 1], [0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(padded.cov, [[7, 4, 2, 2, 2], [5, 5, 5, 5, 5]])
    np.testing.assert_array_equal(padded.steps, [2, 0])


def test_follow_policy_stops_at_the_first_repeated_state():
    # view 0 -> 1 -> 2 (stays); covariance 0 -> 1 -> 2 (stays)
    policy = np.array([[1, 1, 1], [2, 2, 2], [2, 2, 2]])
    next_cov = np.array([[1, 1, 1], [2, 2, 2], [2, 2, 2]])
    assert follow_policy(policy, next_cov, 0, 0) == [(0, 0), (1, 1), (2, 2)]
    assert follow_policy(policy, next_cov, 2, 2) == [(2, 2)]
