"""
The ARVI planner against a plain-loop enumeration of every view sequence, and in missions.

The reference re-derives the model of the planner's module docstring one sequence at a
time: view positions from r_k = k R / N_r and phi_a = 2 pi a / N_phi, Q from the stereo
model, the visible fraction w of the 9 points of the live 2-sigma ellipse, the expected
covariance w (P^-1 + Q^-1)^-1 + (1 - w) P by matrix inverses, and the cost
(1 - rho) sum_i c(P_i) + rho (travel), c(P) = sqrt of the trace of C nearest tr P (the
smaller on ties), 0 once the largest eigenvalue is below half C's smallest lambda.
"""

import math
import time

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission, mission_from_dict
from activeloc_ros.planners.arvi import ArviPlanner
from activeloc_ros.planners.base import FAILED
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.solver.covspace import CovarianceSet
import numpy as np
import pytest

RINGS, BEARINGS, RADIUS = 2, 4, 20.0


def tiny(rho=0.01, start=(-30.0, 4.0)):
    return mission_from_dict({
        'name': 'arvi_tiny',
        'grid': {'radius_m': RADIUS, 'rings': RINGS, 'bearings': BEARINGS},
        'covariance_space': {'n_lambda': 6, 'n_alpha': 3, 'n_theta': 4,
                             'kappa_lambda': 9.0, 'kappa_alpha': 3.0},
        'planner': {'rho': rho, 'gamma_local': 0.9, 'gamma_global': 0.99, 'max_misses': 5},
        'robot': {'start': list(start)},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[4.0, 1.0], [1.0, 2.0]]},
            {'name': 'b', 'prior_mean': [45.0, 10.0], 'prior_cov': [[3.0, 0.0], [0.0, 6.0]]},
        ],
    }, 'arvi_tiny')


class Reference:
    """The planner's model, one view sequence at a time."""

    def __init__(self, mission):
        self.rho = mission.planner.rho
        self.stereo = StereoModel(mission.sensor)
        self.offsets = np.array([(k * RADIUS / RINGS * math.cos(2 * math.pi * a / BEARINGS),
                                  k * RADIUS / RINGS * math.sin(2 * math.pi * a / BEARINGS))
                                 for k in range(1, RINGS + 1) for a in range(BEARINGS)])
        qs = [self.q(np.zeros(2), v) for v in range(len(self.offsets))]
        cs = CovarianceSet(mission.cov_space, max(np.trace(q) for q in qs))
        self.traces = sorted(set(np.trace(cs.matrices, axis1=1, axis2=2).tolist()))
        self.done = cs.lambdas[0] / 2.0

    def q(self, x, v):
        pos = np.asarray(x, dtype=float) + self.offsets[v]
        heading = math.atan2(x[1] - pos[1], x[0] - pos[0])
        return self.stereo.world_cov(np.asarray(x, dtype=float), pos, heading)

    def seen(self, x, P, v):
        L = np.linalg.cholesky(P)
        pts = [np.asarray(x, dtype=float)] + [
            np.asarray(x) + 2.0 * L @ np.array([math.cos(2 * math.pi * a / 8),
                                                math.sin(2 * math.pi * a / 8)])
            for a in range(8)]
        pos = np.asarray(x, dtype=float) + self.offsets[v]
        heading = math.atan2(x[1] - pos[1], x[0] - pos[0])
        return sum(bool(self.stereo.visible(p, pos, heading)) for p in pts) / 9.0

    def cost(self, P):
        if np.linalg.eigvalsh(P)[-1] < self.done:
            return 0.0
        tr = float(np.trace(P))
        return math.sqrt(min(self.traces, key=lambda t: (abs(t - tr), t)))

    def value(self, position, estimates, sequence):
        """Return J of a sequence of (target, view), or None if it is not a plan."""
        P = [np.array(p, dtype=float) for _, p in estimates]
        here, travel = np.asarray(position, dtype=float), 0.0
        for i, v in sequence:
            x = estimates[i][0]
            w = self.seen(x, estimates[i][1], v)  # read at the live estimate, held
            if w == 0.0 or self.cost(P[i]) == 0.0:
                return None
            fused = np.linalg.inv(np.linalg.inv(P[i]) + np.linalg.inv(self.q(x, v)))
            P[i] = w * fused + (1.0 - w) * P[i]
            goal = np.asarray(x) + self.offsets[v]
            travel += float(np.linalg.norm(goal - here))
            here = goal
        return (1.0 - self.rho) * sum(self.cost(p) for p in P) + self.rho * travel

    def best(self, position, estimates, horizon):
        """Return (J0, optimum, {first step: best J of the sequences starting with it})."""
        actions = [(i, v) for i in range(len(estimates)) for v in range(len(self.offsets))]
        w = {(i, v): self.seen(estimates[i][0], estimates[i][1], v) for i, v in actions}
        firsts = {}

        def visit(P, here, travel, depth, first):  # every sequence, depth first
            for i, v in actions:
                if w[i, v] == 0.0 or self.cost(P[i]) == 0.0:
                    continue
                x = estimates[i][0]
                fused = np.linalg.inv(np.linalg.inv(P[i]) + np.linalg.inv(self.q(x, v)))
                after = list(P)
                after[i] = w[i, v] * fused + (1.0 - w[i, v]) * P[i]
                goal = np.asarray(x) + self.offsets[v]
                moved = travel + float(np.linalg.norm(goal - here))
                j = (1.0 - self.rho) * sum(self.cost(p) for p in after) + self.rho * moved
                start = first or (i, v)
                firsts[start] = min(j, firsts.get(start, math.inf))
                if depth + 1 < horizon:
                    visit(after, goal, moved, depth + 1, start)

        visit([np.array(p, dtype=float) for _, p in estimates],
              np.asarray(position, dtype=float), 0.0, 0, None)
        j0 = self.value(position, estimates, ())
        return j0, min(firsts.values()), firsts


