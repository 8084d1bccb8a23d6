"""
Crash-safe planner state: a planner restored mid-mission takes the same remaining actions.

A direct-loop-style mission (the cycle of :func:`activeloc_ros.direct_loop.run_mission`,
written out here so that it can be copied mid-way) runs every planner of the registry with
pixel noise, truths from the whole prior and dropout, so that searches, misses, failures
and switches happen. At a random step, after a search view and after a target switch (each
either before the decision or between the decision and its report, where a node killed
after publishing its goal would be) the planner's state goes through JSON into a planner
built with another seed, the beliefs through theirs, and the sensor's random streams are
copied; from then on every action of the copy must equal the original's bit for bit, up to
the same end. Refusals name the offending field and leave the planner unchanged.
"""

import copy
import json

from activeloc_ros.estimation.kalman import chi2_gate, FilterInputError
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.estimation.target_belief import TargetBelief
from activeloc_ros.mission.config import mission_from_dict
from activeloc_ros.persistence import StateError
from activeloc_ros.planners.registry import make_planner, PLANNERS
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.solver.precompute import precompute
import numpy as np
import pytest
from test_state_belief import attributes

NOISE, DROPOUT, N_SAMPLES = 'pixel', 0.1, 300
# arvi with an expansion budget, not a wall-clock one, so that its decisions are deterministic
OPTIONS = {'arvi': {'expansions': 200}}
MISSION = mission_from_dict({
    'name': 'three_state',
    'grid': {'radius_m': 20.0, 'rings': 4, 'bearings': 8},
    'covariance_space': {'n_lambda': 8, 'n_alpha': 4, 'n_theta': 6},
    'planner': {'rho': 0.002, 'gamma_local': 0.9, 'gamma_global': 0.999, 'max_misses': 12},
    'robot': {'start': [-30.0, 5.0]},
    'targets': [
        {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[16.0, 0.0], [0.0, 16.0]]},
        {'name': 'b', 'prior_mean': [50.0, 10.0], 'prior_cov': [[30.0, 12.0], [12.0, 9.0]]},
        {'name': 'c', 'prior_mean': [20.0, 45.0], 'prior_cov': [[9.0, 0.0], [0.0, 9.0]]},
    ],
}, 'three_state')


@pytest.fixture(scope='module')
def policy():
    return precompute(MISSION)


class World:
    """The robot, the sensor's random streams and the kf's beliefs of one run."""

    def __init__(self, seed):
        rng = np.random.default_rng(seed)
        self.truths = np.array([t.prior_mean + np.linalg.cholesky(t.prior_cov)
                                @ rng.standard_normal(2) for t in MISSION.targets])
        self.stereo = StereoModel(MISSION.sensor)
        self.rngs = [np.random.default_rng([seed, i]) for i in range(MISSION.n_targets)]
        self.drop_rng = np.random.default_rng([seed, 1 << 30])
        self.position = np.array(MISSION.robot.start, dtype=float)
        self.beliefs = [self._belief(i) for i in range(MISSION.n_targets)]

    @staticmethod
    def _belief(i):
        t = MISSION.targets[i]
        return TargetBelief(t.prior_mean, t.prior_cov, MISSION.sensor, NOISE, 'pixel',
                            chi2_gate(0.999), seed=[5, i, 1], n_samples=N_SAMPLES,
                            dropout=DROPOUT)

    def copy(self):
        """Return a copy: the beliefs through their JSON states, the streams copied."""
        other = copy.copy(self)
        other.rngs = copy.deepcopy(self.rngs)
        other.drop_rng = copy.deepcopy(self.drop_rng)
        other.position = self.position.copy()
        other.beliefs = []
        for i, belief in enumerate(self.beliefs):
            fresh = self._belief(i)
            fresh.restore(json.loads(json.dumps(belief.state())))
            other.beliefs.append(fresh)
        return other

    def decide(self, planner):
        return planner.next_action(self.position, [(b.x, b.P) for b in self.beliefs],
                                   [b.cloud() for b in self.beliefs])

    def observe(self, action) -> bool:
        """Drive to the action's view, take the picture, update the belief (direct loop)."""
        self.position = np.array(action.position, dtype=float)
        i = action.target
        dropped = self.drop_rng.random() < DROPOUT
        meas = None if dropped and self.stereo.visible(self.truths[i], self.position,
                                                       action.heading) else \
            self.stereo.simulate(self.truths[i], self.position, action.heading, self.rngs[i],
                                 mode=NOISE)
        if meas is None:
            self.beliefs[i].miss(self.position, action.heading)
            return False
        try:
            return self.beliefs[i].detect(meas[0], meas[1], self.position,
                                          action.heading).accepted
        except FilterInputError:
            return False


def _planner(kind, policy, seed):
    planner = make_planner(kind, MISSION, policy, seed=seed, **OPTIONS.get(kind, {}))
    planner.search = SearchPlanner(MISSION, NOISE, DROPOUT)
    return planner


def _key(action):
    if action is None:
        return None
    return (action.target, action.position.tobytes(), repr(action.heading), action.view,
            repr(action.radius), action.note, action.search)


def _restored(kind, policy, planner):
    other = _planner(kind, policy, seed=12345)  # another seed: the state must set the rng
    other.restore(json.loads(json.dumps(planner.state())))
    return other


