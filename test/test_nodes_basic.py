"""
In-process tests of the robot_sim, stereo_sensor and kf nodes.

Each test builds a fresh rclpy Context in a ROS domain claimed for it
(``mission_harness.fresh_context``), its nodes and one SingleThreadedExecutor on it, and
waits on futures completed by callbacks (subscriptions, or a probe timer re-checking a
condition) with ``spin_until_future_complete``: no sleeps. DDS stays on this host
(``conftest.py``).
"""

import math
import pathlib

from activeloc_ros.estimation.kalman import kf_update
from activeloc_ros.estimation.stereo import heading_towards
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    numpy_to_pose_cov, pose2d_to_pose_stamped, pose_cov_to_numpy, pose_stamped_to_pose2d,
    stamp_to_seconds, status_values,
)
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from activeloc_ros.nodes.robot_sim_node import RobotSimNode
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import mission_harness
import numpy as np
import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from std_msgs.msg import String
import yaml

pytestmark = pytest.mark.ros

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
TIMEOUT = 5.0

# Small mission: t0 is 7.2 m from the goal used below, t1 has no true position.
TRUE_T0 = np.array([1.0, 2.0])
MISSION = {
    'name': 'nodes_basic',
    'robot': {'start': [10.0, 0.0], 'start_yaw': 0.0, 'max_speed_mps': 2.0},
    'targets': [
        {'name': 't0', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]],
         'true_position': TRUE_T0.tolist()},
        {'name': 't1', 'prior_mean': [60.0, 0.0], 'prior_cov': [[50.0, 5.0], [5.0, 40.0]]},
    ],
}


@pytest.fixture
def mission_path(tmp_path):
    path = tmp_path / 'nodes_basic.yaml'
    path.write_text(yaml.safe_dump(MISSION), encoding='utf-8')
    load_mission(str(path))  # the file must be a valid mission
    return str(path)


@pytest.fixture
def context():
    with mission_harness.fresh_context() as ctx:  # a ROS domain claimed for this test
        yield ctx


class Probe(Node):
    """Test node: records what the nodes under test publish and publishes their inputs."""

    def __init__(self, ctx, targets=('t0',), namespace=None):
        super().__init__('probe', context=ctx, namespace=namespace)
        self.poses = []
        self.estimates = {name: [] for name in targets}
        self.measurements = {name: [] for name in targets}
        self.statuses = []
        self.create_subscription(PoseStamped, interface.ROBOT_POSE_TOPIC, self.poses.append,
                                 interface.ROBOT_POSE_QOS)
        self.create_subscription(DiagnosticArray, interface.DIAGNOSTICS_TOPIC,
                                 lambda msg: self.statuses.extend(msg.status),
                                 interface.DIAGNOSTICS_QOS)
        for name in targets:
            self.create_subscription(PoseWithCovarianceStamped, interface.estimate_topic(name),
                                     self.estimates[name].append, interface.ESTIMATE_QOS)
            self.create_subscription(PoseWithCovarianceStamped, interface.measurement_topic(name),
                                     self.measurements[name].append, interface.MEASUREMENT_QOS)
        self.goal_pub = self.create_publisher(PoseStamped, interface.GOAL_POSE_TOPIC,
                                              interface.GOAL_POSE_QOS)
        self.observe_pub = self.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                                 interface.OBSERVE_TARGET_QOS)
        self.measurement_pubs = {
            name: self.create_publisher(PoseWithCovarianceStamped,
                                        interface.measurement_topic(name),
                                        interface.MEASUREMENT_QOS)
            for name in targets}

    def named(self, name):
        """Return the recorded statuses called `name`, as (status, values dict) pairs."""
        return [(s, status_values(s)) for s in self.statuses if s.name == name]

    def wait_until(self, executor, predicate, timeout=TIMEOUT):
        """Spin until predicate() holds (checked by a 100 Hz timer); return whether it did."""
        return mission_harness.wait_until(executor, self, predicate, timeout)


