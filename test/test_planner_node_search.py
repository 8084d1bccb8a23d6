"""
The planner node (``nodes/planner_node.py``) with the kf's belief clouds.

The node waits for every target's cloud before its first decision, refuses malformed or
older clouds (``planner/input``, the last valid one kept), and decides after an
observation with exactly the state the direct loop has: after the kf's ``negative`` or
``fused`` status it waits for the estimate and (if the target was searched) the cloud
stamped with that event, in whatever order they arrive; after ``rejected`` it decides at
once. The view after a miss of a searched target is the search planner's, from the cloud:
checked against the same planner fed the same inputs in plain Python. A probe plays
robot_sim and kf (``planner_bench``) in a fresh rclpy Context; waits are futures with
deadlines; DDS stays on this host (``conftest.py``).
"""

import math

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import (
    numpy_to_cloud, numpy_to_pose_cov, pose2d_to_pose_stamped, pose_stamped_to_pose2d,
    seconds_to_stamp,
)
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.planners.search import SearchPlanner
from kf_bench import reference_beliefs
import mission_harness as h
import numpy as np
from planner_bench import good_pose, PlannerBench
import pytest
from rclpy.parameter import Parameter

pytestmark = pytest.mark.ros


def _cloud_msg(change, sec=1):
    samples = np.array([[0.0, 0.0], [1.0, 0.5], [-1.0, 2.0]])
    msg = numpy_to_cloud((samples, np.array([0.2, 0.3, 0.5])), seconds_to_stamp(sec))
    change(msg)
    return msg


def _set_weight(value):
    def change(msg):
        data = bytearray(msg.data)
        data[16:24] = np.float64(value).tobytes()
        msg.data = bytes(data)
    return change


BAD_CLOUDS = [
    ('wrong_frame', lambda m: setattr(m.header, 'frame_id', 'odom'), "frame_id must be 'map'"),
    ('nan_weight', _set_weight(math.nan), 'weights must be finite'),
    ('negative_weight', _set_weight(-0.5), 'weights must be >= 0'),
    ('no_weight_field', lambda m: setattr(m, 'fields', list(m.fields)[:2]),
     "field 'weight' is missing"),
    ('short_data', lambda m: setattr(m, 'data', bytes(m.data)[:-8]), 'data must have'),
]


@pytest.mark.parametrize('change, words', [c[1:] for c in BAD_CLOUDS],
                         ids=[c[0] for c in BAD_CLOUDS])
def test_planner_publishes_no_goal_for_a_bad_cloud(small, change, words):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            bench.send_priors(clouds=False)
            bench.send_cloud('b')
            bench.send_cloud('a', _cloud_msg(change))
            assert h.wait_until(executor, bench.probe, lambda: any(
                words in v['reason'] for v in bench.inputs())), bench.inputs()[-1:]
            assert bench.inputs()[-1]['input'] == 'belief of a'
            h.spin_for(executor, bench.probe, 0.3)
            assert not bench.probe.goals
            assert 'waiting for beliefs of a' in bench.reasons()
            # A valid cloud unblocks it.
            bench.send_cloud('a', _cloud_msg(lambda m: None, sec=2))
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            assert bench.planner.clouds[0][0].shape == (3, 2)


def test_planner_refuses_a_cloud_older_than_the_last_one(small):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.send_cloud('a', _cloud_msg(lambda m: None, sec=100))
            assert h.wait_until(executor, bench.probe,
                                lambda: bench.planner.clouds[0] is not None)
            bench.send_cloud('a', None, sec=50)
            assert h.wait_until(executor, bench.probe, lambda: any(
                'older than the last one' in v['reason'] and v['input'] == 'belief of a'
                for v in bench.inputs()))
            assert bench.planner.clouds[0] is not None  # the empty cloud was refused


class Replica:
    """The planner the node runs, in plain Python: fed what the probe sends the node."""

    def __init__(self, mission_path, policy):
        mission = load_mission(mission_path)
        self.planner = make_planner('dp', mission, policy)
        self.planner.search = SearchPlanner(mission, 'gaussian', 0.0)

    def next_action(self, position, beliefs, clouds):
        return self.planner.next_action(position, [(b.x, b.P) for b in beliefs], clouds)


def _goal(bench, k):
    position, yaw = pose_stamped_to_pose2d(bench.probe.goals[k])
    return position, yaw


def _arrive(bench, executor, k, count):
    """Play the robot at goal k; return once the planner asked for observation `count`."""
    position, yaw = _goal(bench, k)
    bench.pose = pose2d_to_pose_stamped(position, yaw, None, 'map')
    assert h.wait_until(executor, bench.probe, lambda: len(bench.observed) >= count)


