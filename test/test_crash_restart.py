"""
Crash safety of the four node processes (README, "Crash-safe state").

* kill -9 of each node at seeded random moments, one kf kill timed to an observe request
  (its measurement is published while the kf is down), each followed at once by a restart
  from the node's state file: the mission completes, every target's fused measurements equal
  the hits in the sensor's own log, and the planner counted no more than the kf fused
  (:mod:`crash_soak`, which also runs the long soak of the README);
* a corrupt state file, and one of another mission, is refused by each node with one log
  line naming the file and the reason, and the node starts fresh.
"""

import pathlib

from activeloc_ros.estimation.target_belief import belief_seed, TargetBelief
from activeloc_ros.mission.config import load_mission
import crash_soak
import mission_harness as h
import pytest
import yaml

pytestmark = pytest.mark.ros

SCRIPTS = crash_soak.SCRIPTS


def test_kill_9_of_every_node_loses_no_measurement(tmp_path):
    result = crash_soak.soak_run(tmp_path, seed=3, kills_per_node=1, in_flight=1)
    assert crash_soak.check(result) == [], result
    # Every planned kill happened before the mission completed (it runs for seconds).
    assert all(n >= 1 for n in result['kills'].values()), result
    assert sum(result['hits'].values()) >= 2 * len(h.NAMES)


def _foreign_state(tmp_path, script):
    """Return a state file of `script` written for another mission (another sha256)."""
    from activeloc_ros.persistence import write_state
    path = tmp_path / f'{script}.foreign.json'
    write_state(path, {'kf_node': 'kf', 'planner_node': 'planner',
                       'stereo_sensor_node': 'stereo_sensor',
                       'robot_sim_node': 'robot_sim'}[script], 'f' * 64, {})
    return path


@pytest.mark.parametrize('case', ['corrupt', 'foreign'])
def test_a_bad_state_file_is_refused_and_the_node_starts_fresh(tmp_path, case):
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    files = {}
    for script in SCRIPTS:
        if case == 'corrupt':
            path = tmp_path / f'{script}.state.json'
            path.write_text('{"format": "activeloc_ros state", "version": 1, "kind": ',
                            encoding='utf-8')
        else:
            path = _foreign_state(tmp_path, script)
        files[script] = path
    # A slow robot: nothing is measured (nor driven far) while the test looks.
    extra = {'planner_node': {'policy_file': policy_path},
             'robot_sim_node': {'time_scale': 0.1}}
    with h.claimed_domain() as domain, h.children() as procs, \
            h.fresh_context(domain_id=domain) as ctx:
        probe = h.make_probe(ctx)

        def start(script):
            procs.append(h.Child(script, h.ros_args(
                mission=mission_path, state_file=str(files[script]),
                **extra.get(script, {})), domain, tmp_path))

        def refused():
            return all('state file refused, starting fresh' in c.stderr() for c in procs)

        with h.spinning(ctx, probe) as executor:
            # Without a robot nothing is measured: the kf's estimates are its priors.
            for script in SCRIPTS[:3]:
                start(script)
            assert h.wait_until(executor, probe, lambda: refused() and all(
                probe.estimates[n] for n in h.NAMES), timeout=30.0), \
                {c.tag: c.stderr()[-600:] for c in procs}
            mission = load_mission(mission_path)
            for i, target in enumerate(mission.targets):
                x, P = h.estimate_of(probe.estimates[target.name][0])
                fresh = TargetBelief(target.prior_mean, target.prior_cov, mission.sensor,
                                     'gaussian', seed=belief_seed(0, i))
                assert x.tobytes() == fresh.x.tobytes() and P.tobytes() == fresh.P.tobytes()
            # The robot starts at the mission's start.
            start('robot_sim_node')
            assert h.wait_until(executor, probe, lambda: refused() and probe.poses,
                                timeout=30.0), procs[-1].stderr()
            begin = yaml.safe_load(pathlib.Path(mission_path).read_text())['robot']['start']
            first = probe.poses[0].pose.position
            assert abs(first.x - begin[0]) + abs(first.y - begin[1]) < 2.0, (first, begin)
        for child in procs:
            line = next(line for line in child.stderr().splitlines()
                        if 'state file refused' in line)
            assert str(files[child.tag]) in line, line
            reason = 'JSON' if case == 'corrupt' else 'mission'
            assert reason in line, line
            assert child.process.poll() is None, (child.tag, child.stderr())
            assert 'Traceback' not in child.stderr(), child.stderr()


def test_a_planner_state_file_round_trips_and_a_refused_one_changes_nothing(tmp_path):
    """The random baseline (it keeps a Generator): restored exactly, or left as it was."""
    import json
    from activeloc_ros.nodes import planner_state
    from activeloc_ros.nodes.interface import PlannerState
    from activeloc_ros.nodes.planner_mission import MissionState
    from activeloc_ros.persistence import StateFileError
    from activeloc_ros.planners.registry import make_planner
    import numpy as np
    mission = load_mission(h.write_mission(tmp_path))
    planner = make_planner('random', mission, seed=3)
    estimates = [(np.asarray(t.prior_mean, float), np.asarray(t.prior_cov, float))
                 for t in mission.targets]
    action = planner.next_action(np.asarray(mission.robot.start, float), estimates)
    planner.report(True)
    action = planner.next_action(action.position, estimates)
    state = MissionState(phase=PlannerState.DRIVING, goal=action,
                         goal_base=(action.position, action.heading), goal_attempts=1,
                         decisions=2, path=[action.position], outcomes=[True],
                         latencies=[0.001, 0.002])
    path = tmp_path / 'planner.json'
    planner_state.save(path, mission, planner, state, 7, False, [5, 6])
    fresh = make_planner('random', mission, seed=3)
    fields = planner_state.load(path, mission, fresh)
    assert json.dumps(fresh.state()) == json.dumps(planner.state())
    assert fields['phase'] == PlannerState.DRIVING and fields['request_stamp'] == 7
    assert fields['estimate_stamps'].tolist() == [5, 6]
    # Driving without a goal: refused, and the planner (its Generator too) is unchanged.
    document = json.loads(path.read_text())
    document['payload']['node']['goal_base'] = None
    bad = tmp_path / 'bad.json'
    from activeloc_ros.persistence import write_state
    write_state(bad, 'planner', mission.sha256, document['payload'])
    other = make_planner('random', mission, seed=11)
    before = json.dumps(other.state())
    with pytest.raises(StateFileError, match='without a goal'):
        planner_state.load(bad, mission, other)
    assert json.dumps(other.state()) == before