def _endpoints(probe, executor, topic, expected, kind):
    """Poll the graph until every (node name, kind) in `expected` shows up on `topic`."""
    query = (probe.get_publishers_info_by_topic if kind == 'pub'
             else probe.get_subscriptions_info_by_topic)
    found = {}

    def complete():
        found.clear()
        found.update({info.node_name: info for info in query(topic)})
        return set(expected) <= set(found)

    assert probe.wait_until(executor, complete), \
        f'{kind} of {topic}: expected {sorted(expected)}, found {sorted(found)}'
    return found


def _own_depths(node):
    """Return {(kind, fully qualified topic): depth} for the node's own endpoints."""
    depths = {('pub', p.topic_name): p.qos_profile.depth for p in node.publishers}
    depths.update({('sub', s.topic_name): s.qos_profile.depth for s in node.subscriptions})
    return depths


# (a) --------------------------------------------------------------------------------------
def test_topic_types_and_qos_in_a_namespace(context, mission_path):
    params = [Parameter('mission', value=mission_path)]
    ns = '/test_ns'
    robot = RobotSimNode(context=context, namespace=ns, parameter_overrides=params)
    sensor = StereoSensorNode(context=context, namespace=ns, parameter_overrides=params)
    kf = KalmanFilterNode(context=context, namespace=ns, parameter_overrides=params)
    probe = Probe(context, namespace=ns)
    reliable = ReliabilityPolicy.RELIABLE
    volatile, latched = DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL
    # topic, kind, node -> (type, reliability, durability, depth)
    table = [
        ('robot_pose', 'pub', robot, 'geometry_msgs/msg/PoseStamped', reliable, volatile, 10),
        ('robot_pose', 'sub', sensor, 'geometry_msgs/msg/PoseStamped', reliable, volatile, 10),
        ('goal_pose', 'sub', robot, 'geometry_msgs/msg/PoseStamped', reliable, latched, 1),
        ('observe_target', 'sub', sensor, 'std_msgs/msg/String', reliable, volatile, 10),
        ('targets/t0/measurement', 'pub', sensor,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, volatile, 10),
        ('targets/t1/measurement', 'sub', kf,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, volatile, 10),
        ('targets/t0/estimate', 'pub', kf,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, latched, 1),
        ('targets/t1/estimate', 'pub', kf,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, latched, 1),
        ('diagnostics', 'pub', robot, 'diagnostic_msgs/msg/DiagnosticArray', reliable,
         volatile, 10),
        ('diagnostics', 'pub', sensor, 'diagnostic_msgs/msg/DiagnosticArray', reliable,
         volatile, 10),
        ('diagnostics', 'pub', kf, 'diagnostic_msgs/msg/DiagnosticArray', reliable,
         volatile, 10),
    ]
    with mission_harness.spinning(context, robot, sensor, kf, probe) as executor:
        for topic, kind, node, type_name, reliability, durability, depth in table:
            info = _endpoints(probe, executor, topic, [node.get_name()], kind)
            endpoint = info[node.get_name()]
            where = f'{kind} {topic} of {node.get_name()}'
            assert endpoint.node_namespace == ns, where
            assert endpoint.topic_type == type_name, where
            assert endpoint.qos_profile.reliability == reliability, where
            assert endpoint.qos_profile.durability == durability, where
            # Discovery does not carry the history depth: read it from the node itself.
            assert _own_depths(node)[(kind, f'{ns}/{topic}')] == depth, where
        names = dict(probe.get_topic_names_and_types())
        assert names[f'{ns}/robot_pose'] == ['geometry_msgs/msg/PoseStamped']
        assert not any(n.startswith('/robot_pose') for n in names), 'names must be relative'


