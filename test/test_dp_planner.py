"""
DPPlanner's bookkeeping, driven step by step with fixed estimates (no mission loop).

The README's online rule, written out here: the matched step k never goes back and moves on
by one after STUCK_LIMIT measurements at one step; a switch goes to
argmax_i' -rho d(p, entry*) + gamma V(v', i', j*, 0), and nothing is done when that is <= 0.
"""

import math

from activeloc_ros.mission.config import mission_from_dict
from activeloc_ros.planners.base import CLOSED, FAILED
from activeloc_ros.planners.dp import DPPlanner, STUCK_LIMIT
from activeloc_ros.solver.precompute import precompute
import numpy as np
import pytest


@pytest.fixture(scope='module')
def policy():
    mission = mission_from_dict({
        'name': 'dp3',
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 4},
        'covariance_space': {'n_lambda': 6, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 8.0, 'kappa_alpha': 3.0},
        'planner': {'rho': 0.002, 'gamma_local': 0.9, 'gamma_global': 0.99},
        'robot': {'start': [-40.0, 5.0]},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]]},
            {'name': 'b', 'prior_mean': [70.0, 0.0], 'prior_cov': [[80.0, 0.0], [0.0, 60.0]]},
            {'name': 'c', 'prior_mean': [20.0, 70.0], 'prior_cov': [[50.0, 0.0], [0.0, 90.0]]},
        ],
    }, 'dp3')
    return precompute(mission)


def priors(policy):
    return [(np.array(t.prior_mean, dtype=float), np.array(t.prior_cov, dtype=float))
            for t in policy.mission.targets]


def reference_switch(policy, v, position, estimates, exclude):
    """Return (q, i', j*) of the best switch, first index on ties."""
    a = policy.arrays
    rho, gamma = policy.mission.planner.rho, policy.mission.planner.gamma_global
    best = (-math.inf, None, None)
    for i in range(len(estimates)):
        if i == exclude:
            continue
        views = a['views'][a['target_local'][i]][a['entry_views']]
        d = [math.dist(estimates[i][0] + p, position) for p in views]
        j = int(np.argmin(d))
        q = -rho * d[j] + gamma * a['global_value'][v, i, j, 0]
        if q > best[0]:
            best = (q, i, j)
    return best


def test_the_step_moves_on_after_stuck_limit_measurements(policy):
    planner = DPPlanner(policy)
    estimates = priors(policy)  # the live covariance never changes: k stays matched at 0
    action = planner.next_action(np.array(policy.mission.robot.start), estimates)
    first = action.target
    expected, stuck, calls = 0, 0, 0
    horizon = policy.horizon
    while True:
        planner.report(True)
        calls += 1
        action = planner.next_action(action.position, estimates)
        stuck += 1
        if stuck >= STUCK_LIMIT:
            expected, stuck = min(expected + 1, horizon), 0
        if action is None or action.target != first:
            break
        assert planner.step == expected, calls
    assert expected >= 1, 'the policy switched before the stuck rule could act'
    # a miss neither counts nor resets the pictures at one step
    planner = DPPlanner(policy)
    action = planner.next_action(np.array(policy.mission.robot.start), estimates)
    for _ in range(STUCK_LIMIT - 1):
        planner.report(True)
        planner.next_action(action.position, estimates)
    planner.report(False)
    planner.next_action(action.position, estimates)
    assert (planner.step, planner.stuck) == (0, STUCK_LIMIT - 1)
    planner.report(True)
    planner.next_action(action.position, estimates)
    assert (planner.step, planner.stuck) == (min(1, horizon), 0)


def test_the_first_target_and_every_switch_follow_the_global_values(policy):
    estimates = [(x + [2.0, -1.5], P) for x, P in priors(policy)]
    start = np.array(policy.mission.robot.start)
    planner = DPPlanner(policy)
    action = planner.next_action(start, estimates)
    q, i, j = reference_switch(policy, 7, start, estimates, -1)
    assert planner.current == (i, j) and action.target == i
    assert planner._best_switch(7, start, estimates, -1) == pytest.approx((q, i, j))
    for v in range(8):
        for exclude in range(3):
            got = planner._best_switch(v, action.position, estimates, exclude)
            want = reference_switch(policy, v, action.position, estimates, exclude)
            assert got[1:] == want[1:] and got[0] == pytest.approx(want[0], abs=1e-12)
    # a failed target is cleared from v before the next switch
    planner.targets[i].status = FAILED
    nxt = planner.next_action(action.position, estimates)
    v_after = 7 & ~(1 << i)
    q2, i2, j2 = reference_switch(policy, v_after, action.position, estimates, i)
    assert nxt.target == i2 and planner.current == (i2, j2)
    assert planner.v == v_after and planner.step == 0 and planner.stuck == 0


