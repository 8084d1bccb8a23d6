"""
bench planners at equal compute (--budgets), its JSON lines and bench replay.

A run with arvi at two wall-clock budgets beside dp and greedy on a small mission: the
report has one arvi row per budget with its decision times and expansions per second, and
the equal-compute table; every mission is one JSON line with what a replay needs; bench
replay repeats every line bit for bit (arvi by its recorded expansions) and says so when a
line was tampered with.
"""

import json

from activeloc_ros import cli
from activeloc_ros.bench import planners as bench_planners
import pytest
from test_planners_arvi import tiny

KEYS = {'planner', 'kind', 'options', 'seed', 'noise', 'estimator', 'truths',
        'truth_positions', 'layout', 'mission', 'mission_name', 'mission_sha256',
        'mission_yaml', 'git_revision', 'versions', 'decision_seconds', 'expansions',
        'outcome', 'outcome_sha256'}


@pytest.fixture
def run(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
    path = tmp_path / 'tiny.yaml'
    path.write_text(tiny().canonical_yaml)
    out = tmp_path / 'out'
    assert cli.main(['bench', 'planners', str(path), '--seeds', '2', '--noise', 'gaussian',
                     '--planners', 'dp,arvi,greedy', '--budgets', '0.005,0.02',
                     '-o', str(out)]) == 0
    return out


def test_arvi_runs_once_per_budget_beside_dp(run, capsys):
    report = json.loads((run / 'planners.json').read_text())
    assert report['budgets'] == [0.005, 0.02]
    rows = {r['planner']: r for r in report['results']}
    assert list(rows) == ['dp', 'arvi@0.005s', 'arvi@0.02s', 'greedy']
    assert rows['arvi@0.02s']['options'] == {'budget_s': 0.02}
    for label in ('arvi@0.005s', 'arvi@0.02s'):
        s = rows[label]['summary']
        assert s['expansions_per_s'] > 0.0
        assert 0.0 < s['decision_median_ms'] <= s['decision_p99_ms']
        assert len(rows[label]['runs']) == 2
    assert 'expansions_per_s' not in rows['dp']['summary']
    md = (run / 'planners.md').read_text()
    assert 'Equal compute' in md and '| gaussian | arvi@0.02s |' in md
    assert 'decision p99 ms | expansions / s |' in md


def test_every_mission_is_one_json_line_and_replays_bit_for_bit(run, capsys):
    lines = [json.loads(ln) for ln in (run / 'planners.jsonl').read_text().splitlines()]
    assert len(lines) == 2 * 4
    for line in lines:
        assert set(line) == KEYS
        assert line['outcome_sha256'] == bench_planners.digest(line['outcome'])
        assert {'python', 'numpy', 'scipy', 'activeloc_ros'} <= set(line['versions'])
        assert len(line['decision_seconds']) == line['outcome']['steps'] + 1
    arvi = [ln for ln in lines if ln['kind'] == 'arvi']
    assert all(len(ln['expansions']) == len(ln['decision_seconds']) for ln in arvi)
    assert all(sum(ln['expansions']) > 0 for ln in arvi)
    assert cli.main(['bench', 'replay', str(run / 'planners.jsonl')]) == 0
    assert capsys.readouterr().out.count('identical') == len(lines) + 1

    # a line whose recorded outcome is not what its inputs give is reported
    lines[1]['truth_positions'][0][0] += 0.5
    tampered = run / 'tampered.jsonl'
    tampered.write_text(''.join(json.dumps(ln) + '\n' for ln in lines[:2]))
    assert cli.main(['bench', 'replay', str(tampered)]) == 1
    out = capsys.readouterr().out
    assert 'DIFFERS' in out and '1 outcome(s) differ' in out


@pytest.mark.parametrize('argv, message', [
    (['--budgets', '0.1'], 'are for arvi'),
    (['--planners', 'arvi', '--budgets', '0,0.1'], 'must be seconds > 0'),
    (['--planners', 'arvi', '--budgets', 'fast'], 'not numbers'),
    (['--planners', 'astar'], "unknown planner(s) ['astar']"),
])
def test_bad_budgets_and_planners_are_refused(argv, message, capsys):
    assert cli.main(['bench', 'planners', 'paper_single', '--seeds', '1', *argv]) == 2
    assert message in capsys.readouterr().err