# (b) --------------------------------------------------------------------------------------
def test_goal_observe_measure_estimate_round_trip(context, mission_path):
    params = [Parameter('mission', value=mission_path)]
    robot = RobotSimNode(context=context, parameter_overrides=params + [
        Parameter('time_scale', value=1000.0), Parameter('publish_rate_hz', value=50.0)])
    sensor = StereoSensorNode(context=context, parameter_overrides=params + [
        Parameter('seed', value=7)])
    kf = KalmanFilterNode(context=context, parameter_overrides=params)
    probe = Probe(context)
    with mission_harness.spinning(context, robot, sensor, kf, probe) as executor:
        assert probe.wait_until(executor, lambda: probe.estimates['t0']), 'no prior estimate'
        prior_x, prior_P = pose_cov_to_numpy(probe.estimates['t0'][-1])
        np.testing.assert_array_equal(prior_x, [0.0, 0.0])
        np.testing.assert_array_equal(prior_P, 100.0 * np.eye(2))
        # Several poses, so the sensor (same executor) has one too.
        assert probe.wait_until(executor, lambda: len(probe.poses) >= 3), 'no robot_pose'
        assert probe.wait_until(executor, lambda: probe.observe_pub.get_subscription_count())

        def results():
            return [v for _, v in probe.named('stereo_sensor')]

        # Unknown name, then t0 from the start pose, facing away from it: nothing measured.
        probe.observe_pub.publish(String(data='nope'))
        probe.observe_pub.publish(String(data='t0'))
        assert probe.wait_until(executor, lambda: len(results()) >= 2)
        unknown, away = results()[:2]
        assert (unknown['target'], unknown['result'], unknown['reason']) == (
            'nope', 'error', 'unknown target')
        assert (away['target'], away['result'], away['reason']) == ('t0', 'miss', 'not visible')
        assert (unknown['observation'], away['observation']) == ('1', '2')
        assert not probe.measurements['t0']

        # Drive to a view 7.2 m from t0, facing it.
        goal = np.array([7.0, 6.0])
        goal_yaw = heading_towards(goal, TRUE_T0)
        probe.goal_pub.publish(pose2d_to_pose_stamped(goal, goal_yaw, None, 'map'))

        def at_goal(msg):
            position, yaw = pose_stamped_to_pose2d(msg)
            return np.allclose(position, goal, atol=1e-9) and abs(yaw - goal_yaw) < 1e-9

        # Several poses at the goal, so the sensor (same executor) has one too.
        assert probe.wait_until(executor, lambda: sum(map(at_goal, probe.poses)) >= 3)
        reached = [v for _, v in probe.named('robot_sim') if v['event'] == 'goal_reached']
        assert len(reached) == 1

        probe.observe_pub.publish(String(data='t0'))
        assert probe.wait_until(
            executor, lambda: len(results()) >= 3 and len(probe.estimates['t0']) >= 2)
        hit = results()[2]
        assert (hit['target'], hit['result'], hit['reason']) == ('t0', 'hit', '')
        assert len(probe.measurements['t0']) == 1
        measurement = probe.measurements['t0'][0]
        assert measurement.header.frame_id == 'map'
        y, Q = pose_cov_to_numpy(measurement)
        assert np.linalg.norm(y - TRUE_T0) < 10.0  # depth sigma ~2 m here
        estimate = probe.estimates['t0'][-1]
        assert estimate.header.frame_id == 'map'
        assert estimate.header.stamp == measurement.header.stamp
        assert float(hit['stamp']) == stamp_to_seconds(measurement.header.stamp)
        x, P = pose_cov_to_numpy(estimate)
        assert np.trace(P) < np.trace(prior_P)
        x_ref, P_ref = kf_update(prior_x, prior_P, y, Q)
        np.testing.assert_allclose(x, x_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(P, P_ref, rtol=1e-12, atol=1e-12)
        assert probe.wait_until(executor, lambda: probe.named('kf'))
        fused = probe.named('kf')[-1][1]
        assert (fused['target'], fused['result'], fused['fused'], fused['rejected']) == (
            't0', 'fused', '1', '0')


# (c) --------------------------------------------------------------------------------------
def test_kf_rejects_bad_measurements_and_keeps_working(context, mission_path):
    kf = KalmanFilterNode(context=context,
                          parameter_overrides=[Parameter('mission', value=mission_path)])
    probe = Probe(context)
    pub = probe.measurement_pubs['t0']
    with mission_harness.spinning(context, kf, probe) as executor:
        assert probe.wait_until(executor, lambda: probe.estimates['t0'])
        assert probe.wait_until(executor, lambda: pub.get_subscription_count() >= 1)
        prior = probe.estimates['t0'][-1]

        nan_y = numpy_to_pose_cov([0.0, 0.0], np.eye(2))
        nan_y.pose.pose.position.x = float('nan')
        non_pd = numpy_to_pose_cov([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]])
        nan_cov = numpy_to_pose_cov([0.0, 0.0], np.eye(2))
        cov = list(nan_cov.pose.covariance)
        cov[7] = float('inf')
        nan_cov.pose.covariance = cov
        asymmetric = numpy_to_pose_cov([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]])
        wrong_frame = numpy_to_pose_cov([0.0, 0.0], np.eye(2), frame_id='odom')
        outlier = numpy_to_pose_cov([1000.0, 0.0], np.eye(2))
        bad = [(nan_y, 'non_finite'), (non_pd, 'covariance'), (nan_cov, 'non_finite'),
               (asymmetric, 'covariance'), (wrong_frame, 'frame_id'), (outlier, 'gate')]
        for msg, _ in bad:
            pub.publish(msg)
        assert probe.wait_until(executor, lambda: len(probe.named('kf')) >= len(bad))
        for k, ((status, values), (_, category)) in enumerate(zip(probe.named('kf'), bad)):
            assert status.level == DiagnosticStatus.WARN
            assert values['result'] == 'rejected' and values['category'] == category, values
            assert values['rejected'] == str(k + 1) and values['fused'] == '0'
            assert values['reason'] and values['last_reason'] == values['reason']
            assert float(values['trace']) == 200.0
        assert len(probe.estimates['t0']) == 1, 'a rejection must not publish an estimate'

        good = numpy_to_pose_cov([0.5, -0.5], np.eye(2))
        good.header.stamp.sec = 42
        pub.publish(good)
        assert probe.wait_until(executor, lambda: len(probe.estimates['t0']) == 2)
        x, P = pose_cov_to_numpy(probe.estimates['t0'][-1])
        x_ref, P_ref = kf_update(*pose_cov_to_numpy(prior), [0.5, -0.5], np.eye(2))
        np.testing.assert_allclose(x, x_ref, rtol=1e-12)
        np.testing.assert_allclose(P, P_ref, rtol=1e-12)
        assert probe.estimates['t0'][-1].header.stamp.sec == 42
        assert probe.wait_until(executor, lambda: len(probe.named('kf')) == len(bad) + 1)
        status, values = probe.named('kf')[-1]
        assert status.level == DiagnosticStatus.OK
        assert (values['result'], values['fused'], values['rejected']) == ('fused', '1', '6')
        assert values['last_reason'].startswith('outside gate')


