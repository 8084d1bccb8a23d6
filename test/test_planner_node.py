"""
The planner node (``nodes/planner_node.py``): policy files, inputs and parameters.

Every kind of bad policy file (conftest ``bad_policy``) fails the node's configure, in-process
and as the ``planner_node`` console script (autostart), before it publishes anything, and
leaves it up and unconfigured (the lifecycle transitions: ``test_planner_node_lifecycle.py``);
non-finite, wrong-frame or stale robot poses and bad or older estimates or belief clouds
publish no goal and say why on ``diagnostics``; after a miss of a searched target the next
goal is the search view of the kf's cloud, taken only once the kf's estimate and cloud of
that event are in; bad parameter updates are refused; a sensor without a pose costs no
misses; a late-joining subscriber gets the latched outputs. Each test runs the node with a
probe playing robot_sim and kf (or the real nodes) in a fresh rclpy Context,
or the console script as a child process in a ROS domain of its own; waits are futures
with deadlines; DDS stays on this host (``conftest.py``).
"""

import math
import signal

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    cloud_to_numpy, pose2d_to_pose_stamped, pose_stamped_to_pose2d,
)
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from activeloc_ros.nodes.planner_node import PlannerNode
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from activeloc_ros.solver.policy_file import PolicyFileError
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import mission_harness as h
from nav_msgs.msg import Path
import numpy as np
from planner_bench import good_pose, PlannerBench
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

pytestmark = pytest.mark.ros

NAN, INF = math.nan, math.inf


# --- policy files ----------------------------------------------------------------------------
def test_planner_node_fails_configure_for_a_bad_policy_file_before_publishing(bad_policy):
    mission_path, policy_path, words = bad_policy
    message = h.planner_error(mission_path, policy_path)
    assert isinstance(PolicyFileError(message), ValueError)
    assert policy_path in message and words in message, message


def test_planner_console_script_stays_unconfigured_for_every_bad_policy_file(
        tmp_path, every_bad_policy):
    """Autostart with a bad file: the failure logged, the node up and unconfigured, exit 0."""
    cases = every_bad_policy
    with h.claimed_domain() as domain, h.children() as procs, \
            h.fresh_context(domain_id=domain) as ctx:
        for k, (case, (mission_path, policy_path, _)) in enumerate(cases.items()):
            args = h.ros_args(mission=mission_path, policy_file=policy_path)
            procs.append(h.Child('planner_node', args + ['-r', f'__ns:=/case{k}'], domain,
                                 tmp_path, tag=case))
        client = Node('lifecycle_client', context=ctx)
        with h.spinning(ctx, client) as executor:
            for k, child in enumerate(procs):
                _, policy_path, words = cases[child.tag]
                assert h.wait_until(executor, client, lambda: 'configure failed' in
                                    child.stderr(), timeout=90.0), (child.tag, child.stderr())
                stderr = child.stderr()
                assert words in stderr and policy_path in stderr, (child.tag, stderr)
                assert child.process.poll() is None, (child.tag, stderr)
                state = h.lifecycle_get(executor, client, f'/case{k}/planner')
                assert state == 'unconfigured', (child.tag, state)
        codes = {child.tag: child.stop(signal.SIGINT) for child in procs}
    for child in procs:
        stderr = child.stderr()
        assert codes[child.tag] == 0, (child.tag, codes[child.tag], stderr)
        assert 'Traceback' not in stderr, (child.tag, stderr)


# --- untrusted inputs ------------------------------------------------------------------------
def _pose_with(**fields):
    msg = good_pose()
    for name, value in fields.items():
        obj, attr = name.split('__')
        setattr(getattr(msg.pose, obj), attr, value)
    return msg


BAD_POSES = [
    ('nan_x', _pose_with(position__x=NAN), 'position.x must be finite'),
    ('inf_y', _pose_with(position__y=-INF), 'position.y must be finite'),
    ('nan_quaternion', _pose_with(orientation__z=NAN), 'quaternion.z must be finite'),
    ('zero_quaternion', _pose_with(orientation__w=0.0, orientation__z=0.0), 'non-zero'),
    ('wrong_frame', pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'odom'),
     "frame_id must be 'map', got 'odom'"),
]


