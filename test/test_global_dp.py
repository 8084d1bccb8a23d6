"""
Tests of the global DP against brute-force enumeration of plans on tiny missions.

A plan visits a sequence of targets; at each it enters at the entry nearest the current
position (eq. 15), follows that target's local trajectory for k = 0..K steps, then switches
to the next target or stops. Its discounted return is summed with plain loops from the
trajectories (rewards of eqs. 17/18, a switch counts as one step). The DP may also revisit
closed targets; plans with revisits are enumerated too, up to a finite depth, so both the
distinct-target optimum (a lower bound) and the optimum with revisits are compared.
"""

import dataclasses
import math

from activeloc_ros.mission.config import load_mission, mission_from_dict, seal_mission
from activeloc_ros.mission.model import CovSpaceConfig, GridConfig, TargetConfig
from activeloc_ros.mission.scenarios import make_hex_mission
from activeloc_ros.solver import global_dp
from activeloc_ros.solver.precompute import global_inputs, precompute
import numpy as np
from policy_reference import GlobalReference
import pytest

TINY_GRID = {'radius_m': 20.0, 'rings': 2, 'bearings': 3}
TINY_COV = {'n_lambda': 3, 'n_alpha': 2, 'n_theta': 3, 'kappa_lambda': 6.0,
            'kappa_alpha': 3.0}


def tiny_mission(means, covs, rho, gamma_global, start, name='tiny'):
    """Build a mission on a 2 x 3 grid with a 19-member covariance set."""
    return mission_from_dict({
        'name': name,
        'grid': dict(TINY_GRID),
        'covariance_space': dict(TINY_COV),
        'planner': {'rho': rho, 'gamma_local': 0.9, 'gamma_global': gamma_global},
        'robot': {'start': list(start)},
        'targets': [{'name': f't{i}', 'prior_mean': list(m), 'prior_cov': c}
                    for i, (m, c) in enumerate(zip(means, covs))],
    }, name)


def sealed_from_preset():
    """Build a 2-target tiny mission by replacing fields of paper_single and sealing it."""
    base = load_mission('paper_single')
    targets = (
        TargetConfig(name='a', prior_mean=np.array([0.0, 0.0]),
                     prior_cov=np.array([[100.0, 0.0], [0.0, 100.0]])),
        TargetConfig(name='b', prior_mean=np.array([55.0, -20.0]),
                     prior_cov=np.array([[60.0, 20.0], [20.0, 30.0]])),
    )
    mission = dataclasses.replace(
        base, name='sealed2', grid=GridConfig(**TINY_GRID),
        cov_space=CovSpaceConfig(**TINY_COV), targets=targets,
        planner=dataclasses.replace(base.planner, rho=0.02, gamma_global=0.99),
        robot=dataclasses.replace(base.robot, start=np.array([-35.0, 10.0])))
    return seal_mission(mission, 'sealed2')


ISO100 = [[100.0, 0.0], [0.0, 100.0]]
ISO10 = [[10.0, 0.0], [0.0, 10.0]]
ELONG = [[300.0, 50.0], [50.0, 40.0]]
THREE = ([[0.0, 0.0], [70.0, 10.0], [30.0, -90.0]], [ISO100, ISO10, ELONG])
CASES = {
    'two_rho0.05_g0.95': (([[0.0, 0.0], [70.0, 10.0]], [ISO100, ELONG]), 0.05, 0.95,
                          [-40.0, 5.0]),
    'two_rho0.01_g0.9999': (([[0.0, 0.0], [-60.0, 45.0]], [ELONG, ISO100]), 0.01, 0.9999,
                            [30.0, 30.0]),
    'three_rho0.01_g0.95': (THREE, 0.01, 0.95, [-40.0, 5.0]),
    'three_rho0.01_g0.9999': (THREE, 0.01, 0.9999, [-40.0, 5.0]),
    'three_rho0.05_g0.9999': (THREE, 0.05, 0.9999, [-40.0, 5.0]),
    'three_rho0.2_g0.95': (THREE, 0.2, 0.95, [-40.0, 5.0]),
    'three_rho0.2_g0.9999': (THREE, 0.2, 0.9999, [120.0, -60.0]),
}