# (d) --------------------------------------------------------------------------------------
def _refused(node, name, value):
    before = node.get_parameter(name).value
    [result] = node.set_parameters([Parameter(name, value=value)])
    assert not result.successful, f'{name} = {value!r} was accepted'
    assert result.reason
    assert node.get_parameter(name).value == before
    return result


def test_bad_parameter_updates_are_refused(context, mission_path):
    params = [Parameter('mission', value=mission_path)]
    robot = RobotSimNode(context=context, parameter_overrides=params)
    sensor = StereoSensorNode(context=context, parameter_overrides=params)
    kf = KalmanFilterNode(context=context, parameter_overrides=params)
    probe = Probe(context)
    with mission_harness.spinning(context, robot, sensor, kf, probe) as executor:
        for name, value in [('time_scale', 0.0), ('time_scale', 2e4), ('max_speed_mps', 0.0),
                            ('max_speed_mps', -1.0), ('publish_rate_hz', 5.0),
                            ('frame_id', 'odom'), ('mission', 'hex10'),
                            ('start', [0.0, 0.0, 0.0])]:
            _refused(robot, name, value)
        assert 'read-only' in _refused(robot, 'mission', 'paper_single').reason
        for name, value in [('noise_mode', 'banana'), ('noise_mode', ''), ('dropout', 1.5),
                            ('dropout', -0.1), ('seed', 3), ('mission', 'hex10')]:
            _refused(sensor, name, value)
        for name, value in [('gate_probability', 1.0), ('gate_probability', 0.0),
                            ('gate_probability', 1.5), ('mission', 'hex10')]:
            _refused(kf, name, value)
        # Valid updates go through and take effect.
        assert robot.set_parameters([Parameter('time_scale', value=50.0)])[0].successful
        assert sensor.set_parameters([Parameter('noise_mode', value='pixel')])[0].successful
        assert kf.set_parameters([Parameter('gate_enabled', value=False)])[0].successful
        assert all(f.gate is None for f in kf.filters.values())

        # The same refusal through the parameter service, as `ros2 param set` would see it.
        client = AsyncParameterClient(probe, 'robot_sim')
        assert probe.wait_until(executor, client.services_are_ready)
        future = client.set_parameters([Parameter('time_scale', value=0.0)])
        executor.spin_until_future_complete(future, timeout_sec=TIMEOUT)
        assert future.done()
        [result] = future.result().results
        assert not result.successful
        assert robot.get_parameter('time_scale').value == 50.0


