"""
The exact global DP's memory estimate, the budget, and exact | approx | auto.

The estimate is checked against what a real solve allocates (tracemalloc's peak: numpy
reports its arrays to it), and its state count against 2^M M E (K + 1) written out here.
"""

import math
import time
import tracemalloc

from activeloc_ros import cli
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.scenarios import make_hex_mission
from activeloc_ros.solver import memory
from activeloc_ros.solver.global_dp import solve_global
from activeloc_ros.solver.memory import (
    budget_bytes, global_dp_bytes, MemoryBudgetError, parse_size,
)
from activeloc_ros.solver.precompute import global_inputs, precompute
import pytest
from tiny_missions import tiny as tiny_mission


def tiny(m=3, name='mem_tiny'):
    return tiny_mission([[60.0 * i, 0.0] for i in range(m)], rho=0.02, start=(-30.0, 0.0),
                        name=name)


# ---------------------------------------------------------------------------------------------
# sizes as text


@pytest.mark.parametrize('text, expected', [
    ('4GB', 4 * 10 ** 9), ('512MB', 512 * 10 ** 6), ('512mb', 512 * 10 ** 6),
    ('1.5GiB', 3 * 2 ** 29), ('2 GiB', 2 * 2 ** 30), ('100', 100), ('100B', 100),
    ('10K', 10 ** 4), ('3kib', 3 * 1024), ('1T', 10 ** 12), ('.5GB', 5 * 10 ** 8),
])
def test_sizes_parse_to_bytes(text, expected):
    assert parse_size(text) == expected


@pytest.mark.parametrize('text', ['4XB', '', 'GB', '-1GB', '0', '0.1', '4 G B', '1e9',
                                  'four GB', 'nan', '4GB!'])
def test_bad_sizes_are_refused_naming_the_text(text):
    with pytest.raises(ValueError) as info:
        parse_size(text)
    assert repr(text) in str(info.value)


@pytest.mark.parametrize('value', [None, 4.0, 4, True, b'4GB'])
def test_a_size_must_be_text(value):
    with pytest.raises(ValueError) as info:
        parse_size(value)
    assert repr(value) in str(info.value)


def test_the_budget_is_half_the_memory_limit_unless_given():
    assert budget_bytes() == memory.limit_bytes() // 2
    assert memory.limit_bytes() <= memory.physical_memory_bytes()
    assert budget_bytes('4GB') == 4 * 10 ** 9
    assert budget_bytes(12345) == 12345
    for bad in (0, -5, True, 1.5, [1]):
        with pytest.raises(ValueError) as info:
            budget_bytes(bad)
        assert repr(bad) in str(info.value)


# ---------------------------------------------------------------------------------------------
# the estimate


def test_the_state_count_and_the_value_and_policy_bytes():
    for m, e, k1 in ((1, 1, 1), (4, 10, 9), (12, 10, 9), (18, 10, 9), (20, 6, 4)):
        est = global_dp_bytes(m, e, k1, workers=2)
        states = 2 ** m * m * e * k1
        assert est.states == states
        assert est.arrays['value'] == 8 * states and est.arrays['policy'] == states
        assert est.peak >= 9 * states


def test_the_issue_sizes():
    # Issue 17: M = 16 is 94 M states; M = 18 about 6 GB, M = 20 about 27 GB (K = 8, E = 10).
    assert global_dp_bytes(16, 10, 9).states == 94_371_840
    assert 4e9 < global_dp_bytes(18, 10, 9, workers=2).peak < 8e9
    assert 17e9 < global_dp_bytes(20, 10, 9, workers=2).peak < 30e9


@pytest.mark.parametrize('args', [(0, 10, 9), (4, 0, 9), (4, 10, 0), (4.0, 10, 9),
                                  (True, 10, 9)])
def test_bad_sizes_of_the_estimate_are_refused(args):
    with pytest.raises(ValueError):
        global_dp_bytes(*args)
    with pytest.raises(ValueError):
        global_dp_bytes(4, 10, 9, workers=0)


@pytest.fixture(scope='module')
def hex_inputs():
    return {m: global_inputs(precompute(make_hex_mission(m), global_mode='exact'))
            for m in (8, 10, 11)}


@pytest.mark.parametrize('m', [8, 10, 11])
@pytest.mark.parametrize('workers', [1, 2])
def test_the_estimate_matches_a_real_solves_peak(hex_inputs, m, workers):
    inputs = hex_inputs[m]
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        solution = solve_global(inputs, workers=workers)
        peak = tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()
    del solution
    est = global_dp_bytes(*inputs.shape, workers=workers).peak
    # within ~20 %, and never more than 10 % below
    assert 0.9 * peak <= est <= 1.2 * peak, (est, peak)