class Reference(GlobalReference):
    """The global DP by plain loops over the rebuilt problem data (GlobalReference)."""

    def q_values(self, value, v, i, j, k):
        """Return [Q(s, u_0), Q(s, u_1), ..., Q(s, u_M)] with -inf for switching to i."""
        q = [self.gamma * value[v, i, j, k]]
        for i2 in range(self.m):
            if i2 == i:
                is_open = bool((v >> i) & 1)
                q.append(self.step_reward(i, j, k, is_open)
                         + self.gamma * value[v, i, j, min(k + 1, self.K)])
            else:
                j2, d = self.nearest_entry(i2, self.pos[i][j][k])
                q.append(-self.rho * d + self.gamma * value[v & ~(1 << i), i2, j2, 0])
        return q

    def best_plans(self, revisits=False, depth=None):
        """Return {first target: best discounted return} over enumerated plans."""
        best = {}

        def extend(pos, t, total, visited, last, first, d):
            if first is not None and total > best.get(first, -math.inf):
                best[first] = total
            if depth is not None and d >= depth:
                return
            for i in range(self.m):
                if i == last or (i in visited and not revisits):
                    continue
                j, dist = self.nearest_entry(i, pos)
                tot = total + self.gamma ** t * (-self.rho * dist)  # the switch is a step
                tt = t + 1
                for k in range(self.K + 1):
                    if k > 0:
                        tot += self.gamma ** tt * self.step_reward(i, j, k - 1,
                                                                   i not in visited)
                        tt += 1
                    extend(self.pos[i][j][k], tt, tot, visited | {i}, i,
                           i if first is None else first, d + 1)

        extend(self.start, 0, 0.0, frozenset(), -1, None, 0)
        return best


@pytest.fixture(scope='module', params=sorted(CASES))
def solved(request):
    (means, covs), rho, gamma, start = CASES[request.param]
    mission = tiny_mission(means, covs, rho, gamma, start, name=request.param.split('_')[0])
    policy = precompute(mission)
    return request.param, policy, Reference(policy)


def test_start_value_equals_brute_force(solved):
    name, policy, ref = solved
    dp_value = policy.stats['value_at_start']
    assert float(policy.arrays['value_at_start']) == dp_value
    distinct = ref.best_plans()
    with_revisits = ref.best_plans(revisits=True, depth=ref.m + 2)
    best_distinct = max(distinct.values())
    best_revisits = max(with_revisits.values())
    # the DP has more options than the enumerations: never below them
    assert best_distinct <= dp_value + 1e-9
    assert best_revisits <= dp_value + 1e-9
    # and nothing better exists: revisits never helped on these missions
    assert dp_value == pytest.approx(best_distinct, abs=1e-9), (name, dp_value, best_distinct)
    assert best_revisits == pytest.approx(best_distinct, abs=1e-9)
    # per first target: -rho d(start, entry*) + gamma V(all ones, i, j*, 0)
    inp = global_inputs(policy)
    value = policy.arrays['global_value']
    full = (1 << ref.m) - 1
    for i in range(ref.m):
        j, d = ref.nearest_entry(i, ref.start)
        q = -ref.rho * d + ref.gamma * value[full, i, j, 0]
        assert q == pytest.approx(distinct[i], abs=1e-9), (name, i)
    v_start, first, entry = global_dp.start_decision(inp, value, ref.start)
    assert v_start == pytest.approx(dp_value, abs=1e-12)
    ranked = sorted(distinct.items(), key=lambda kv: -kv[1])
    if len(ranked) == 1 or ranked[0][1] - ranked[1][1] > 1e-9:
        assert first == ranked[0][0]
    assert entry == ref.nearest_entry(first, ref.start)[0]
    assert int(policy.arrays['start_target']) == first
    assert int(policy.arrays['start_entry']) == entry


