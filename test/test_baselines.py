"""
The baseline planners and the registry, checked against plain-loop readings of their rules.

Each reference below re-derives a decision from the rule in the baselines' module docstring
(view positions from r_k = k R / N_r and phi_a = 2 pi a / N_phi, Q from the stereo model,
Pi by enumerating C with the independent projection of ``policy_reference``), one view at
a time, and the planner must pick the same target and view.
"""

import math

from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import mission_from_dict
from activeloc_ros.planners.base import CLOSED, FAILED, OPEN, Planner
from activeloc_ros.planners.baselines import GreedyPlanner, NearestFirstPlanner
from activeloc_ros.planners.registry import make_planner, PLANNERS
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.solver.covspace import CovarianceSet
import numpy as np
from policy_reference import ReferenceProjection
import pytest

RINGS, BEARINGS, RADIUS = 3, 8, 30.0


def two_targets(max_misses=4, rho=0.02):
    return mission_from_dict({
        'name': 'baselines2',
        'grid': {'radius_m': RADIUS, 'rings': RINGS, 'bearings': BEARINGS},
        'covariance_space': {'n_lambda': 5, 'n_alpha': 3, 'n_theta': 4,
                             'kappa_lambda': 8.0, 'kappa_alpha': 3.0},
        'planner': {'rho': rho, 'gamma_local': 0.9, 'gamma_global': 0.99,
                    'max_misses': max_misses},
        'robot': {'start': [-50.0, 0.0]},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]]},
            {'name': 'b', 'prior_mean': [70.0, 10.0],
             'prior_cov': [[60.0, 10.0], [10.0, 30.0]]},
        ],
    }, 'baselines2')


def views():
    """Return the view offsets (V, 2) and radii (V,) from the grid's definition."""
    out, radii = [], []
    for k in range(1, RINGS + 1):
        for a in range(BEARINGS):
            r, phi = k * RADIUS / RINGS, 2.0 * math.pi * a / BEARINGS
            out.append((r * math.cos(phi), r * math.sin(phi)))
            radii.append(r)
    return np.array(out), np.array(radii)