@pytest.mark.parametrize('msg, words', [c[1:] for c in BAD_POSES],
                         ids=[c[0] for c in BAD_POSES])
def test_planner_publishes_no_goal_for_a_bad_robot_pose(small, msg, words):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.send_priors()
            bench.pose = msg
            assert h.wait_until(executor, bench.probe, lambda: any(
                words in v['reason'] for v in bench.inputs())), bench.inputs()[-1:]
            h.spin_for(executor, bench.probe, 0.3)
            assert not bench.probe.goals
            assert bench.planner.pose is None
            values = bench.inputs()[-1]
            assert values['input'] == 'robot_pose' and int(values['rejected_total']) >= 1
            assert bench.reasons()[-1] == 'waiting for robot_pose'
            # A valid pose unblocks it: the refusal was the input's fault.
            bench.pose = good_pose()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)


def test_planner_publishes_no_goal_while_the_robot_pose_is_stale(small):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small, planner_params=[
            Parameter('stale_timeout_s', value=0.3)])
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            assert h.wait_until(executor, bench.probe, lambda: bench.planner.pose is not None)
            bench.pose = None  # the robot goes silent
            h.spin_for(executor, bench.probe, 0.5)
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: any(
                r.startswith('robot_pose is stale') for r in bench.reasons())), bench.reasons()
            stale = [(s, v) for s, v in bench.probe.named('planner')
                     if v['reason'].startswith('robot_pose is stale')]
            assert stale[-1][0].level == DiagnosticStatus.WARN
            h.spin_for(executor, bench.probe, 0.2)
            assert not bench.probe.goals
            bench.pose = good_pose()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)


BAD_ESTIMATES = [
    ('nan_x', {'x': (NAN, 0.0), 'P': 4.0 * np.eye(2)}, 'position.x must be finite'),
    ('inf_covariance', {'x': (0.0, 0.0), 'P': [[INF, 0.0], [0.0, 4.0]]},
     'covariance[0] (xx) must be finite'),
    ('non_pd_covariance', {'x': (0.0, 0.0), 'P': [[1.0, 2.0], [2.0, 1.0]]},
     'must be positive definite'),
    ('zero_covariance', {'x': (0.0, 0.0), 'P': np.zeros((2, 2))}, 'must be positive definite'),
]


@pytest.mark.parametrize('fields, words', [c[1:] for c in BAD_ESTIMATES],
                         ids=[c[0] for c in BAD_ESTIMATES])
def test_planner_publishes_no_goal_for_a_bad_estimate(small, fields, words):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            bench.send_priors(skip=('a',))
            bench.send_cloud('a')
            bench.send_estimate('a', **fields)
            assert h.wait_until(executor, bench.probe, lambda: any(
                words in v['reason'] for v in bench.inputs())), bench.inputs()[-1:]
            assert bench.inputs()[-1]['input'] == 'estimate of a'
            h.spin_for(executor, bench.probe, 0.3)
            assert not bench.probe.goals
            assert bench.planner.estimates[0] is None
            assert 'waiting for estimates of a' in bench.reasons()
            bench.send_estimate('a', (0.0, 0.0), 4.0 * np.eye(2), sec=2)
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)


def test_planner_refuses_an_estimate_older_than_the_last_one(small):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.send_estimate('a', (0.5, 0.5), 4.0 * np.eye(2), sec=100)
            assert h.wait_until(executor, bench.probe,
                                lambda: bench.planner.estimates[0] is not None)
            bench.send_estimate('a', (9.0, 9.0), np.eye(2), sec=50)
            assert h.wait_until(executor, bench.probe, lambda: any(
                'older than the last one' in v['reason'] for v in bench.inputs()))
            np.testing.assert_array_equal(bench.planner.estimates[0][0], [0.5, 0.5])
            assert not bench.probe.goals


