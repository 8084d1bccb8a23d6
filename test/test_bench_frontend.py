"""`activeloc bench frontend`: its scoring against hand cases, and a small run end to end."""

import json

from activeloc_ros import cli
from activeloc_ros.bench import frontend
from activeloc_ros.direct_loop import MissionResult, TargetResult
from activeloc_ros.mission.config import load_mission, mission_to_dict
from activeloc_ros.mission.layouts import close_layout_mission
import numpy as np
import pytest


def _result(estimates, sd=0.1):
    targets = [TargetResult(f't{i}', [0.0, 0.0], list(x), (sd ** 2 * np.eye(2)).tolist(),
                            0.0, 0.0, 0.0, 1, 0, 'localized') for i, x in enumerate(estimates)]
    return MissionResult('dp', 'pixel', 0, targets, 0.0, 0, 0.0, True, '', 0.0)


def test_relabelling_finds_the_object_each_estimate_holds():
    truths = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    sigma = frontend.relabelling(_result([[10.05, 0.0], [0.0, 0.02], [0.0, 9.9]]), truths)
    assert sigma == [1, 0, 2]
    # Target 0 took truth 1's detections, target 1 truth 0's; clutter went to target 2.
    records = [(1, 0, True), (0, 1, True), (2, 2, False), (-1, 2, True), (-1, -1, False),
               (2, -1, False)]
    # Under the final beliefs: truth 0's detection went to target 0 (wrong: target 1 holds
    # truth 0), and the first clutter to target 2 (wrong); the rest right.
    final = [0, 0, 2, -1, 2, 2]
    assert frontend.rescored(records, final, sigma) == {
        'targets': 4, 'clutter': 2, 'wrong': 2, 'tight': 3, 'tight_wrong': 1,
        'final_wrong': 2}
    with pytest.raises(ValueError, match='5 final labels for 6 detections'):
        frontend.rescored(records, final[:5], sigma)


def test_relabelling_leaves_a_truth_to_the_estimate_on_it_when_nees_is_capped():
    # Estimates 0 and 1 are sure (1 mm) and far from truths 1 and 0 alike (NEES capped):
    # the distance decides, estimate 2 keeps the truth it sits on.
    truths = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0]])
    result = _result([[90.0, 30.0], [5.0, 40.0], [200.0, 0.0]], sd=1e-3)
    assert frontend.relabelling(result, truths) == [1, 0, 2]


def test_relabelling_does_not_rename_sure_estimates_to_spare_a_failure():
    # Target 3 failed, sure of a point 3 m from truth 0; target 2 sits on truth 3. Truth 2
    # is left to the failure, not passed round targets 0 and 1 (uncapped, the wrong pairs
    # 3 -> 0, 0 -> 1, 1 -> 2 sum to NEES 3.2e5, less than 3 -> 2's 6.4e5).
    truths = np.array([[0.0, 0.0], [20.0, 0.0], [40.0, 0.0], [60.0, 0.0]])
    result = _result([[0.0, 0.05], [20.0, 0.05], [60.0, 0.02], [0.0, 3.0]], sd=0.05)
    assert frontend.relabelling(result, truths) == [0, 1, 3, 2]


def test_hard_decisions_are_scored_against_the_objects_followed_at_the_time():
    from types import SimpleNamespace
    from activeloc_ros.direct_loop import DetectionCounts
    counts = DetectionCounts()
    # Filters 0 and 1 follow objects 1 and 0 (renamed), target 2 searches. Six detections:
    # object 1's to its follower 0 (right), object 0's to clutter (wrong: filter 1 followed
    # it), clutter to filter 1 (wrong), object 2's to the search (no filter followed it: not
    # a hard decision), clutter to clutter and clutter to the search (neither).
    truth = [1, 0, -1, 2, -1, -1]
    labels = [0, -1, 1, 2, -1, 2]
    report = SimpleNamespace(labels=np.array(labels), fallbacks=0, targets=[])
    counts.add(truth, report, [True, True, False], [1, 0, -1])
    assert counts.tracked == [(True, False), (True, True), (True, True), (False, False),
                              (False, False), (False, False)]
    assert (counts.tracked_hard, counts.tracked_wrong) == (3, 2)
    # By name, object 1's detection to target 0 is wrong too: 3 of the 3 hard decisions.
    assert counts.tight_wrong == 3
    assert counts.tracked_kinds == {'took_clutter': 1, 'took_other_object': 0,
                                    'left_to_clutter': 1, 'left_to_search': 0,
                                    'left_to_named_search': 0}


def test_wrong_hard_decisions_are_split_by_kind():
    from types import SimpleNamespace
    from activeloc_ros.direct_loop import DetectionCounts
    counts = DetectionCounts()
    # Filters 0 and 1 follow objects 1 and 0, target 2 searches; its prior names filter 1's
    # estimate better than target 1's prior does, filter 0's not.
    names = np.zeros((3, 3), dtype=bool)
    names[2, 1] = True
    follows = [1, 0, -1]
    # Object 0's detection to filter 0 (it follows object 1), object 1's to the search.
    counts.add([0, 1], SimpleNamespace(labels=np.array([0, 2]), fallbacks=0, targets=[]),
               [True, True, False], follows, names)
    # Object 0's detection to the search, whose prior names it: a rename under way.
    counts.add([0], SimpleNamespace(labels=np.array([2]), fallbacks=0, targets=[]),
               [True, True, False], follows, names)
    assert counts.tracked == [(True, True), (True, True), (True, True)]
    assert counts.tracked_kinds == {'took_clutter': 0, 'took_other_object': 1,
                                    'left_to_clutter': 0, 'left_to_search': 1,
                                    'left_to_named_search': 1}
    # Without names, a followed object's detection a search took is never the named one's.
    plain = DetectionCounts()
    plain.add([0], SimpleNamespace(labels=np.array([2]), fallbacks=0, targets=[]),
              [True, True, False], follows)
    assert plain.tracked_kinds['left_to_search'] == 1