def test_invalid_initial_parameters_fail_loudly(context, mission_path):
    with pytest.raises(InvalidParameterValueException):
        StereoSensorNode(context=context, parameter_overrides=[
            Parameter('mission', value=mission_path), Parameter('noise_mode', value='sobel')])
    with pytest.raises(ValueError, match='start'):
        RobotSimNode(context=context, parameter_overrides=[
            Parameter('mission', value=mission_path),
            Parameter('start', value=[0.0, float('nan'), 0.0])])


def test_nodes_yaml_params_file_loads(context):
    params_file = REPO_ROOT / 'config' / 'nodes.yaml'
    settings = yaml.safe_load(params_file.read_text(encoding='utf-8'))
    cli = ['--ros-args', '--params-file', str(params_file)]
    nodes = []
    try:
        for cls in (RobotSimNode, StereoSensorNode, KalmanFilterNode):
            node = cls(context=context, cli_args=cli)
            nodes.append(node)
            for name, value in settings[node.get_name()]['ros__parameters'].items():
                assert node.get_parameter(name).value == value, (node.get_name(), name)
        robot = nodes[0]
        hex10 = load_mission('hex10')
        assert robot.get_parameter('max_speed_mps').value == hex10.robot.max_speed_mps
        start = robot.get_parameter('start').value
        assert list(start) == [*hex10.robot.start.tolist(), hex10.robot.start_yaw]
        assert math.isclose(nodes[2].filters['t0'].gate, 13.815510557964274)
    finally:
        for node in nodes:
            node.destroy_node()


def test_robot_sim_rejects_bad_goals_and_keeps_the_old_one(context, mission_path):
    robot = RobotSimNode(context=context, parameter_overrides=[
        Parameter('mission', value=mission_path), Parameter('time_scale', value=1000.0),
        Parameter('publish_rate_hz', value=50.0)])
    probe = Probe(context)
    with mission_harness.spinning(context, robot, probe) as executor:
        goal = np.array([4.0, -3.0])
        probe.goal_pub.publish(pose2d_to_pose_stamped(goal, 0.5, None, 'map'))

        def events():
            return [v for _, v in probe.named('robot_sim')]

        assert probe.wait_until(executor, lambda: len(events()) >= 2)
        assert [e['event'] for e in events()] == ['goal_accepted', 'goal_reached']
        # goal_pose keeps only the latest goal (depth 1): send one at a time.
        probe.goal_pub.publish(pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'odom'))
        assert probe.wait_until(executor, lambda: len(events()) >= 3)
        non_finite = pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'map')
        non_finite.pose.position.x = float('nan')
        probe.goal_pub.publish(non_finite)
        assert probe.wait_until(executor, lambda: len(events()) >= 4)
        rejected = events()[2:]
        assert [e['event'] for e in rejected] == ['goal_rejected', 'goal_rejected']
        assert 'odom' in rejected[0]['reason'] and rejected[0]['frame_id'] == 'odom'
        assert 'position.x must be finite' in rejected[1]['reason']
        count = len(probe.poses)
        assert probe.wait_until(executor, lambda: len(probe.poses) >= count + 3)
        for msg in probe.poses[count:]:
            position, yaw = pose_stamped_to_pose2d(msg)
            np.testing.assert_array_equal(position, goal)
            assert math.isclose(yaw, 0.5, rel_tol=1e-12)
            assert msg.header.frame_id == 'map'
