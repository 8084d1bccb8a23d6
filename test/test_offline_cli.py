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
        assert res['summary']['localize_p99_ms'] > 0.0
        for run in res['runs']:
            assert run['misses_per_target'] >= 0.0 and len(run['failures']) == run['failed']
        for run in res['runs']:
            assert run['max_error_m'] <= run['sum_rmse_m'] + 1e-12
    again = bench_planners.run(str(path), seeds=3, noises=['gaussian'], planners=['dp'],
                               progress=False)
    deterministic = ('objective_H', 'sum_rmse_m', 'distance_m', 'measurements', 'failed')
    for first, second in zip(report['results'][0]['runs'], again['results'][0]['runs']):
        assert {k: first[k] for k in deterministic} == {k: second[k] for k in deterministic}
    table = bench_planners.markdown(report)
    assert table.count('\n') == 3 and '| gaussian | dp |' in table


@pytest.mark.parametrize('command', [['bench', 'planners'], ['bench', 'estimators']])
@pytest.mark.parametrize('flag, value, message', [
    ('--truths', 'bogus', "argument --truths: unknown truth mode 'bogus'"),
    ('--truths', 'offset:-1', "argument --truths: truth mode 'offset:-1': K must be"),
    ('--layout', 'random:0', "argument --layout: layout 'random:0': M must be"),
])
def test_bench_rejects_a_bad_truth_mode_or_layout(command, flag, value, message, capsys):
    if flag == '--layout' and command[1] == 'estimators':
        message = 'unrecognized arguments: --layout'
    with pytest.raises(SystemExit) as exc:
        cli.build_parser().parse_args(command + [flag, value])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_truths_and_layout_default_to_full_and_preset():
    parser = cli.build_parser()
    args = parser.parse_args(['bench', 'planners'])
    assert (args.truths, args.layout) == ('full', 'preset')
    assert parser.parse_args(['bench', 'estimators']).truths == 'full'
    args = parser.parse_args(['bench', 'planners', '--truths', 'offset:2.0', '--layout',
                              'random:6'])
    assert (args.truths, args.layout) == ('offset:2', 'random:6')


def test_bench_planners_on_random_layouts_says_what_it_measured(tmp_path, monkeypatch, capsys):
    path = tmp_path / 'small.yaml'
    path.write_text(_small_mission().canonical_yaml)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    out = tmp_path / 'out'
    assert cli.main(['bench', 'planners', str(path), '--seeds', '2', '--noise', 'gaussian',
                     '--planners', 'dp,nearest', '--truths', 'offset:1', '--layout',
                     'random:2', '-o', str(out)]) == 0
    report = json.loads((out / 'planners.json').read_text())
    assert (report['truths'], report['layout'], report['mission']) == ('offset:1', 'random:2',
                                                                       'small')
    assert [x['mission'] for x in report['layouts']] == ['random2_seed0', 'random2_seed1']
    assert [(r['planner'], len(r['runs'])) for r in report['results']] == [('dp', 2),
                                                                           ('nearest', 2)]
    header = 'small, layout random:2, 2 seeds, truths offset:1, rho = 0.005'
    assert (out / 'planners.md').read_text().startswith(header + '\n\n| noise | planner |')
    assert capsys.readouterr().out.startswith(header + '\n')
    # One policy per layout, solved once and cached.
    assert len(list((tmp_path / 'cache' / 'activeloc_ros').glob('random2_seed*.npz'))) == 2


def test_bench_planners_truth_modes_change_the_truths_not_the_mission(tmp_path, monkeypatch):
    path = tmp_path / 'small.yaml'
    mission = _small_mission()
    path.write_text(mission.canonical_yaml)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    runs = {mode: bench_planners.run(str(path), seeds=1, noises=['gaussian'],
                                     planners=['nearest'], progress=False, truths=mode)
            for mode in ('truncated', 'offset:3')}
    assert {r['truths'] for r in runs.values()} == {'truncated', 'offset:3'}
    assert {r['mission_sha256'] for r in runs.values()} == {mission.sha256}
    assert 'layouts' not in runs['truncated'] and runs['truncated']['layout'] == 'preset'
    errors = {mode: r['results'][0]['runs'][0]['sum_rmse_m'] for mode, r in runs.items()}
    assert errors['truncated'] != errors['offset:3']


def test_bench_estimators_report_names_its_truth_mode(tmp_path, monkeypatch):
    from activeloc_ros.bench import estimators as bench_estimators
    path = tmp_path / 'small.yaml'
    path.write_text(_small_mission().canonical_yaml)
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    report = bench_estimators.run(str(path), seeds=2, noise='gaussian', estimators=['world'],
                                  progress=False, truths='offset:0')
    assert report['truths'] == 'offset:0'
    assert report['results'][0]['summary']['targets'] == 4
    with pytest.raises(ValueError, match="'offset:x'"):
        bench_estimators.run(str(path), seeds=1, truths='offset:x', progress=False)


def test_bench_solver_rows_say_which_global_mode_ran():
    from activeloc_ros.bench import solver as bench_solver
    exact = bench_solver._measure(3, 'hex')
    assert exact['mode'] == 'exact' and exact['global_states'] == exact['exact_states']
    approx = bench_solver._measure(4, 'random', max_memory=10 ** 6, window=2)
    assert approx['mode'] == 'approx' and approx['window'] == 2
    assert approx['global_states'] == 2 ** 2 * 2 * 10 * (approx['K'] + 1)
    assert approx['exact_states'] == 2 ** 4 * 4 * 10 * (approx['K'] + 1)
    assert '| approx W=2 |' in bench_solver.format_row(dict(approx, median_total_seconds=1.0))
    with pytest.raises(ValueError, match="'grid'"):
        bench_solver.bench_mission(3, 'grid')


def test_bench_solver_takes_up_to_the_target_limit(capsys):
    assert cli._parse_range('2-4,100,200') == [2, 3, 4, 100, 200]
    with pytest.raises(cli.MissionError, match='1..200'):
        cli._parse_range('201')
