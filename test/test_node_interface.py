"""
The nodes' shared interface: topics and QoS, the sensing round trip, and parameters.

robot_sim, stereo_sensor and kf in a namespace publish and subscribe the topics of
``nodes/interface.py`` with their types and QoS; a goal, observation requests, a miss, the
measurement, the belief clouds and the estimates go round through them (the kf's beliefs
checked bit for bit against a TargetBelief fed the same); bad parameters are refused at run time
(also through the parameter service) and at start, in-process and from each console
script (exit 2, one line on stderr); ``config/params/nodes.yaml`` loads. In-process tests build
the nodes and a probe (conftest ``basic_probe``) in a fresh rclpy Context on one executor
and wait on futures with deadlines (no sleeps); console scripts run as child processes in
a ROS domain of their own; DDS stays on this host (``conftest.py``).
"""

import math

from activeloc_ros.estimation.kalman import chi2_gate
from activeloc_ros.estimation.stereo import heading_towards
from activeloc_ros.estimation.target_belief import belief_seed, TargetBelief
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    cloud_to_numpy, pose2d_to_pose_stamped, pose_cov_to_numpy, pose_stamped_to_pose2d,
    stamp_to_seconds, stamp_to_text,
)
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from activeloc_ros.nodes.robot_sim_node import RobotSimNode
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from geometry_msgs.msg import PoseStamped
import mission_harness as h
import numpy as np
import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
import yaml

pytestmark = pytest.mark.ros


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


# --- topics, types and QoS -------------------------------------------------------------------
def test_topic_types_and_qos_in_a_namespace(context, basic_mission, basic_probe):
    params = [Parameter('mission', value=basic_mission)]
    ns = '/test_ns'
    robot = RobotSimNode(context=context, namespace=ns, parameter_overrides=params)
    sensor = StereoSensorNode(context=context, namespace=ns, parameter_overrides=params)
    kf = KalmanFilterNode(context=context, namespace=ns, parameter_overrides=params)
    probe = basic_probe(context, namespace=ns)
    reliable = ReliabilityPolicy.RELIABLE
    volatile, latched = DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL
    # topic, kind, node -> (type, reliability, durability, depth)
    table = [
        ('robot_pose', 'pub', robot, 'geometry_msgs/msg/PoseStamped', reliable, volatile, 10),
        ('robot_pose', 'sub', sensor, 'geometry_msgs/msg/PoseStamped', reliable, volatile, 10),
        ('robot_pose', 'sub', kf, 'geometry_msgs/msg/PoseStamped', reliable, volatile, 10),
        ('goal_pose', 'sub', robot, 'geometry_msgs/msg/PoseStamped', reliable, latched, 1),
        ('observe_target', 'sub', sensor, 'std_msgs/msg/String', reliable, volatile, 10),
        ('targets/t0/measurement', 'pub', sensor,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, latched, 10),
        ('targets/t1/measurement', 'sub', kf,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, latched, 10),
        ('targets/t0/estimate', 'pub', kf,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, latched, 1),
        ('targets/t1/estimate', 'pub', kf,
         'geometry_msgs/msg/PoseWithCovarianceStamped', reliable, latched, 1),
        ('targets/t0/miss', 'pub', sensor, 'geometry_msgs/msg/PoseStamped', reliable,
         latched, 10),
        ('targets/t1/miss', 'sub', kf, 'geometry_msgs/msg/PoseStamped', reliable, latched,
         10),
        ('targets/t0/belief', 'pub', kf, 'sensor_msgs/msg/PointCloud2', reliable, latched, 1),
        ('targets/t1/belief', 'pub', kf, 'sensor_msgs/msg/PointCloud2', reliable, latched, 1),
        ('diagnostics', 'pub', robot, 'diagnostic_msgs/msg/DiagnosticArray', reliable,
         volatile, 10),
        ('diagnostics', 'pub', sensor, 'diagnostic_msgs/msg/DiagnosticArray', reliable,
         volatile, 10),
        ('diagnostics', 'pub', kf, 'diagnostic_msgs/msg/DiagnosticArray', reliable,
         volatile, 10),
    ]
    with h.spinning(context, robot, sensor, kf, probe) as executor:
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