def test_after_a_miss_the_goal_is_the_search_view_of_the_event_cloud(small):
    """Status, estimate, cloud in that order: the node decides only with all three."""
    mission_path, policy = small
    beliefs = reference_beliefs(mission_path)
    replica = Replica(mission_path, policy)
    start = np.array(h.SMALL_MISSION['robot']['start'])
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            for name in h.NAMES:
                b = beliefs[name]
                bench.estimate_pubs[name].publish(numpy_to_pose_cov(b.x, b.P,
                                                                    seconds_to_stamp(1)))
                bench.send_cloud(name, b.cloud(), sec=1)
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            want = replica.next_action(start, beliefs.values(),
                                       [b.cloud() for b in beliefs.values()])
            position, yaw = _goal(bench, 0)
            np.testing.assert_array_equal(position, want.position)
            assert math.isclose(yaw, want.heading, abs_tol=1e-12)
            _arrive(bench, executor, 0, 1)
            name = h.NAMES[want.target]
            assert bench.observed == [name]
            # The kf fused a miss from there: negative, then its estimate and cloud.
            belief = beliefs[name]
            belief.miss(position, yaw)
            stamp = seconds_to_stamp(2.5)
            bench.send_kf_status(name, 'negative', stamp, phase='search')
            h.spin_for(executor, bench.probe, 0.3)
            bench.estimate_pubs[name].publish(numpy_to_pose_cov(belief.x, belief.P, stamp))
            h.spin_for(executor, bench.probe, 0.3)
            assert len(bench.probe.goals) == 1, 'decided before the cloud of the event'
            bench.send_cloud(name, belief.cloud(), sec=2.5)
            assert h.wait_until(executor, bench.probe, lambda: len(bench.probe.goals) == 2)
            replica.planner.report(False)
            want = replica.next_action(position, beliefs.values(),
                                       [b.cloud() for b in beliefs.values()])
            assert want.note.startswith('search'), want.note
            position, yaw = _goal(bench, 1)
            np.testing.assert_array_equal(position, want.position)
            assert math.isclose(yaw, want.heading, abs_tol=1e-12)
            assert [t.misses for t in bench.planner.planner.targets] == [
                t.misses for t in replica.planner.targets]


def test_after_an_event_of_a_filtered_target_the_cloud_is_awaited_only_if_due(small):
    """Empty clouds (filters): no cloud is due unless the search re-opens; a rejection waits."""
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            _arrive(bench, executor, 0, 1)
            name = bench.observed[-1]
            i = h.NAMES.index(name)
            prior = h.SMALL_MISSION['targets'][i]
            # The estimate of the event comes after its status: nothing is decided before.
            bench.send_kf_status(name, 'fused', seconds_to_stamp(3.0))
            h.spin_for(executor, bench.probe, 0.3)
            assert len(bench.probe.goals) == 1
            bench.send_estimate(name, prior['prior_mean'], 0.5 * np.array(prior['prior_cov']),
                                sec=3.0)
            assert h.wait_until(executor, bench.probe, lambda: len(bench.probe.goals) == 2)
            assert bench.planner.outcomes == [True]
            # A miss that re-opened the search (phase search): its cloud is due too, the
            # cloud before it was empty; it comes first here, the estimate last.
            _arrive(bench, executor, 1, 2)
            name = bench.observed[-1]
            i = h.NAMES.index(name)
            bench.send_cloud(name, _cloud_msg(lambda m: None, sec=4.0))
            bench.send_kf_status(name, 'negative', seconds_to_stamp(4.0), phase='search')
            h.spin_for(executor, bench.probe, 0.3)
            assert bench.planner.outcomes == [True]
            bench.send_estimate(name, (0.0, 0.0), 9.0 * np.eye(2), sec=4.0)
            assert h.wait_until(executor, bench.probe, lambda: len(bench.planner.outcomes) == 2)
            assert bench.planner.clouds[i] is not None
            # A rejection changes nothing the kf publishes: the next decision comes at once.
            if bench.planner.state == 'complete':
                return
            assert h.wait_until(executor, bench.probe, lambda: len(bench.probe.goals) == 3)
            _arrive(bench, executor, 2, 3)
            bench.send_kf_status(bench.observed[-1], 'rejected', seconds_to_stamp(5.0))
            assert h.wait_until(executor, bench.probe, lambda: len(bench.planner.outcomes) == 3)
            assert bench.planner.outcomes == [True, False, False]


@pytest.mark.parametrize('sensor_result, estimate, measured', [
    ('hit', True, True), ('hit', False, False), ('miss', True, False), (None, False, False)])
def test_without_the_kf_status_the_timeout_falls_back_on_the_sensor(small, sensor_result,
                                                                    estimate, measured):
    """A lost kf status: a sensor hit and a new estimate are a measurement, else a miss."""
    mission_path, policy = small
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, mission_path, policy, planner_params=[
            Parameter('observe_timeout_s', value=0.5)])
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            _arrive(bench, executor, 0, 1)
            name = bench.observed[-1]
            if sensor_result:
                bench.send_status('stereo_sensor', name, sensor_result, '3.0')
            if estimate:
                h.spin_for(executor, bench.probe, 0.05)
                bench.send_estimate(name, (0.0, 0.0), np.eye(2), sec=3.0)
            assert h.wait_until(executor, bench.probe, lambda: bench.planner.outcomes)
            assert bench.planner.outcomes == [measured]