# --- parameters ------------------------------------------------------------------------------
PLANNER_REFUSED = [
    ('goal_tolerance_m', 0.0), ('goal_tolerance_m', -1.0), ('goal_tolerance_m', 11.0),
    ('goal_tolerance_m', NAN), ('goal_tolerance_m', INF), ('goal_tolerance_m', 'far'),
    ('observe_timeout_s', 0.0), ('observe_timeout_s', 601.0), ('observe_timeout_s', NAN),
    ('observe_timeout_s', -INF), ('stale_timeout_s', 0.0), ('stale_timeout_s', NAN),
    ('stale_timeout_s', 4000.0), ('mission', 'hex10'), ('policy_file', 'other.npz'),
    ('planner', 'greedy'), ('seed', 3), ('tick_hz', 10.0), ('noise_mode', 'pixel'),
    ('dropout', 0.5), ('yaw_tolerance_rad', 0.0), ('yaw_tolerance_rad', 4.0),
    ('yaw_tolerance_rad', NAN), ('goal_stall_s', 0.0), ('goal_stall_s', INF),
    ('max_goal_attempts', 0), ('max_goal_attempts', 2.5), ('autostart', False),
    ('robot_pose_type', 'Odometry'), ('camera_mount', [0.1, 0.0, 0.0]),
    ('pose_stddev', [0.1, -0.1, 0.0]),
]
PLANNER_READ_ONLY = ('mission', 'policy_file', 'planner', 'seed', 'tick_hz', 'noise_mode',
                     'dropout', 'autostart', 'robot_pose_type', 'camera_mount')
KF_REFUSED = [
    ('max_future_s', -1.0), ('max_future_s', NAN), ('max_future_s', 2e6),
    ('max_consecutive_rejections', 3), ('gate_probability', NAN), ('noise_mode', 'pixel'),
    ('dropout', 0.5), ('seed', 3),
]


def test_planner_and_kf_refuse_bad_parameter_updates(small, refused):
    mission_path, policy = small
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, mission_path, policy)
        kf = KalmanFilterNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path)])
        try:
            for name, value in PLANNER_REFUSED:
                reason = refused(bench.planner, name, value).reason
                if name in PLANNER_READ_ONLY:
                    assert 'read-only' in reason, (name, reason)
            for name, value in KF_REFUSED:
                refused(kf, name, value)
            # Valid updates go through.
            for node, name, value in [(bench.planner, 'goal_tolerance_m', 0.1),
                                      (bench.planner, 'yaw_tolerance_rad', 0.1),
                                      (bench.planner, 'goal_stall_s', 5.0),
                                      (bench.planner, 'max_goal_attempts', 2),
                                      (bench.planner, 'pose_stddev', [0.1, 0.1, 0.01]),
                                      (bench.planner, 'observe_timeout_s', 2.0),
                                      (kf, 'max_future_s', 0.5)]:
                assert node.set_parameters([Parameter(name, value=value)])[0].successful
                assert node.get_parameter(name).value == value
        finally:
            kf.destroy_node()
            bench.probe.destroy_node()
            bench.planner.destroy_node()