def test_ambiguous_targets_are_those_the_priors_would_name_otherwise():
    data = mission_to_dict(load_mission('hex10'))
    data['targets'] = data['targets'][:2]
    data['targets'][0].update(prior_mean=[0.0, 0.0], true_position=[9.0, 0.0])
    data['targets'][1].update(prior_mean=[10.0, 0.0], true_position=[1.0, 0.0])
    from activeloc_ros.mission.config import mission_from_dict
    mission = mission_from_dict(data, 'test')
    truths = np.array([t.true_position for t in mission.targets])
    assert frontend.ambiguous_targets(mission, truths) == [True, True]
    assert frontend.ambiguous_targets(mission, truths[::-1]) == [False, False]


def test_close_layouts_keep_a_neighbour_within_two_sigma():
    for seed in range(5):
        mission = close_layout_mission(6, seed)
        means = np.array([t.prior_mean for t in mission.targets])
        d = np.hypot(*(means[:, None] - means[None]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        sigma = np.sqrt(np.array([t.prior_cov for t in mission.targets])[:, 0, 0])
        assert np.all(d.min(axis=1) < 2.0 * sigma) and np.all(d >= 10.0)


def test_the_mission_interval_is_the_bootstrap_of_the_pooled_share():
    # Against a plain loop: resample the missions with replacement, pool their counts.
    rng = np.random.default_rng(3)
    total = rng.integers(50, 200, size=30)
    wrong = rng.binomial(total, rng.uniform(0.0, 0.03, size=30))
    shares = []
    for _ in range(20000):
        k = rng.integers(0, 30, size=30)
        shares.append(wrong[k].sum() / total[k].sum())
    low, high = frontend.mission_interval(wrong, total)
    assert low < wrong.sum() / total.sum() < high
    assert [low, high] == pytest.approx(np.percentile(shares, [2.5, 97.5]), rel=0.03)


def test_the_mission_interval_needs_two_missions_and_detections():
    assert np.isnan(frontend.mission_interval([1], [10])).all()
    assert np.isnan(frontend.mission_interval([0, 0], [0, 0])).all()
    assert frontend.mission_interval([1, 2, 3], [100, 200, 300]) == pytest.approx([0.01, 0.01])


def test_a_small_run_reports_what_it_counted(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    report = frontend.run('hex10', 1, ['close:2'], [1.0], ['jpda'], noise='gaussian',
                          estimator='world', progress=False)
    results = report['layouts'][0]['results']
    assert [r['config'] for r in results] == ['requested', 'all/jpda/1']
    s = results[1]['summary']
    det = s['detections']
    assert det['targets'] > 0 and det['clutter'] > 0
    assert sum(s['calibration_n']) >= det['targets'] - det['lost']
    assert s['detections_set']['targets'] == det['targets']
    assert 'mis_associated' not in results[0]['summary']
    per = s['per_mission']
    assert (sum(per['tracked_wrong']), sum(per['detections'])) == \
        (det['tracked_wrong'], det['targets'] + det['clutter'])
    assert np.isnan(s['mis_decided_tracked_ci95']).all()  # one mission: no spread
    assert f"{det['tracked_wrong']} of {det['targets'] + det['clutter']} detections" in \
        ' '.join(frontend.kind_lines(report))
    table = frontend.markdown(report)
    assert '| all/jpda/1 |' in table and '**random2_seed0**' not in table


def test_a_run_from_a_later_seed_runs_the_layouts_of_those_seeds(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    missions = frontend.layout_missions('close:2', 'hex10', 2, first_seed=3)
    for seed, (mission, _) in zip((3, 4), missions):
        assert mission_to_dict(mission) == mission_to_dict(close_layout_mission(2, seed))
    report = frontend.run('hex10', 1, ['close:2'], [1.0], ['jpda'], noise='gaussian',
                          estimator='world', progress=False, first_seed=3)
    assert {r['seed'] for r in report['layouts'][0]['results'][1]['targets']} == {3}
    assert '(1 seeds from 3,' in frontend.markdown(report)


@pytest.mark.parametrize('args, message', [
    (['--first-seed', '-1'], '--first-seed'),
    (['--layouts', 'random:3'], "unknown layout 'random:3'"),
    (['--clutter', '-1'], 'clutter_rate must be'),
    (['--association', 'nearest'], 'association must be'),
])
def test_bench_frontend_refuses_bad_options(args, message, capsys):
    assert cli.main(['bench', 'frontend', '--seeds', '1', *args]) == 2
    assert message in capsys.readouterr().err


def test_sim_refuses_clutter_for_a_told_sensor(capsys):
    assert cli.main(['sim', '--clutter', '1']) == 2
    assert 'need --detections all' in capsys.readouterr().err


def test_bench_frontend_writes_its_report(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    out = tmp_path / 'out'
    assert cli.main(['bench', 'frontend', '--seeds', '1', '--layouts', 'close:2',
                     '--clutter', '0', '--association', 'gnn', '--noise', 'gaussian',
                     '--estimator', 'world', '--out', str(out)]) == 0
    report = json.loads((out / 'frontend_gaussian_world_1.json').read_text())
    assert [r['config'] for r in report['layouts'][0]['results']] == ['requested',
                                                                      'all/gnn/0']