class Reference:
    """The baselines' rules, one view at a time."""

    def __init__(self, mission):
        self.mission = mission
        self.stereo = StereoModel(mission.sensor)
        self.offsets, self.radii = views()
        self.rho = mission.planner.rho
        beta = max(np.trace(self.q(np.zeros(2), v)) for v in range(len(self.offsets)))
        cs = CovarianceSet(mission.cov_space, beta)
        self.traces = np.trace(cs.matrices, axis1=1, axis2=2)
        self.project = ReferenceProjection(cs.matrices, cs.config.n_alpha, cs.config.n_theta)

    def pose(self, x, v):
        pos = np.asarray(x, dtype=float) + self.offsets[v]
        return pos, math.atan2(x[1] - pos[1], x[0] - pos[0])

    def q(self, x, v):
        pos, heading = self.pose(x, v)
        return self.stereo.world_cov(np.asarray(x, dtype=float), pos, heading)

    def seen(self, x, P, v):
        """Fraction of the mean and 8 points of the 2-sigma ellipse in view from v."""
        L = np.linalg.cholesky(P)
        pts = [np.asarray(x, dtype=float)]
        for a in range(8):
            t = 2.0 * math.pi * a / 8
            pts.append(x + L @ (2.0 * np.array([math.cos(t), math.sin(t)])))
        pos, heading = self.pose(x, v)
        return sum(bool(self.stereo.visible(p, pos, heading)) for p in pts) / 9.0

    def greedy(self, position, estimates, open_targets):
        """Return (target, view) of the best positive greedy value, or None."""
        best, choice = 0.0, None
        for i in open_targets:
            x, P = estimates[i]
            values, full = [], []
            for v in range(len(self.offsets)):
                fused = np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(self.q(x, v)))
                gain = math.sqrt(max(0.0, self.traces[self.project(P)]
                                     - self.traces[self.project(fused)]))
                s = self.seen(x, P, v)
                pos, _ = self.pose(x, v)
                values.append((1.0 - self.rho) * s * gain
                              - self.rho * np.linalg.norm(pos - position))
                full.append(s >= 1.0)
            if any(full):
                values = [val if f else -math.inf for val, f in zip(values, full)]
            v = int(np.argmax(values))
            if values[v] > best:
                best, choice = values[v], (i, v)
        return choice

    def ring_plan(self, x, P, entry, n_views):
        """Return the nearest-first ring plan (views) from the entry bearing."""
        step = max(1, BEARINGS // n_views)
        best, plan = math.inf, []
        for k in range(RINGS):
            vs = [k * BEARINGS + (entry + s * step) % BEARINGS for s in range(n_views)]
            if self.seen(x, P, vs[0]) < 1.0 and k < RINGS - 1:
                continue
            cov = np.array(P, dtype=float)
            for v in vs:
                cov = np.linalg.inv(np.linalg.inv(cov) + np.linalg.inv(self.q(x, v)))
            travel = RADIUS - self.radii[vs[0]] + sum(
                np.linalg.norm(self.offsets[b] - self.offsets[a]) for a, b in zip(vs, vs[1:]))
            cost = (1.0 - self.rho) * math.sqrt(np.trace(cov)) + self.rho * travel
            if cost < best:
                best, plan = cost, vs
        return plan


def random_estimate(rng, centre):
    A = rng.normal(size=(2, 2)) * rng.uniform(0.5, 8.0)
    return centre + rng.normal(0.0, 3.0, 2), A @ A.T + 0.5 * np.eye(2)


@pytest.fixture(scope='module')
def mission():
    return two_targets()


@pytest.fixture(scope='module')
def ref(mission):
    return Reference(mission)


@pytest.mark.parametrize('rho, least', [(0.02, 8), (0.1, 3)])
def test_greedy_takes_the_best_view_of_any_open_target(rho, least):
    # at rho = 0.1 most of these cases stop at once, and those that move weigh distance
    # heavily, so a wrong weight on either term shows
    mission = two_targets(rho=rho)
    ref = Reference(mission)
    rng = np.random.default_rng(7)
    checked = stops = 0
    for _ in range(12):
        estimates = [random_estimate(rng, t.prior_mean) for t in mission.targets]
        position = rng.uniform(-60.0, 120.0, 2)
        planner = GreedyPlanner(mission)
        action = planner.next_action(position, estimates)
        expected = ref.greedy(position, estimates, [0, 1])
        if expected is None:
            assert action is None and planner.done
            assert planner.done_reason == 'no view has a positive greedy value'
            stops += 1
            continue
        i, v = expected
        assert (action.target, action.view) == (i, v)
        pos, heading = ref.pose(estimates[i][0], v)
        np.testing.assert_allclose(action.position, pos, atol=1e-9)
        assert action.heading == pytest.approx(heading, abs=1e-12)
        assert action.radius == pytest.approx(ref.radii[v])
        checked += 1
    assert checked >= least and stops + checked == 12


def test_greedy_skips_targets_no_longer_open(mission, ref):
    rng = np.random.default_rng(3)
    estimates = [random_estimate(rng, t.prior_mean) for t in mission.targets]
    position = np.array(mission.targets[0].prior_mean)  # target a is nearer
    for status in (CLOSED, FAILED):
        planner = GreedyPlanner(mission)
        planner.targets[0].status = status
        action = planner.next_action(position, estimates)
        assert (action.target, action.view) == ref.greedy(position, estimates, [1])
    planner = GreedyPlanner(mission)
    for log in planner.targets:
        log.status = CLOSED
    assert planner.next_action(position, estimates) is None


def test_greedy_takes_a_closed_target_again_once_its_tight_belief_re_opened(mission, ref):
    # Closed while tight (its log says so), then its belief is a search again: it is open,
    # and the greedy choice is among both targets; without that news it stays closed.
    rng = np.random.default_rng(3)
    estimates = [random_estimate(rng, t.prior_mean) for t in mission.targets]
    position = np.array(mission.targets[0].prior_mean)
    samples = rng.normal(mission.targets[0].prior_mean, 5.0, size=(32, 2))
    for reopened in (False, True):
        planner = GreedyPlanner(mission)
        planner.targets[0].status, planner.targets[0].tight = CLOSED, True
        beliefs = [(samples, np.full(32, 1.0 / 32)) if reopened else None, None]
        action = planner.next_action(position, estimates, beliefs)
        assert planner.targets[0].status == (OPEN if reopened else CLOSED)
        assert (action.target, action.view) == \
            ref.greedy(position, estimates, [0, 1] if reopened else [1])


@pytest.mark.parametrize('kind', ['greedy', 'nearest', 'random'])
def test_a_miss_of_a_searched_target_takes_the_search_view(mission, kind):
    rng = np.random.default_rng(11)
    estimates = [random_estimate(rng, t.prior_mean) for t in mission.targets]
    position = np.array([-20.0, 5.0])
    planner = make_planner(kind, mission)
    planner.search = SearchPlanner(mission, 'gaussian')
    samples = [rng.multivariate_normal(x, P, 300) for x, P in estimates]
    beliefs = [(s_, np.ones(300)) for s_ in samples]
    first = planner.next_action(position, estimates, beliefs)
    planner.report(False)
    second = planner.next_action(position, estimates, beliefs)
    view = planner.search.decide(first.target, samples[first.target], np.ones(300), position)
    assert second.target == first.target and second.note.startswith('search')
    assert second.search is True and first.search is False
    np.testing.assert_array_equal(second.position, view.position)
    assert second.heading == view.heading
    # a measurement, or a belief handed over to its filter, leaves the search phase
    planner.report(True)
    assert not planner.next_action(position, estimates, beliefs).note.startswith('search')
    planner.report(False)
    beliefs[planner.last.target] = None
    assert not planner.next_action(position, estimates, beliefs).note.startswith('search')


def test_a_searched_out_target_fails_with_its_reason(mission):
    planner = make_planner('greedy', mission)
    planner.search = SearchPlanner(mission, 'gaussian')
    estimates = [(np.asarray(t.prior_mean, dtype=float), np.asarray(t.prior_cov))
                 for t in mission.targets]
    # spread over a 2 km disc: a view sees at most ~800 m^2 of it, far below GIVE_UP_MASS
    rng = np.random.default_rng(0)
    r, a = 2000.0 * np.sqrt(rng.uniform(size=2000)), rng.uniform(0, 2 * np.pi, 2000)
    thin = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    far = [(thin, np.ones(2000)), (thin + 100.0, np.ones(2000))]
    first = planner.next_action(np.zeros(2), estimates, far)
    planner.report(False)
    nxt = planner.next_action(np.zeros(2), estimates, far)
    log = planner.targets[first.target]
    assert log.status == FAILED and log.reason.startswith('searched out')
    assert nxt is None or nxt.target != first.target


def test_nearest_first_plans_the_cheapest_ring_from_the_entry_bearing(mission, ref):
    rng = np.random.default_rng(5)
    for n_views in (1, 3, 6):
        estimates = [random_estimate(rng, t.prior_mean) for t in mission.targets]
        position = np.array([-40.0, 30.0])
        planner = NearestFirstPlanner(mission, views_per_target=n_views)
        action = planner.next_action(position, estimates)
        d = [np.linalg.norm(e[0] - position) for e in estimates]
        i = int(np.argmin(d))
        x = estimates[i][0]
        bearing = math.atan2(position[1] - x[1], position[0] - x[0])
        entry = int(round(bearing / (2.0 * math.pi) * BEARINGS)) % BEARINGS
        plan = ref.ring_plan(x, estimates[i][1], entry, n_views)
        assert action.target == i
        taken = [action.view]
        for _ in range(n_views - 1):
            planner.report(True)
            taken.append(planner.next_action(position, estimates).view)
        assert taken == plan
        planner.report(True)
        nxt = planner.next_action(position, estimates)
        assert planner.targets[i].status == CLOSED and nxt.target == 1 - i


def test_random_planner_draws_targets_and_views_from_its_seed(mission, ref):
    for seed in (0, 4):
        rng = np.random.default_rng(seed)
        estimates = [(np.asarray(t.prior_mean, dtype=float), np.asarray(t.prior_cov))
                     for t in mission.targets]
        planner = make_planner('random', mission, seed=seed, views_per_target=3)
        position = np.zeros(2)
        open_targets = [0, 1]
        while open_targets:
            i = int(rng.choice(open_targets))
            queue = [int(v) for v in rng.integers(0, RINGS * BEARINGS, 3)]
            for v in queue:
                action = planner.next_action(position, estimates)
                assert (action.target, action.view) == (i, v)
                pos, heading = ref.pose(estimates[i][0], v)
                np.testing.assert_allclose(action.position, pos, atol=1e-9)
                assert action.heading == pytest.approx(heading, abs=1e-12)
                planner.report(True)
                position = action.position
            open_targets.remove(i)
        assert planner.next_action(position, estimates) is None
        assert planner.done_reason == 'every target visited'
        assert [t.status for t in planner.targets] == [CLOSED, CLOSED]


@pytest.mark.parametrize('kind', ['nearest', 'random'])
def test_view_count_must_be_positive(mission, kind):
    with pytest.raises(ValueError, match='views_per_target must be >= 1, got 0'):
        make_planner(kind, mission, views_per_target=0)


def test_registry_builds_each_planner_with_its_arguments(mission):
    assert set(PLANNERS) == {'dp', 'greedy', 'nearest', 'random', 'arvi'}
    for kind in ('greedy', 'nearest', 'random', 'arvi'):
        default = make_planner(kind, mission)
        assert default.name == kind
        assert default.max_misses == mission.planner.max_misses
        assert make_planner(kind, mission, max_misses=9).max_misses == 9
    assert make_planner('nearest', mission, views_per_target=2).n_views == 2
    assert make_planner('random', mission, views_per_target=5).n_views == 5
    assert make_planner('nearest', mission).n_views == 6
    with pytest.raises(ValueError, match="planner 'dp' needs a policy"):
        make_planner('dp', mission)
    with pytest.raises(ValueError, match="got 'astar'"):
        make_planner('astar', mission)


def test_misses_fail_a_target_after_max_misses_in_a_row():
    mission = two_targets(max_misses=3)
    planner = GreedyPlanner(mission)
    estimates = [(np.asarray(t.prior_mean, dtype=float), np.asarray(t.prior_cov))
                 for t in mission.targets]
    position = np.array([-20.0, 0.0])
    with pytest.raises(RuntimeError, match='before any action'):
        planner.report(True)
    target = planner.next_action(position, estimates).target
    planner.report(False)
    planner.report(False)
    planner.report(True)  # a measurement resets the run of misses
    log = planner.targets[target]
    assert (log.misses, log.consecutive_misses, log.measurements) == (2, 0, 1)
    for n in range(3):
        assert log.status == OPEN
        planner.next_action(position, estimates)
        planner.last.target = target
        planner.report(False)
    assert log.status == FAILED and log.misses == 5 and log.consecutive_misses == 3
    assert log.reason == '3 misses in a row'
    with pytest.raises(ValueError, match='max_misses must be >= 1, got 0'):
        Planner(2, max_misses=0)


def test_a_finished_planner_stays_finished(mission):
    planner = GreedyPlanner(mission)
    for log in planner.targets:
        log.status = CLOSED
    estimates = [(np.asarray(t.prior_mean, dtype=float), np.asarray(t.prior_cov))
                 for t in mission.targets]
    assert planner.planned_path(estimates) == []
    assert planner.next_action(np.zeros(2), estimates) is None
    planner.targets[0].status = OPEN
    assert planner.next_action(np.zeros(2), estimates) is None  # done stays done