def estimates_of(mission):
    return [(np.asarray(t.prior_mean, dtype=float), np.asarray(t.prior_cov, dtype=float))
            for t in mission.targets]


CASES = [  # (rho, robot start, horizon)
    (0.01, (-30.0, 4.0), 3),
    (0.002, (20.0, 30.0), 3),
    (0.05, (60.0, -5.0), 2),
]


@pytest.mark.parametrize('rho, start, horizon', CASES)
def test_the_search_finds_the_enumerated_optimum(rho, start, horizon):
    mission = tiny(rho, start)
    ref = Reference(mission)
    est = estimates_of(mission)
    j0, optimum, firsts = ref.best(start, est, horizon)
    assert optimum < j0  # something is worth doing in every case
    # no pruning at all, then pruning at epsilon = delta = 0: neither loses the optimum
    for options in ({'prune': False}, {'epsilon': 0.0, 'delta': 0.0}):
        planner = ArviPlanner(mission, horizon=horizon, expansions=10 ** 6, **options)
        plan = planner.plan(start, est)
        assert plan.cost_now == pytest.approx(j0, rel=1e-12)
        assert plan.cost == pytest.approx(optimum, rel=1e-9, abs=1e-12), options
        assert plan.value == pytest.approx(j0 - optimum, rel=1e-9)
        assert firsts[plan.steps[0]] == pytest.approx(optimum, rel=1e-9, abs=1e-12)
        assert ref.value(start, est, plan.steps) == pytest.approx(plan.cost, rel=1e-9)
        assert len(plan.steps) <= horizon
        assert plan.iterations == len(planner.schedule())
        action = planner.next_action(start, est)
        assert (action.target, action.view) == plan.steps[0]
        np.testing.assert_allclose(action.position, est[action.target][0]
                                   + ref.offsets[action.view], atol=1e-9)