# --- the round trip --------------------------------------------------------------------------
def test_goal_observe_measure_estimate_round_trip(context, basic_mission, basic_probe):
    mission = load_mission(basic_mission)
    truth_t0 = mission.targets[0].true_position
    params = [Parameter('mission', value=basic_mission)]
    robot = RobotSimNode(context=context, parameter_overrides=params + [
        Parameter('time_scale', value=1000.0), Parameter('publish_rate_hz', value=50.0)])
    sensor = StereoSensorNode(context=context, parameter_overrides=params + [
        Parameter('seed', value=7)])
    kf = KalmanFilterNode(context=context, parameter_overrides=params)
    probe = basic_probe(context)
    clouds, misses = [], []
    probe.create_subscription(PointCloud2, interface.belief_topic('t0'), clouds.append,
                              interface.BELIEF_QOS)
    probe.create_subscription(PoseStamped, interface.miss_topic('t0'), misses.append,
                              interface.MISS_QOS)
    # What the kf must hold: t0's prior (sigma 10 m) as samples, fed what the sensor saw.
    t0 = mission.targets[0]
    belief = TargetBelief(t0.prior_mean, t0.prior_cov, mission.sensor, 'gaussian', 'world',
                          chi2_gate(0.999), seed=belief_seed(0, 0))
    with h.spinning(context, robot, sensor, kf, probe) as executor:
        assert probe.wait_until(executor, lambda: probe.estimates['t0'] and clouds), \
            'no prior estimate or cloud'
        prior_x, prior_P = pose_cov_to_numpy(probe.estimates['t0'][-1])
        np.testing.assert_array_equal(prior_x, belief.x)
        np.testing.assert_array_equal(prior_P, belief.P)
        assert np.trace(prior_P) > 150.0  # the samples' moments: honestly wide
        samples, weights = cloud_to_numpy(clouds[-1])
        assert samples.tobytes() == belief.cloud()[0].tobytes()
        # Several poses, so the sensor (same executor) has one too.
        assert probe.wait_until(executor, lambda: len(probe.poses) >= 3), 'no robot_pose'
        assert probe.wait_until(executor, lambda: probe.observe_pub.get_subscription_count())

        def results():
            return [v for _, v in probe.named('stereo_sensor')]

        def kf_statuses():
            return [v for _, v in probe.named('kf')]

        # Unknown name, then t0 from the start pose, facing away from it: nothing measured,
        # and the miss (the rig pose of that picture) is fused as negative information.
        probe.observe_pub.publish(String(data='nope'))
        probe.observe_pub.publish(String(data='t0'))
        assert probe.wait_until(executor, lambda: len(results()) >= 2 and kf_statuses()
                                and len(clouds) >= 2 and len(probe.estimates['t0']) >= 2)
        unknown, away = results()[:2]
        assert (unknown['target'], unknown['result'], unknown['reason']) == (
            'nope', 'error', 'unknown target')
        assert (away['target'], away['result'], away['reason']) == ('t0', 'miss', 'not visible')
        assert (unknown['observation'], away['observation']) == ('1', '2')
        assert not probe.measurements['t0']
        [miss] = misses
        assert float(away['stamp']) == stamp_to_seconds(miss.header.stamp)
        negative = kf_statuses()[0]
        assert (negative['target'], negative['result'], negative['phase']) == (
            't0', 'negative', 'search')
        assert negative['stamp'] == stamp_to_text(miss.header.stamp)
        belief.miss(*pose_stamped_to_pose2d(miss))
        assert clouds[-1].header.stamp == probe.estimates['t0'][-1].header.stamp == \
            miss.header.stamp
        assert cloud_to_numpy(clouds[-1])[1].tobytes() == belief.cloud()[1].tobytes()

        # Drive to a view 7.2 m from t0, facing it.
        goal = np.array([7.0, 6.0])
        goal_yaw = heading_towards(goal, truth_t0)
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
            executor, lambda: len(results()) >= 3 and len(probe.estimates['t0']) >= 3)
        hit = results()[2]
        assert (hit['target'], hit['result'], hit['reason']) == ('t0', 'hit', '')
        assert len(probe.measurements['t0']) == 1 and len(misses) == 1
        measurement = probe.measurements['t0'][0]
        assert measurement.header.frame_id == 'map'
        y, Q = pose_cov_to_numpy(measurement)
        assert np.linalg.norm(y - truth_t0) < 10.0  # depth sigma ~2 m here
        estimate = probe.estimates['t0'][-1]
        assert estimate.header.frame_id == 'map'
        assert estimate.header.stamp == measurement.header.stamp
        assert float(hit['stamp']) == stamp_to_seconds(measurement.header.stamp)
        # The kf fused it with the robot_pose of its stamp: the pose at the goal.
        at = [m for m in probe.poses if m.header.stamp == measurement.header.stamp]
        assert at and at_goal(at[0])
        belief.detect(y, Q, *pose_stamped_to_pose2d(at[0]))
        x, P = pose_cov_to_numpy(estimate)
        assert np.trace(P) < np.trace(prior_P)
        np.testing.assert_array_equal(x, belief.x)
        np.testing.assert_array_equal(P, belief.P)
        assert probe.wait_until(executor, lambda: len(kf_statuses()) >= 2)
        fused = kf_statuses()[-1]
        assert (fused['target'], fused['result'], fused['fused'], fused['rejected'],
                fused['negative']) == ('t0', 'fused', '1', '0', '1')
        assert fused['phase'] == belief.phase