def _mission(kind, policy, seed, max_steps=400, every=3):
    """
    Run the mission, restoring copies along the way; return (keys, copies made, statuses).

    Copies are made every `every` steps from a random offset, alternately before the
    decision and between the decision and its report (a node killed after publishing its
    goal resumes with the last action), and after the first search view and target switch.
    """
    offset = int(np.random.default_rng([seed, 77]).integers(0, every))
    planner, world = _planner(kind, policy, seed), World(seed)
    copies, made, keys = [], [], []
    searched = switched = False
    for step in range(max_steps):
        regular = step % every == offset
        if regular and step // every % 2 == 0:
            copies.append((_restored(kind, policy, planner), world.copy()))
            made.append((step, 'before decision'))
        action = world.decide(planner)
        keys.append(_key(action))
        for p, w in copies:
            assert _key(w.decide(p)) == keys[-1], f'{kind} step {step}, copies {made}'
        if action is None:
            break
        search = action.search and not searched
        switch = len(keys) > 1 and keys[-2][0] != action.target and not switched
        if search or switch or (regular and step // every % 2 == 1):
            copies.append((_restored(kind, policy, planner), world.copy()))
            made.append((step, 'after decision' + (' search' if search else '')
                         + (' switch' if switch else '')))
            searched, switched = searched or search, switched or switch
        outcomes = []
        for p, w in [(planner, world)] + copies:
            fused = w.observe(p.last)
            p.report(fused)
            outcomes.append(fused)
        assert len(set(outcomes)) == 1, f'{kind} step {step}: outcomes {outcomes}'
    for p, w in copies:
        assert json.dumps(p.state()) == json.dumps(planner.state())
        assert p.done and p.done_reason == planner.done_reason
        assert attributes(p) == attributes(planner)  # nothing left out of state()
        assert attributes(w.beliefs) == attributes(world.beliefs)
    return keys, made, [t.status for t in planner.targets]


@pytest.mark.parametrize('kind', PLANNERS)
def test_a_restored_planner_takes_the_same_remaining_actions(kind, policy):
    made_all, statuses, searches = [], [], 0
    for seed in range(3):
        keys, made, status = _mission(kind, policy, seed)
        assert keys[-1] is None, f'{kind} seed {seed} did not finish'
        made_all += made
        statuses += status
        searches += sum(1 for k in keys if k is not None and k[-1])
    assert any('before decision' in m[1] for m in made_all)
    assert any('after decision' in m[1] for m in made_all)
    assert searches > 0, 'no search view: the test did not exercise the search phase'


def _midway(kind, policy, steps=6):
    planner, world = _planner(kind, policy, seed=3), World(3)
    for _ in range(steps):
        action = world.decide(planner)
        planner.report(world.observe(action))
    return planner


def _nearest_queue(s):
    s['own']['queue'] = [999]


@pytest.mark.parametrize('kind,change,words', [
    ('dp', lambda s: s.update(type='greedy'), ['type', 'dp']),
    ('dp', lambda s: s.update(n_targets=2), ['n_targets']),
    ('dp', lambda s: s.update(max_misses=3), ['max_misses']),
    ('dp', lambda s: s['targets'].pop(), ['targets', '2 items']),
    ('dp', lambda s: s['targets'][1].update(status='lost'), ['targets[1].status', 'lost']),
    ('dp', lambda s: s['targets'][0].update(consecutive_misses=10 ** 6),
     ['consecutive_misses']),
    ('dp', lambda s: s['last'].update(target=7), ['last.target']),
    ('dp', lambda s: s['last'].update(position=[0.0, 'x']), ['last.position']),
    ('dp', lambda s: s.update(done='yes'), ['done']),
    ('dp', lambda s: s['own'].update(v=8), ['own.v']),
    ('dp', lambda s: s['own'].update(current=[0, 99]), ['own.current[1]']),
    ('dp', lambda s: s['own'].update(step=-1), ['own.step']),
    ('dp', lambda s: s['own'].pop('stuck'), ['missing', 'stuck']),
    ('nearest', _nearest_queue, ['own.queue[0]']),
    ('nearest', lambda s: s['own'].update(current=3), ['own.current']),
    ('random', lambda s: s['own']['rng'].update(inc='0x4'), ['own.rng.inc']),
    ('greedy', lambda s: s.update(last_measured=None), ['last_measured']),
    ('arvi', lambda s: s['own']['expansion_log'].append(-1), ['own.expansion_log']),
    ('arvi', lambda s: s['own'].update(plan=[[0.0]]), ['own.plan']),
])
def test_a_bad_planner_state_is_refused_and_changes_nothing(kind, change, words, policy):
    planner = _midway(kind, policy)
    state = json.loads(json.dumps(planner.state()))
    change(state)
    target = _midway(kind, policy, steps=3)
    kept = json.dumps(target.state())
    with pytest.raises(StateError) as info:
        target.restore(state)
    for word in words:
        assert word in str(info.value), str(info.value)
    assert json.dumps(target.state()) == kept


def test_every_dp_field_round_trips(policy):
    planner = _midway('dp', policy)
    planner.stuck, planner.step = 4, 2  # rarely reached in a short mission
    other = _restored('dp', policy, planner)
    assert (other.v, other.current, other.step, other.stuck) == \
        (planner.v, planner.current, planner.step, planner.stuck)
    assert json.dumps(other.state()) == json.dumps(planner.state())