@pytest.mark.parametrize('rho, start, horizon', CASES)
def test_the_default_pruning_reports_its_sequence_truthfully(rho, start, horizon):
    # epsilon = inf, delta = 3 m may miss the optimum, never beat it, and the cost it
    # reports is the reference's value of the sequence it returns
    mission = tiny(rho, start)
    ref = Reference(mission)
    est = estimates_of(mission)
    _, optimum, _ = ref.best(start, est, horizon)
    plan = ArviPlanner(mission, horizon=horizon, expansions=10 ** 6).plan(start, est)
    assert plan.cost >= optimum - 1e-12
    assert ref.value(start, est, plan.steps) == pytest.approx(plan.cost, rel=1e-9)


def test_the_defaults_are_the_papers():
    planner = make_planner('arvi', tiny())
    assert (planner.horizon, planner.delta, planner.epsilon, planner.budget_s) == \
        (12, 3.0, math.inf, 1.0)
    assert planner.expansions is None
    # an expansion budget alone means no wall-clock budget
    assert make_planner('arvi', tiny(), expansions=50).budget_s is None
    assert planner.schedule() == [(math.inf, math.inf), (48.0, math.inf), (24.0, math.inf),
                                  (12.0, math.inf), (6.0, math.inf), (3.0, math.inf),
                                  (1.5, math.inf), (0.75, math.inf), (0.0, math.inf)]


@pytest.mark.parametrize('kwargs, words', [
    ({'budget_s': 0.0}, ['budget_s', '0.0']),
    ({'budget_s': -1.0}, ['budget_s', '-1.0']),
    ({'budget_s': math.inf}, ['budget_s', 'inf']),
    ({'horizon': 0}, ['horizon', '0']),
    ({'horizon': 2.5}, ['horizon', '2.5']),
    ({'delta': -0.5}, ['delta', '-0.5']),
    ({'epsilon': -1.0}, ['epsilon', '-1.0']),
    ({'epsilon': math.nan}, ['epsilon', 'nan']),
    ({'expansions': 0}, ['expansions', '0']),
    ({'expansions': [3, -1]}, ['expansions', '-1']),
])
def test_bad_parameters_are_refused_by_name(kwargs, words):
    with pytest.raises(ValueError) as info:
        make_planner('arvi', tiny(), **kwargs)
    for word in words:
        assert word in str(info.value), str(info.value)


def test_other_planners_refuse_arvi_options():
    with pytest.raises(ValueError, match="planner 'greedy' takes no option budget_s"):
        make_planner('greedy', tiny(), budget_s=0.1)
    with pytest.raises(ValueError, match='takes no option colour'):
        make_planner('arvi', tiny(), colour='red')


@pytest.fixture(scope='module')
def hex10():
    return load_mission('hex10')


def test_the_wall_clock_budget_is_honoured(hex10):
    planner = ArviPlanner(hex10, budget_s=0.05)
    est = estimates_of(hex10)
    start = np.asarray(hex10.robot.start, dtype=float)
    # What an expansion costs now: on a loaded machine wall time stretches for both, and
    # the planner can only stop at its next check after the budget.
    tic = time.perf_counter()
    planner.plan(start, est, limit=50, budget_s=None)
    per_expansion = (time.perf_counter() - tic) / 50
    for budget in (0.02, 0.05, 0.2):
        tic = time.perf_counter()
        plan = planner.plan(start, est, budget_s=budget)
        elapsed = time.perf_counter() - tic
        assert elapsed < 3.0 * budget + 0.05 + 20 * per_expansion, \
            (budget, elapsed, per_expansion)
        assert plan.value > 0.0 and plan.expansions >= 1
    # the expansion budget is exact and deterministic
    one = planner.plan(start, est, limit=400, budget_s=None)
    two = planner.plan(start, est, limit=400, budget_s=None)
    assert one == two and one.expansions == 400


