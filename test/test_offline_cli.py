"""Tests of the offline commands: precompute output, per-target solves, bench harness."""

import json

from activeloc_ros import cli
from activeloc_ros.bench import planners as bench_planners
from activeloc_ros.mission.config import load_mission, mission_from_dict, mission_to_dict
from activeloc_ros.mission.model import GridConfig
from activeloc_ros.solver.local_dp import LocalProblem, solve_local
from activeloc_ros.solver.policy_file import load_policy
from activeloc_ros.solver.precompute import precompute
import numpy as np
import pytest


def _small_mission(radii=(None, None), name='small'):
    """Two targets, a 3x6 grid of radius 12 m, a small covariance set."""
    data = mission_to_dict(load_mission('hex10'))
    data['name'] = name
    data['grid'] = {'radius_m': 12.0, 'rings': 3, 'bearings': 6}
    data['covariance_space'] = {'n_lambda': 4, 'n_alpha': 3, 'n_theta': 4,
                                'kappa_lambda': 8.0, 'kappa_alpha': 4.0}
    data['planner']['rho'] = 5e-3
    data['robot']['start'] = [-20.0, 0.0]
    data['targets'] = [
        {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]],
         'true_position': [0.8, -0.5], 'grid': None if radii[0] is None else
         {'radius_m': radii[0]}},
        {'name': 'b', 'prior_mean': [40.0, 10.0], 'prior_cov': [[4.0, 1.0], [1.0, 3.0]],
         'true_position': [39.0, 10.7], 'grid': None if radii[1] is None else
         {'radius_m': radii[1]}},
    ]
    return mission_from_dict(data, f'test:{name}')


def test_precompute_json_is_one_object_with_the_documented_keys(tmp_path, capsys):
    out = tmp_path / 'p.npz'
    mission_file = tmp_path / 'small.yaml'
    mission_file.write_text(_small_mission().canonical_yaml)
    assert cli.main(['precompute', str(mission_file), '-o', str(out), '--json']) == 0
    stdout = capsys.readouterr().out
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert len(lines) == 1
    stats = json.loads(lines[0])
    for key in ('targets', 'value_at_start', 'total_seconds', 'peak_rss_mb'):
        assert key in stats
    for key in ('views', 'covariances', 'states', 'iterations', 'seconds', 'K'):
        assert key in stats['local']
    for key in ('states', 'actions', 'iterations', 'seconds'):
        assert key in stats['global']
    assert stats['local']['views'] == 18
    assert stats['local']['covariances'] == 1 + 4 * 3 * 4
    assert stats['local']['states'] == 18 * 49
    k = max(stats['local']['K'])
    assert stats['global']['states'] == 4 * 2 * 6 * (k + 1)
    policy = load_policy(out, expected=_small_mission())
    assert float(policy.arrays['value_at_start']) == pytest.approx(stats['value_at_start'])


def test_precompute_rejects_a_bad_mission_with_exit_2(tmp_path, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('name: x\ntargets: []\n')
    assert cli.main(['precompute', str(bad), '-o', str(tmp_path / 'p.npz')]) == 2
    err = capsys.readouterr().err
    assert 'bad.yaml' in err and 'targets' in err
    assert not (tmp_path / 'p.npz').exists()


def test_per_target_grids_are_solved_separately_and_match_single_solves():
    mission = _small_mission(radii=(12.0, 9.0), name='two_grids')
    policy = precompute(mission, workers=2)
    a = policy.arrays
    assert a['views'].shape[0] == 2
    assert list(a['target_local']) == [0, 1]
    for g, radius in enumerate((12.0, 9.0)):
        grid = GridConfig(radius_m=radius, rings=3, bearings=6)
        problem = LocalProblem(mission.sensor, grid, mission.cov_space, mission.planner.rho,
                               mission.planner.gamma_local)
        alone = solve_local(problem)
        np.testing.assert_array_equal(a['local_value'][g], alone.value)
        np.testing.assert_array_equal(a['local_policy'][g], alone.policy)
        np.testing.assert_allclose(np.linalg.norm(a['views'][g], axis=1).max(), radius)


def test_shared_grid_gives_one_local_problem():
    policy = precompute(_small_mission())
    assert policy.arrays['views'].shape[0] == 1
    assert list(policy.arrays['target_local']) == [0, 0]


def test_mean_ci_matches_a_hand_computed_t_interval():
    x = [1.0, 2.0, 3.0, 4.0]
    mean, half = bench_planners.mean_ci(x)
    # t_{0.975, 3} = 3.182446305284263; s = sqrt(5/3)
    assert mean == pytest.approx(2.5)
    assert half == pytest.approx(3.182446305284263 * np.sqrt(5.0 / 3.0) / 2.0)


def test_bench_planners_harness_on_a_small_mission(tmp_path, monkeypatch):
    mission = _small_mission()
    path = tmp_path / 'small.yaml'
    path.write_text(mission.canonical_yaml)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    report = bench_planners.run(str(path), seeds=3, noises=['gaussian'],
                                planners=['dp', 'nearest'], progress=False)
    assert [r['planner'] for r in report['results']] == ['dp', 'nearest']
    for res in report['results']:
        assert len(res['runs']) == 3
        h = [r['objective_H'] for r in res['runs']]
        assert res['summary']['objective_H']['mean'] == pytest.approx(np.mean(h))
        assert res['summary']['decision_p99_ms'] > 0.0
        for run in res['runs']:
            assert run['max_error_m'] <= run['sum_rmse_m'] + 1e-12
    again = bench_planners.run(str(path), seeds=3, noises=['gaussian'], planners=['dp'],
                               progress=False)
    deterministic = ('objective_H', 'sum_rmse_m', 'distance_m', 'measurements', 'failed')
    for first, second in zip(report['results'][0]['runs'], again['results'][0]['runs']):
        assert {k: first[k] for k in deterministic} == {k: second[k] for k in deterministic}
    table = bench_planners.markdown(report)
    assert table.count('\n') == 3 and '| gaussian | dp |' in table