# --- parameters ------------------------------------------------------------------------------
def test_bad_parameter_updates_are_refused(context, basic_mission, basic_probe, refused):
    params = [Parameter('mission', value=basic_mission)]
    robot = RobotSimNode(context=context, parameter_overrides=params)
    sensor = StereoSensorNode(context=context, parameter_overrides=params)
    kf = KalmanFilterNode(context=context, parameter_overrides=params)
    probe = basic_probe(context)
    with h.spinning(context, robot, sensor, kf, probe) as executor:
        for name, value in [('time_scale', 0.0), ('time_scale', 2e4), ('max_speed_mps', 0.0),
                            ('max_speed_mps', -1.0), ('publish_rate_hz', 5.0),
                            ('frame_id', 'odom'), ('mission', 'hex10'),
                            ('start', [0.0, 0.0, 0.0])]:
            refused(robot, name, value)
        assert 'read-only' in refused(robot, 'mission', 'paper_single').reason
        for name, value in [('noise_mode', 'banana'), ('noise_mode', ''), ('dropout', 1.5),
                            ('dropout', -0.1), ('seed', 3), ('mission', 'hex10')]:
            refused(sensor, name, value)
        for name, value in [('gate_probability', 1.0), ('gate_probability', 0.0),
                            ('gate_probability', 1.5), ('mission', 'hex10')]:
            refused(kf, name, value)
        # The kf's detection model and seed are fixed for its beliefs' lifetime.
        for name, value in [('noise_mode', 'pixel'), ('dropout', 0.5), ('seed', 3)]:
            assert 'read-only' in refused(kf, name, value).reason, name
        # Valid updates go through and take effect.
        assert robot.set_parameters([Parameter('time_scale', value=50.0)])[0].successful
        assert sensor.set_parameters([Parameter('noise_mode', value='pixel')])[0].successful
        assert kf.set_parameters([Parameter('gate_enabled', value=False)])[0].successful
        assert all(f.gate is None for f in kf.filters.values())

        # The same refusal through the parameter service, as `ros2 param set` would see it.
        client = AsyncParameterClient(probe, 'robot_sim')
        assert probe.wait_until(executor, client.services_are_ready)
        future = client.set_parameters([Parameter('time_scale', value=0.0)])
        executor.spin_until_future_complete(future, timeout_sec=probe.TIMEOUT)
        assert future.done()
        [result] = future.result().results
        assert not result.successful
        assert robot.get_parameter('time_scale').value == 50.0


def test_invalid_initial_parameters_fail_loudly(context, basic_mission):
    with pytest.raises(InvalidParameterValueException):
        StereoSensorNode(context=context, parameter_overrides=[
            Parameter('mission', value=basic_mission), Parameter('noise_mode', value='sobel')])
    with pytest.raises(ValueError, match='start'):
        RobotSimNode(context=context, parameter_overrides=[
            Parameter('mission', value=basic_mission),
            Parameter('start', value=[0.0, float('nan'), 0.0])])


def test_nodes_yaml_params_file_loads(context):
    params_file = h.REPO_ROOT / 'config' / 'params' / 'nodes.yaml'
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


# The planner's mission and policy files are checked by its configure transition: a bad one
# leaves it up and unconfigured (test_planner_node.py); its bad parameters still exit 2.
BAD_STARTS = [
    ('planner_node', {'planner': 'psychic'}, 'parameter planner must be one of'),
    ('kf_node', {'gate_probability': 1.5}, 'gate_probability'),
    ('robot_sim_node', {'start': '[0.0, .nan, 0.0]'}, 'parameter start must be 3 finite'),
    ('robot_sim_node', {'time_scale': 0.0}, 'time_scale'),
    ('stereo_sensor_node', {'noise_mode': 'sobel'}, 'noise_mode'),
    ('kf_node', {'noise_mode': 'sobel'}, 'noise_mode'),
    ('kf_node', {'dropout': 1.5}, 'dropout'),
    ('planner_node', {'noise_mode': 'sobel'}, 'noise_mode'),
] + [(script, {'mission': 'no/such/mission.yaml'}, 'no/such/mission.yaml: file does not exist')
     for script in ('kf_node', 'robot_sim_node', 'stereo_sensor_node')]


def test_nodes_refuse_bad_start_parameters_with_one_clear_line(tmp_path):
    """A bad mission or parameter at start: exit 2, the reason on stderr, no traceback."""
    mission_path = h.write_mission(tmp_path)
    with h.claimed_domain() as domain, h.children() as procs:
        for k, (script, params, _) in enumerate(BAD_STARTS):
            procs.append(h.Child(script, h.ros_args(**dict({'mission': mission_path},
                                                           **params)),
                                 domain, tmp_path, tag=f'{k}_{script}'))
        codes = [child.process.wait(timeout=90.0) for child in procs]
    for child, code, (script, params, words) in zip(procs, codes, BAD_STARTS):
        stderr = child.stderr()
        assert code == 2, (script, params, code, stderr)
        assert words in stderr, (script, params, stderr)
        assert 'Traceback' not in stderr, (script, params, stderr)
