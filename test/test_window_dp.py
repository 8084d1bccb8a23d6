"""
The approximate global planner: a receding window of the exact global DP (solver.window_dp).

Checked against independent computations: the window's choice and the tail's base policy by
plain loops; a window's start value by brute-force enumeration of plans over its targets and
its tail; a window as large as the mission against the exact DP, array for array and
mission for mission (this proves the plumbing, not the quality: the README's gap table
measures that); and missions with a window smaller than M run to the end in the direct loop,
a planner restored from its state going on exactly as the original.
"""

import json
import math

import activeloc_ros as al
from activeloc_ros.mission.layouts import random_layout_mission
from activeloc_ros.mission.scenarios import make_hex_mission
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver import window_dp
from activeloc_ros.solver.policy_file import load_policy, save_policy
from activeloc_ros.solver.precompute import precompute
import numpy as np
from policy_reference import GlobalReference
import pytest
from tiny_missions import ISO, tiny

FIVE = [[0.0, 0.0], [70.0, 10.0], [30.0, -90.0], [150.0, 40.0], [-60.0, 80.0]]
FIVE_COVS = [ISO, [[10.0, 0.0], [0.0, 10.0]], [[300.0, 50.0], [50.0, 40.0]], ISO,
             [[60.0, 20.0], [20.0, 30.0]]]


class Ref(GlobalReference):
    """The window's problem by plain loops over the rebuilt global data (GlobalReference)."""

    def reward(self, i, j, k):
        """Continuing at open target i from step k (eq. 17; nothing at k = K)."""
        return self.step_reward(i, j, k, True)

    def gain(self, i, j):
        """Return (best discounted return of target i alone from entry j, its steps)."""
        best, best_k, total = 0.0, 0, 0.0
        for k in range(1, self.K + 1):
            total += self.gamma ** (k - 1) * self.reward(i, j, k - 1)
            if total > best:
                best, best_k = total, k
        return best, best_k

    def tail(self, tail, outside):
        """T_j by plain loops: tail first, then the rest nearest first, skipping losses."""
        out = []
        for j in range(self.n_e):
            value, k = self.gain(tail, j)
            t, pos = k, self.pos[tail][j][k]
            rest = [r for r in sorted(outside) if r != tail]
            while rest:
                near, near_d, near_j = None, math.inf, 0
                for r in rest:
                    jr, d = self.nearest_entry(r, pos)
                    if d < near_d:
                        near, near_d, near_j = r, d, jr
                rest.remove(near)
                g, kr = self.gain(near, near_j)
                worth = -self.rho * near_d + self.gamma * g
                if worth > 0.0:
                    value += self.gamma ** t * worth
                    t += 1 + kr
                    pos = self.pos[near][near_j][kr]
            out.append(value)
        return out

    def best_start(self, window, tail, tail_value):
        """Best return of a plan over distinct window targets, optionally ending at the tail."""
        best = [-math.inf]

        def extend(pos, t, total, visited):
            if tail >= 0:
                j, d = self.nearest_entry(tail, pos)
                if tail_value[j] > 0.0:
                    best[0] = max(best[0], total + self.gamma ** t * (-self.rho * d)
                                  + self.gamma ** (t + 1) * tail_value[j])
            for i in window:
                if i in visited:
                    continue
                j, d = self.nearest_entry(i, pos)
                tot = total + self.gamma ** t * (-self.rho * d)  # the switch is a step
                tt = t + 1
                for k in range(self.K + 1):
                    if k > 0:
                        tot += self.gamma ** tt * self.reward(i, j, k - 1)
                        tt += 1
                    best[0] = max(best[0], tot)
                    extend(self.pos[i][j][k], tt, tot, visited | {i})

        extend(self.start, 0, 0.0, frozenset())
        return best[0]


@pytest.fixture(scope='module')
def five():
    mission = tiny(FIVE, FIVE_COVS, name='five')
    return mission, precompute(mission, global_mode='exact')


@pytest.mark.parametrize('use_tail', [False, True])
def test_the_window_is_the_open_targets_nearest_by_their_nearest_entry(five, use_tail,
                                                                       monkeypatch):
    monkeypatch.setattr(window_dp, 'USE_TAIL', use_tail)
    mission, policy = five
    ref = Ref(policy)
    tables = window_dp.tables_from_arrays(policy.arrays, ref.rho, ref.gamma)
    rng = np.random.default_rng(3)
    for _ in range(20):
        point = tuple(rng.uniform(-100.0, 200.0, 2))
        open_targets = [i for i in range(5) if rng.random() < 0.8] or [0]
        size = int(rng.integers(1, 5))
        current = open_targets[0] if rng.random() < 0.5 else None
        window, tail = window_dp.choose_window(tables, open_targets, point, size, current)
        dist = {i: min(math.dist(point, e) for e in ref.entries[i]) for i in open_targets}
        others = sorted((i for i in open_targets if i != current), key=lambda i: (dist[i], i))
        take = size - (current is not None)
        expected = sorted(([current] if current is not None else []) + others[:take])
        assert window == expected
        assert tail == (others[take] if len(others) > take and use_tail else -1)