def test_a_replay_with_the_recorded_expansions_takes_the_same_actions(hex10):
    est = estimates_of(hex10)
    start = np.asarray(hex10.robot.start, dtype=float)
    timed = ArviPlanner(hex10, budget_s=0.03)
    actions = [timed.next_action(start, est) for _ in range(3)]
    replay = ArviPlanner(hex10, expansions=list(timed.expansion_log))
    again = [replay.next_action(start, est) for _ in range(3)]
    assert replay.expansion_log == timed.expansion_log
    assert [(a.target, a.view, a.note) for a in actions] == \
        [(a.target, a.view, a.note) for a in again]
    with pytest.raises(RuntimeError, match='replay diverged'):
        replay.next_action(start, est)


def test_a_miss_of_a_searched_target_takes_the_search_view():
    mission = tiny()
    rng = np.random.default_rng(11)
    est = estimates_of(mission)
    position = np.array([-20.0, 5.0])
    planner = make_planner('arvi', mission, expansions=200)
    planner.search = SearchPlanner(mission, 'gaussian')
    samples = [rng.multivariate_normal(x, P, 300) for x, P in est]
    beliefs = [(s, np.ones(300)) for s in samples]
    first = planner.next_action(position, est, beliefs)
    planner.report(False)
    second = planner.next_action(position, est, beliefs)
    view = planner.search.decide(first.target, samples[first.target], np.ones(300), position)
    assert second.search and not first.search and second.target == first.target
    np.testing.assert_array_equal(second.position, view.position)
    assert planner.expansion_log[1] == 0  # the search decision searched no tree
    planner.report(True)
    assert not planner.next_action(position, est, beliefs).search


def test_a_searched_out_target_fails_and_the_others_go_on():
    mission = tiny()
    planner = make_planner('arvi', mission, expansions=200)
    planner.search = SearchPlanner(mission, 'gaussian')
    est = estimates_of(mission)
    rng = np.random.default_rng(0)
    r, a = 2000.0 * np.sqrt(rng.uniform(size=2000)), rng.uniform(0, 2 * np.pi, 2000)
    thin = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    far = [(thin, np.ones(2000)), (thin + 100.0, np.ones(2000))]
    first = planner.next_action(np.zeros(2), est, far)
    planner.report(False)
    nxt = planner.next_action(np.zeros(2), est, far)
    log = planner.targets[first.target]
    assert log.status == FAILED and log.reason.startswith('searched out')
    assert nxt is None or nxt.target != first.target


def test_complete_targets_are_never_observed_and_then_the_mission_stops():
    mission = tiny()
    est = estimates_of(mission)
    done = (est[0][0], np.eye(2) * 1e-9)  # Pi maps it to the zero state
    planner = make_planner('arvi', mission, expansions=300)
    action = planner.next_action(np.zeros(2), [done, est[1]])
    assert action.target == 1
    planner = make_planner('arvi', mission, expansions=300)
    assert planner.next_action(np.zeros(2), [done, (est[1][0], np.eye(2) * 1e-9)]) is None
    assert planner.done_reason == 'no open target has a view worth observing'


@pytest.mark.slow
def test_hex10_missions_beat_greedy(hex10):
    # A fixed expansion budget (about 0.1 s of search here) keeps the test deterministic;
    # the wall-clock comparison is bench planners --budgets.
    for seed in (0, 1):
        truths = draw_truths(hex10, seed, mode='full')
        arvi = run_mission(hex10, make_planner('arvi', hex10, expansions=2000), seed=seed,
                           truths=truths)
        greedy = run_mission(hex10, make_planner('greedy', hex10), seed=seed, truths=truths)
        assert arvi.completed and not any(t.status == 'failed' for t in arvi.targets)
        assert all(t.status == 'localized' for t in arvi.targets)
        assert arvi.objective_H < greedy.objective_H, (seed, arvi.objective_H,
                                                       greedy.objective_H)