# ---------------------------------------------------------------------------------------------
# exact | approx | auto


def test_exact_over_the_budget_fails_at_once_with_the_estimate_and_the_budget():
    stages = []
    t0 = time.perf_counter()
    with pytest.raises(MemoryBudgetError) as info:
        precompute(make_hex_mission(18), progress=lambda s, f: stages.append(s),
                   global_mode='exact', max_memory='4GB')
    assert time.perf_counter() - t0 < 30.0  # the local DP only: no global state allocated
    assert 'global' not in stages
    message = str(info.value)
    est = global_dp_bytes(18, 10, 9).peak
    assert memory.format_size(4 * 10 ** 9) in message  # the budget, 3.73 GiB
    assert '18 targets' in message and 'approx' in message
    assert f'global DP {memory.format_size(est)}' in message  # the estimate, ~6 GiB


def test_auto_picks_exact_for_the_presets():
    for name in ('hex10', 'paper_single', 'hex10_warehouse'):
        policy = precompute(load_mission(name), global_mode='auto')
        assert policy.stats['global']['mode'] == 'exact', name
        assert str(policy.arrays['global_mode']) == 'exact'


def test_auto_and_exact_give_the_same_policy_when_it_fits():
    mission = tiny()
    a = precompute(mission).arrays
    b = precompute(mission, global_mode='exact').arrays
    for name in a:
        assert (a[name] == b[name]).all(), name


def test_auto_goes_approximate_beyond_the_budget():
    policy = precompute(tiny(4), max_memory='1MB', window=2)
    assert policy.stats['global']['mode'] == 'approx'
    assert policy.stats['memory']['budget_bytes'] == 10 ** 6
    assert not policy.stats['memory']['exact_fits']
    assert policy.arrays['window_targets'].size == 2


def test_thirty_targets_go_approximate_with_the_default_budget():
    from activeloc_ros.mission.layouts import random_layout_mission
    policy = precompute(random_layout_mission(30, 0))
    assert policy.stats['global']['mode'] == 'approx'
    assert policy.stats['memory']['states'] == 2 ** 30 * 30 * 10 * (policy.horizon + 1)


@pytest.mark.parametrize('kwargs, word', [
    ({'global_mode': 'exactly'}, "'exactly'"), ({'global_mode': None}, 'None'),
    ({'max_memory': '4XB'}, "'4XB'"), ({'max_memory': 0}, '0'),
    ({'window': 0}, '0'), ({'window': 2.5}, '2.5'), ({'window': '8'}, "'8'"),
    ({'window': 17}, '17'),
])
def test_bad_options_are_refused_before_any_solve(kwargs, word):
    stages = []
    with pytest.raises(ValueError) as info:
        precompute(tiny(), progress=lambda s, f: stages.append(s), **kwargs)
    assert word in str(info.value)
    assert stages == []


@pytest.mark.parametrize('argv, words', [
    (['--global', 'exact', '--max-memory', '1MB'], ['budget', 'approx']),
    (['--max-memory', '4XB'], ['--max-memory', "'4XB'"]),
    (['--global', 'bogus'], ['--global', "'bogus'"]),
    (['--window', '0'], ['--window', '0']),
    (['--window', 'eight'], ['--window', "'eight'"]),
])
def test_the_cli_refuses_with_exit_2(tmp_path, capsys, argv, words):
    mission_file = tmp_path / 'tiny.yaml'
    mission_file.write_text(tiny().canonical_yaml)
    out = tmp_path / 'p.npz'
    assert cli.main(['precompute', str(mission_file), '-o', str(out)] + argv) == 2
    err = capsys.readouterr().err
    assert err.startswith('error: ')
    for word in words:
        assert word in err, err
    assert not out.exists()


def test_the_cli_writes_an_approximate_policy(tmp_path, capsys):
    import json
    mission_file = tmp_path / 'tiny.yaml'
    mission_file.write_text(tiny(4).canonical_yaml)
    out = tmp_path / 'p.npz'
    assert cli.main(['precompute', str(mission_file), '-o', str(out), '--json',
                     '--global', 'approx', '--window', '2']) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats['global']['mode'] == 'approx' and stats['global']['window'] == 2
    assert math.isfinite(stats['value_at_start'])
    assert stats['memory']['states'] == 2 ** 4 * 4 * 3 * (max(stats['local']['K']) + 1)


def test_a_ulimit_lowers_the_default_budget():
    import resource
    import subprocess
    import sys
    limit = 6 * 2 ** 30
    code = 'from activeloc_ros.solver.memory import budget_bytes; print(budget_bytes())'
    out = subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=60,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)))
    assert int(out.stdout) == min(limit, memory.limit_bytes()) // 2