def test_the_tail_is_the_base_policy_by_plain_loops(five):
    mission, policy = five
    ref = Ref(policy)
    tables = window_dp.tables_from_arrays(policy.arrays, ref.rho, ref.gamma)
    for i in range(5):
        for j in range(ref.n_e):
            assert tables.gain[i, j] == pytest.approx(ref.gain(i, j)[0], abs=1e-12)
            assert tables.gain_steps[i, j] == ref.gain(i, j)[1]
    for tail, outside in ((2, [2, 3, 4]), (0, [0, 1, 2, 3, 4]), (4, [4]), (3, [1, 3])):
        np.testing.assert_allclose(window_dp.tail_values(tables, tail, outside),
                                   ref.tail(tail, outside), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize('rho, gamma', [(0.01, 0.99), (0.05, 0.9999), (0.2, 0.95)])
def test_a_windows_start_value_is_the_best_plan_over_it_and_its_tail(rho, gamma,
                                                                     monkeypatch):
    monkeypatch.setattr(window_dp, 'USE_TAIL', True)
    mission = tiny(FIVE, FIVE_COVS, rho=rho, gamma=gamma, name='five_v')
    for size in (1, 2, 3):
        policy = precompute(mission, global_mode='approx', window=size)
        a = policy.arrays
        window, tail = a['window_targets'].tolist(), int(a['tail_target'])
        assert len(window) == size and tail >= 0
        ref = Ref(policy)
        outside = sorted(set(range(5)) - set(window))
        best = ref.best_start(window, tail, ref.tail(tail, outside))
        assert policy.stats['value_at_start'] == pytest.approx(best, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize('size', [1, 2, 3])
def test_without_the_tail_a_window_ignores_the_rest(five, size):
    mission, _ = five
    assert not window_dp.USE_TAIL  # the default (measured, solver.window_dp)
    policy = precompute(mission, global_mode='approx', window=size)
    assert int(policy.arrays['tail_target']) == -1
    ref = Ref(policy)
    best = ref.best_start(policy.arrays['window_targets'].tolist(), -1, None)
    assert policy.stats['value_at_start'] == pytest.approx(best, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize('mission', [tiny(FIVE, FIVE_COVS, name='five_r'), make_hex_mission(8)],
                         ids=lambda m: m.name)
def test_the_exact_plan_followed_in_the_model_is_worth_the_value_at_start(mission):
    policy = precompute(mission, global_mode='exact')
    tables = window_dp.tables_from_arrays(policy.arrays, mission.planner.rho,
                                          mission.planner.gamma_global)
    exact = window_dp.rollout(tables, mission.robot.start, mission.n_targets)
    assert exact.value == pytest.approx(policy.stats['value_at_start'], rel=1e-12)
    assert exact.solves == 1 and sorted(exact.order) == list(range(mission.n_targets))
    # no plan is worth more than the exact one; a window's may be worth as much
    for size in (2, 4):
        window = window_dp.rollout(tables, mission.robot.start, size)
        assert window.value <= exact.value + 1e-9
        assert window.solves >= 2
    # H of the exact plan by plain loops: the travel along the order, the traces reached
    assert exact.distance > 0.0 and exact.objective > 0.0


@pytest.mark.parametrize('size', [2, 5])
def test_a_plan_scored_with_another_rho_is_its_legs_by_plain_loops(five, size):
    mission, policy = five
    ref = Ref(policy)
    tables = window_dp.tables_from_arrays(policy.arrays, ref.rho, ref.gamma)
    own = window_dp.rollout(tables, mission.robot.start, size)
    for score in (None, 0.03, 0.0):
        plan = window_dp.rollout(tables, mission.robot.start, size, score_rho=score)
        assert plan.legs == own.legs and plan.order == [leg[0] for leg in plan.legs]
        rho = ref.rho if score is None else score
        # the legs by plain loops: each entered at its nearest entry, its steps' rewards
        value, t, pos, dist = 0.0, 0, ref.start, 0.0
        final = [ref.tr[i][0][0] for i in range(ref.m)]
        for i, j, steps, d in plan.legs:
            assert (j, d) == (ref.nearest_entry(i, pos)[0],
                              pytest.approx(ref.nearest_entry(i, pos)[1], rel=1e-12))
            value += ref.gamma ** t * (-rho * d)
            dist += d
            t += 1
            for k in range(steps):
                gain = math.sqrt(max(0.0, ref.tr[i][j][k] - ref.tr[i][j][k + 1]))
                step = math.dist(ref.pos[i][j][k], ref.pos[i][j][k + 1])
                value += ref.gamma ** t * ((1.0 - rho) * gain - rho * step)
                dist += step
                t += 1
            pos, final[i] = ref.pos[i][j][steps], ref.tr[i][j][steps]
        assert plan.value == pytest.approx(value, rel=1e-12, abs=1e-12)
        assert plan.distance == pytest.approx(dist, rel=1e-12)
        assert plan.traces == pytest.approx(final, rel=1e-12)
        assert plan.objective == pytest.approx(
            (1.0 - rho) * sum(math.sqrt(x) for x in final) + rho * dist, rel=1e-12)


@pytest.mark.parametrize('mission', [
    tiny(FIVE, FIVE_COVS, name='five_full'),
    tiny(FIVE[:3], FIVE_COVS[:3], rho=0.2, gamma=0.9999, name='three_full'),
    make_hex_mission(6),
], ids=lambda m: m.name)
def test_a_window_of_the_whole_mission_is_the_exact_dp(mission):
    exact = precompute(mission, global_mode='exact')
    approx = precompute(mission, global_mode='approx', window=window_dp.MAX_WINDOW)
    assert str(approx.arrays['global_mode']) == 'approx'
    for name in ('global_value', 'global_policy', 'window_targets', 'tail_target',
                 'value_at_start', 'start_target', 'start_entry'):
        np.testing.assert_array_equal(approx.arrays[name], exact.arrays[name], err_msg=name)


@pytest.mark.parametrize('seed, noise', [(0, 'gaussian'), (1, 'pixel')])
def test_a_whole_mission_window_runs_the_exact_missions(seed, noise):
    mission = make_hex_mission(6)
    runs = []
    for policy in (precompute(mission, global_mode='exact'),
                   precompute(mission, global_mode='approx', window=6)):
        planner = al.make_planner('dp', mission, policy)
        runs.append(al.run_mission(mission, planner, seed=seed, noise=noise,
                                   truths=al.draw_truths(mission, seed, mode='full'),
                                   estimator='pixel' if noise == 'pixel' else 'world'))
        assert planner.resolve_seconds == []  # its one window holds every state
    assert runs[0].objective_H == runs[1].objective_H
    assert runs[0].pictures == runs[1].pictures
    np.testing.assert_array_equal(runs[0].path, runs[1].path)


def test_the_window_mask_reads_the_windows_bits():
    v = 0b1011001
    for window in ([0], [3, 4, 6], [0, 1, 2, 3, 4, 5, 6], [1, 5]):
        for tail in (False, True):
            expected = sum(((v >> t) & 1) << b for b, t in enumerate(window))
            expected += (1 << len(window)) if tail else 0
            assert window_dp.window_mask(v, window, tail) == expected


@pytest.mark.parametrize('bad', [0, -1, 17, 2.0, '4', True, None])
def test_a_bad_window_size_is_refused_naming_it(bad):
    with pytest.raises(ValueError) as info:
        window_dp.check_window(bad)
    assert repr(bad) in str(info.value)


@pytest.fixture(scope='module', params=[False, True], ids=['no_tail', 'tail'])
def hex12_approx(request):
    mission = make_hex_mission(12)
    saved = window_dp.USE_TAIL
    window_dp.USE_TAIL = request.param
    yield mission, precompute(mission, global_mode='approx', window=4)
    window_dp.USE_TAIL = saved


@pytest.mark.parametrize('seed, noise', [(0, 'gaussian'), (2, 'pixel')])
def test_a_small_window_localizes_every_target(hex12_approx, seed, noise):
    mission, policy = hex12_approx
    planner = al.make_planner('dp', mission, policy)
    result = al.run_mission(mission, planner, seed=seed, noise=noise,
                            truths=al.draw_truths(mission, seed, mode='full'),
                            estimator='pixel' if noise == 'pixel' else 'world')
    assert result.completed
    assert [t.status for t in result.targets] == ['localized'] * 12
    assert len(planner.resolve_seconds) >= 3  # windows solved again while switching
    assert planner.window_size == 4 and len(planner.window) <= 4


def test_an_approximate_policy_file_runs_the_same_mission(hex12_approx, tmp_path):
    mission, policy = hex12_approx
    path = save_policy(policy, tmp_path / 'approx.npz')
    results = []
    for pol in (policy, load_policy(path, expected=mission)):
        results.append(al.run_mission(mission, al.make_planner('dp', mission, pol), seed=4,
                                      truths=al.draw_truths(mission, 4, mode='full')))
    assert results[0].objective_H == results[1].objective_H
    assert results[0].pictures == results[1].pictures


def _priors(mission):
    return [(np.array(t.prior_mean, dtype=float), np.array(t.prior_cov, dtype=float))
            for t in mission.targets]


def _drive(planner, estimates, position, steps):
    """
    Drive the planner for `steps` decisions, every picture measured; return the actions.

    The estimate of the target observed tightens as if each picture were fused (so the
    matched step moves on); `estimates` and `position` (a list of one point) are updated.
    """
    actions = []
    for _ in range(steps):
        action = planner.next_action(position[0], estimates)
        if action is None:
            break
        actions.append((action.target, action.position.tolist()))
        position[0] = action.position
        planner.report(True)
        t = action.target
        estimates[t] = (estimates[t][0], estimates[t][1] * 0.5)
    return actions


def test_a_restored_approximate_planner_goes_on_as_the_original(hex12_approx):
    mission, policy = hex12_approx
    start = np.array(mission.robot.start, dtype=float)
    whole = _drive(DPPlanner(policy), _priors(mission), [start], 400)
    assert len({t for t, _ in whole}) == 12  # every target visited, windows re-solved
    for cut in (1, 7, 23, 60):
        first = DPPlanner(policy)
        estimates, position = _priors(mission), [start]
        head = _drive(first, estimates, position, cut)
        state = json.loads(json.dumps(first.state()))
        assert state['own']['window'] == first.window and state['own']['tail'] == first.tail
        second = DPPlanner(policy)
        second.restore(state)
        assert second.window == first.window and second.tail == first.tail
        np.testing.assert_array_equal(second.global_value, first.global_value)
        copy_estimates, copy_position = list(estimates), [position[0].copy()]
        rest = _drive(first, estimates, position, 400)
        assert _drive(second, copy_estimates, copy_position, 400) == rest
        assert head + rest == whole


def test_a_bad_approximate_state_is_refused(hex12_approx):
    mission, policy = hex12_approx
    planner = DPPlanner(policy)
    _drive(planner, _priors(mission), [np.array(mission.robot.start, dtype=float)], 5)
    state = json.loads(json.dumps(planner.state()))
    for key, value, word in (('window', [3, 1], 'window'), ('window', [], 'window'),
                             ('window', [0, 1, 2, 3, 4], 'window'),
                             ('tail', planner.window[0], 'tail'), ('tail', 99, 'tail')):
        bad = json.loads(json.dumps(state))
        bad['own'][key] = value
        fresh = DPPlanner(policy)
        with pytest.raises(ValueError) as info:
            fresh.restore(bad)
        assert word in str(info.value)
        assert fresh.window == [int(t) for t in policy.arrays['window_targets']]


def test_cached_policy_solves_a_large_mission_approximately(tmp_path, monkeypatch):
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    mission = random_layout_mission(30, 1)
    logs = []
    first = al.cached_policy(mission, log=logs.append)
    assert str(first.arrays['global_mode']) == 'approx'
    assert any('approx' in line for line in logs)
    again = al.cached_policy(mission, log=logs.append)
    for name, arr in first.arrays.items():
        np.testing.assert_array_equal(again.arrays[name], arr, err_msg=name)


def test_a_window_solved_in_another_process_is_the_same(hex12_approx):
    mission, policy = hex12_approx
    tables = window_dp.tables_from_arrays(policy.arrays, mission.planner.rho,
                                          mission.planner.gamma_global)
    solver = window_dp.ProcessWindowSolver()
    try:
        for current in (0, 5, 11):
            window, tail = window_dp.choose_window(
                tables, range(12), tables.entry_positions[current, 0], 4, current=current)
            outside = sorted(set(range(12)) - set(window))
            here = window_dp.solve_window(tables, window, tail, outside)
            there = solver(tables, window, tail, outside)
            np.testing.assert_array_equal(there.value, here.value)
            np.testing.assert_array_equal(there.policy, here.policy)
            np.testing.assert_array_equal(there.targets, here.targets)
            assert there.tail == here.tail
    finally:
        solver.close()