def test_independent_bellman_residual_and_policy(solved):
    name, policy, ref = solved
    value = policy.arrays['global_value']
    act = policy.arrays['global_policy']
    assert value.shape == (1 << ref.m, ref.m, ref.n_e, ref.K + 1)
    assert global_dp.bellman_residual(global_inputs(policy), value) <= 1e-8
    assert np.all(value >= 0.0)
    worst = 0.0
    for v in range(1 << ref.m):
        for i in range(ref.m):
            for j in range(ref.n_e):
                for k in range(ref.K + 1):
                    q = ref.q_values(value, v, i, j, k)
                    best = max(q)
                    worst = max(worst, abs(best - value[v, i, j, k]))
                    u = int(act[v, i, j, k])
                    assert 0 <= u <= ref.m
                    assert q[u] >= best - 1e-9, (name, v, i, j, k, u, q)
                    if u == 0:
                        assert best <= 1e-12
    assert worst <= 1e-8, worst
    # a perturbed value function is caught by the same check
    bumped = value.copy()
    bumped[-1, 0, 0, 0] += 1e-3
    assert global_dp.bellman_residual(global_inputs(policy), bumped) > 1e-5


def test_start_state_action_consistent_with_values(solved):
    name, policy, ref = solved
    value = policy.arrays['global_value']
    full = (1 << ref.m) - 1
    i, j = int(policy.arrays['start_target']), int(policy.arrays['start_entry'])
    q = ref.q_values(value, full, i, j, 0)
    u = int(policy.arrays['global_policy'][full, i, j, 0])
    assert q[u] == pytest.approx(max(q), abs=1e-9)
    assert value[full, i, j, 0] == pytest.approx(max(q), abs=1e-9)
    if value[full, i, j, 0] > 0:
        # at the entry of an open target with a positive value, the policy does not stop
        assert u != 0


def test_sealed_preset_mission_brute_force():
    mission = sealed_from_preset()
    assert mission.sha256 and mission.source == 'sealed2'
    policy = precompute(mission)
    ref = Reference(policy)
    best = max(ref.best_plans().values())
    assert policy.stats['value_at_start'] == pytest.approx(best, abs=1e-9)
    assert global_dp.bellman_residual(global_inputs(policy), policy.arrays['global_value']) \
        <= 1e-8


def test_rewards_and_switch_tables_match_reference(solved):
    name, policy, ref = solved
    r_open, r_closed, j_star, d_sw = global_dp.transition_tables(global_inputs(policy))
    for i in range(ref.m):
        for j in range(ref.n_e):
            for k in range(ref.K + 1):
                assert r_open[i, j, k] == pytest.approx(ref.step_reward(i, j, k, True),
                                                        abs=1e-12)
                assert r_closed[i, j, k] == pytest.approx(ref.step_reward(i, j, k, False),
                                                          abs=1e-12)
                for i2 in range(ref.m):
                    j2, d = ref.nearest_entry(i2, ref.pos[i][j][k])
                    assert j_star[i, j, k, i2] == j2
                    assert d_sw[i, j, k, i2] == pytest.approx(d, abs=1e-9)


def test_hex4_bellman_residual():
    policy = precompute(make_hex_mission(4))
    inp = global_inputs(policy)
    value = policy.arrays['global_value']
    assert global_dp.bellman_residual(inp, value) <= 1e-8
    ref = Reference(policy)
    worst = 0.0
    for v in range(1 << ref.m):
        for i in range(ref.m):
            for j in range(ref.n_e):
                for k in range(ref.K + 1):
                    q = ref.q_values(value, v, i, j, k)
                    worst = max(worst, abs(max(q) - value[v, i, j, k]))
                    assert q[int(policy.arrays['global_policy'][v, i, j, k])] >= max(q) - 1e-9
    assert worst <= 1e-8
    v_start, first, entry = global_dp.start_decision(inp, value, policy.mission.robot.start)
    j, d = ref.nearest_entry(first, ref.start)
    assert entry == j
    assert v_start == pytest.approx(-ref.rho * d + ref.gamma * value[-1, first, j, 0], abs=1e-9)
    for i in range(ref.m):
        j, d = ref.nearest_entry(i, ref.start)
        assert -ref.rho * d + ref.gamma * value[-1, i, j, 0] <= v_start + 1e-12