# --- a sensor that has no robot pose yet -----------------------------------------------------
def test_a_sensor_without_a_robot_pose_costs_no_misses(small):
    """The sensor answers 'no robot pose' at first: the planner asks again, no miss."""
    mission_path, policy = small
    expected, expected_decisions, _ = h.run_in_process(mission_path, policy, seed=2)
    with h.fresh_context() as ctx:
        mission = Parameter('mission', value=mission_path)
        plan = PlannerNode(policy=policy, context=ctx, parameter_overrides=[mission],
                           cli_args=['--ros-args', '-r', 'robot_pose:=planner_pose'])
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            mission, Parameter('seed', value=2)],
            cli_args=['--ros-args', '-r', 'robot_pose:=sensor_pose'])
        # The kf matches each measurement with the pose the sensor took it from; its
        # samples are seeded as in the in-process run (seed 2).
        kf = KalmanFilterNode(context=ctx, parameter_overrides=[
            mission, Parameter('seed', value=2)],
            cli_args=['--ros-args', '-r', 'robot_pose:=sensor_pose'])
        probe = h.make_probe(ctx)
        to_planner = probe.create_publisher(PoseStamped, 'planner_pose', interface.ROBOT_POSE_QOS)
        to_sensor = probe.create_publisher(PoseStamped, 'sensor_pose', interface.ROBOT_POSE_QOS)
        start = h.SMALL_MISSION['robot']['start']
        state = {'pose': pose2d_to_pose_stamped(start, 0.0, None, 'map'), 'sensor': False}

        def errors():
            return [v for _, v in probe.named('stereo_sensor') if v['reason'] == 'no robot pose']

        def robot():
            # An ideal robot: at each goal at once. The sensor gets poses only after it has
            # refused twice, and then always before the planner does.
            if probe.goals:
                position, yaw = pose_stamped_to_pose2d(probe.goals[-1])
                state['pose'] = pose2d_to_pose_stamped(position, yaw, h.now_stamp(probe), 'map')
            state['sensor'] = state['sensor'] or len(errors()) >= 2
            if state['sensor']:
                to_sensor.publish(state['pose'])
            to_planner.publish(state['pose'])

        probe.create_timer(0.01, robot)
        with h.spinning(ctx, plan, sensor, kf, probe) as executor:
            executor.spin_until_future_complete(plan.done, timeout_sec=30.0)
            assert plan.done.done()
            assert len(errors()) >= 2
            result = h.mission_result(load_mission(mission_path), [None, sensor, kf, plan],
                                      seed=2)
        assert sum(t.misses for t in result.targets) == sum(
            t.misses for t in expected.targets)
        assert plan.decisions == expected_decisions
        for got, want in zip(result.targets, expected.targets):
            assert got.status == want.status == 'localized'
            np.testing.assert_allclose(got.final_estimate, want.final_estimate, rtol=0,
                                       atol=1e-12)


# --- late joiners ----------------------------------------------------------------------------
def test_late_joining_subscriber_gets_latched_goal_estimates_and_beliefs(small):
    mission_path, policy = small
    with h.fresh_context() as ctx:
        nodes = h.build_nodes(ctx, mission_path, policy, seed=1)
        _, _, kf, plan = nodes
        with h.spinning(ctx, *nodes) as executor:
            executor.spin_until_future_complete(plan.done, timeout_sec=30.0)
            assert plan.done.done()
            late = h.make_probe(ctx, name='late_joiner')
            paths, markers = [], []
            clouds = {name: [] for name in h.NAMES}
            for name in h.NAMES:
                late.create_subscription(PointCloud2, interface.belief_topic(name),
                                         clouds[name].append, interface.BELIEF_QOS)
            late.create_subscription(Path, interface.PLANNER_PATH_TOPIC, paths.append,
                                     interface.PLANNER_PATH_QOS)
            late.create_subscription(MarkerArray, interface.PLANNER_MARKERS_TOPIC, markers.append,
                                     interface.PLANNER_MARKERS_QOS)
            executor.add_node(late)
            try:
                assert h.wait_until(executor, late, lambda: late.goals and paths and markers
                                    and all(late.estimates[n] and clouds[n] for n in h.NAMES))
                # Exactly the latest of each (depth 1), not the history.
                assert len(late.goals) == 1
                position, yaw = pose_stamped_to_pose2d(late.goals[0])
                np.testing.assert_array_equal(position, plan.goal.position)
                assert math.isclose(yaw, plan.goal.heading, abs_tol=1e-12)
                for name in h.NAMES:
                    assert len(late.estimates[name]) == 1
                    x, P = h.estimate_of(late.estimates[name][0])
                    np.testing.assert_array_equal(x, kf.filters[name].x)
                    np.testing.assert_array_equal(P, kf.filters[name].P)
                    # The last cloud: the empty one of the hand-over (both were localized).
                    assert len(clouds[name]) == 1 and cloud_to_numpy(clouds[name][0]) is None
                    assert kf.filters[name].phase == 'filter'
                assert markers[0].markers
            finally:
                executor.remove_node(late)
                late.destroy_node()