def test_nothing_worth_a_picture_ends_the_mission(policy):
    start = np.array(policy.mission.robot.start)
    for scale, expect_action in ((0.0, False), (1e-3, True)):
        planner = DPPlanner(policy)
        planner.global_value = policy.arrays['global_value'] * scale
        estimates = priors(policy)
        # stand exactly on the best entry: the start's q is gamma V, 0 when V is 0
        _, i, j = reference_switch(policy, 7, start, estimates, -1)
        views = policy.arrays['views'][policy.arrays['target_local'][i]]
        on_entry = estimates[i][0] + views[policy.arrays['entry_views'][j]]
        action = planner.next_action(on_entry, estimates)
        assert (action is not None) == expect_action, scale
        if not expect_action:
            assert planner.done_reason == 'nothing is worth a measurement from the start'
    # after a failure with nothing worth a visit, v keeps the failed target cleared
    planner = DPPlanner(policy)
    action = planner.next_action(start, estimates)
    i = action.target
    planner.global_value = np.zeros_like(planner.global_value)
    planner.targets[i].status = FAILED
    assert planner.next_action(action.position, estimates) is None
    assert planner.v == 7 & ~(1 << i)
    assert planner.done_reason == f'target {i} failed and nothing else is worth a visit'


def first_switch(policy):
    """Return (planner, estimates, first target, the action after the first switch)."""
    planner = DPPlanner(policy)
    estimates = priors(policy)
    action = planner.next_action(np.array(policy.mission.robot.start), estimates)
    first = action.target
    while action is not None and action.target == first:
        planner.report(True)
        action = planner.next_action(action.position, estimates)
    return planner, estimates, first, action


def test_a_switch_closes_the_target_it_leaves(policy):
    planner, _, first, _ = first_switch(policy)
    assert planner.targets[first].status == CLOSED
    assert planner.v & (1 << first) == 0


def cloud(estimate, n=64, seed=0):
    """Return a sample belief (samples (n, 2), weights (n,)) drawn from a Gaussian."""
    x, P = estimate
    samples = np.random.default_rng(seed).multivariate_normal(x, P, size=n)
    return samples, np.full(n, 1.0 / n)


def test_a_closed_target_whose_tight_belief_becomes_a_search_is_open_again(policy):
    # The front end re-opens beliefs of targets the planner has left (two estimates on one
    # object, misses that refute a filter): closed, its object would never be found.
    planner, estimates, first, action = first_switch(policy)
    assert planner.targets[first].status == CLOSED and planner.targets[first].tight
    beliefs = [None] * len(estimates)
    beliefs[first] = cloud(estimates[first])
    planner.report(True)
    action = planner.next_action(action.position, estimates, beliefs)
    assert planner.targets[first].status == 'open'
    assert planner.v & (1 << first)
    visited = set()
    for _ in range(500):
        if action is None:
            break
        visited.add(action.target)
        planner.report(True)
        action = planner.next_action(action.position, estimates)
    assert first in visited  # looked at again before the mission ends


def test_a_target_closed_while_searching_stays_closed(policy):
    # Left wide on purpose (its log says it was not tight when last decided on): a belief
    # still searching is no news, and the planner does not come back for it.
    planner = DPPlanner(policy)
    estimates = priors(policy)
    planner.next_action(np.array(policy.mission.robot.start), estimates)
    planner.targets[1].status, planner.targets[1].tight = CLOSED, False
    planner.v &= ~(1 << 1)
    beliefs = [None, cloud(estimates[1]), None]
    planner.report(True)
    planner.next_action(np.array(policy.mission.robot.start), estimates, beliefs)
    assert planner.targets[1].status == CLOSED and planner.v & (1 << 1) == 0
