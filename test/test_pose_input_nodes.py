"""
Robot pose inputs, the camera mount and the pose covariance in stereo_sensor and kf (real DDS).

For each ``robot_pose_type`` (PoseStamped, Odometry, PoseWithCovarianceStamped) a probe
publishes the robot's base pose with a covariance (PoseStamped: the kf's ``pose_stddev``),
the sensor measures target ``a`` from the rig that ``camera_mount`` puts on that base, and
the kf fuses it: the measurement is the simulator's from the rig pose computed here by hand,
and the kf's posterior is the information update with R = Q + J S J^T computed here
independently (finite-difference mount Jacobian). With ``sim/true_pose`` the sensor takes
the picture from the truth and reports it with the believed pose, and a miss carries the
believed base pose as received. Fresh Context per test, waits with deadlines.
"""

import math

from activeloc_ros.direct_loop import noise_streams
from activeloc_ros.estimation.stereo import heading_towards, StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import pose2d_to_pose_stamped, pose_cov_to_numpy
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from activeloc_ros.nodes.pose_input import robot_pose_message
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from kf_bench import tight_mission
import mission_harness as h
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String

pytestmark = pytest.mark.ros

MOUNT = [0.3, -0.2, 0.15]
S_BASE = np.array([[0.01, 0.002, 0.001], [0.002, 0.02, -0.0005], [0.001, -0.0005, 0.0004]])
TRUTH_A = np.array(h.SMALL_MISSION['targets'][0]['true_position'])


def _rig_by_hand(p, mount=MOUNT):
    """Return (centre, heading): c = p + Rz(yaw) m_xy, h = yaw + m_yaw, written out."""
    x, y, yaw = p
    mx, my, myaw = mount
    return (np.array([x + math.cos(yaw) * mx - math.sin(yaw) * my,
                      y + math.sin(yaw) * mx + math.cos(yaw) * my]), yaw + myaw)


def _base_facing(target, distance=10.0):
    """Return a base pose (x, y, yaw) whose rig (MOUNT) is about `distance` m from target."""
    yaw = 0.2
    base = np.array([target[0] - distance, target[1] + 0.5, yaw])
    for _ in range(3):  # turn the rig towards the target
        centre, heading = _rig_by_hand(base)
        base[2] += heading_towards(centre, target) - heading
    return base


def _mount_jacobian(base, eps=1e-6):
    cols = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        plus, minus = _rig_by_hand(base + d), _rig_by_hand(base - d)
        cols.append(np.r_[plus[0] - minus[0], plus[1] - minus[1]] / (2 * eps))
    return np.stack(cols, 1)


@pytest.mark.parametrize('pose_type', list(interface.ROBOT_POSE_TYPES))
def test_sensor_and_kf_fuse_a_measurement_with_the_pose_covariance(tmp_path, pose_type):
    mission_path = tight_mission(tmp_path)
    mission = load_mission(mission_path)
    stddev = np.sqrt(np.diag(S_BASE))
    # PoseStamped carries no covariance: the kf gets it from pose_stddev (diagonal)
    S = S_BASE if pose_type != 'PoseStamped' else np.diag(stddev ** 2)
    common = [Parameter('mission', value=mission_path),
              Parameter('robot_pose_type', value=pose_type),
              Parameter('camera_mount', value=MOUNT)]
    with h.fresh_context() as ctx:
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            *common, Parameter('seed', value=4), Parameter('fresh_pose_timeout_s', value=0.05)])
        kf = KalmanFilterNode(context=ctx, parameter_overrides=[
            *common, Parameter('pose_stddev', value=stddev.tolist())])
        # not make_probe: it subscribes robot_pose as a PoseStamped, and one process
        # cannot hold a topic with two types
        probe = Node('probe', context=ctx)
        measurements, estimates = [], []
        probe.create_subscription(PoseWithCovarianceStamped, interface.measurement_topic('a'),
                                  measurements.append, interface.MEASUREMENT_QOS)
        probe.create_subscription(PoseWithCovarianceStamped, interface.estimate_topic('a'),
                                  estimates.append, interface.ESTIMATE_QOS)
        pose_pub = probe.create_publisher(interface.ROBOT_POSE_TYPES[pose_type],
                                          interface.ROBOT_POSE_TOPIC, interface.ROBOT_POSE_QOS)
        observe_pub = probe.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                             interface.OBSERVE_TARGET_QOS)
        with h.spinning(ctx, sensor, kf, probe) as executor:
            assert h.wait_until(executor, probe, lambda: pose_pub.get_subscription_count() >= 2
                                and observe_pub.get_subscription_count() >= 1
                                and estimates)
            prior = kf.filters['a']
            assert prior.phase == 'filter'
            x0, P0 = prior.x.copy(), prior.P.copy()
            base = _base_facing(TRUTH_A)
            stamp = h.now_stamp(kf, -1.0)
            pose_pub.publish(robot_pose_message(pose_type, base[:2], base[2], S_BASE, stamp))
            assert h.wait_until(executor, probe, lambda: kf.has_pose(stamp)
                                and sensor._pose is not None)
            observe_pub.publish(String(data='a'))
            assert h.wait_until(executor, probe, lambda: kf.fused_counts['a'] == 1
                                and measurements)
            y, Q = pose_cov_to_numpy(measurements[0])
            # the sensor measured from the rig the mount puts on the base
            centre, heading = _rig_by_hand(base)
            want = StereoModel(mission.sensor).simulate(TRUTH_A, centre, heading,
                                                        noise_streams(4, 2)[0])
            np.testing.assert_allclose(y, want[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(Q, want[1], rtol=1e-9)
            # the kf: R = Q + J S_rig J^T, J at the filter's estimate, information update
            Jm = _mount_jacobian(base)
            S_rig = Jm @ S @ Jm.T
            dx, dy = x0 - centre
            J = np.array([[1.0, 0.0, -dy], [0.0, 1.0, dx]])
            R = Q + J @ S_rig @ J.T
            P = np.linalg.inv(np.linalg.inv(P0) + np.linalg.inv(R))
            x = P @ (np.linalg.solve(P0, x0) + np.linalg.solve(R, y))
            np.testing.assert_allclose(kf.filters['a'].P, P, rtol=1e-6)
            np.testing.assert_allclose(kf.filters['a'].x, x, rtol=0, atol=1e-6)
            exact = np.linalg.inv(np.linalg.inv(P0) + np.linalg.inv(Q))
            # the pose covariance widened it (the yaw term, across the ray)
            assert np.linalg.det(P) > 2.0 * np.linalg.det(exact)
            assert h.wait_until(executor, probe, lambda: len(estimates) >= 2)
            np.testing.assert_allclose(h.estimate_of(estimates[-1])[1], P, rtol=1e-6)


def test_sensor_takes_the_picture_from_the_true_pose_and_reports_the_believed_one(tmp_path):
    mission_path = h.write_mission(tmp_path)
    mission = load_mission(mission_path)
    with h.fresh_context() as ctx:
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path), Parameter('seed', value=7),
            Parameter('camera_mount', value=MOUNT), Parameter('noise_mode', value='pixel'),
            Parameter('fresh_pose_timeout_s', value=5.0)])
        probe = h.make_probe(ctx, latched_goal=False)
        measurements, misses = [], []
        probe.create_subscription(PoseWithCovarianceStamped, interface.measurement_topic('a'),
                                  measurements.append, interface.MEASUREMENT_QOS)
        probe.create_subscription(PoseStamped, interface.miss_topic('a'), misses.append,
                                  interface.MISS_QOS)
        pose_pub = probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                          interface.ROBOT_POSE_QOS)
        true_pub = probe.create_publisher(PoseStamped, interface.TRUE_POSE_TOPIC,
                                          interface.TRUE_POSE_QOS)
        observe_pub = probe.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                             interface.OBSERVE_TARGET_QOS)

        def results():
            return [v for _, v in probe.named('stereo_sensor')]

        with h.spinning(ctx, sensor, probe) as executor:
            assert h.wait_until(executor, probe, lambda: pose_pub.get_subscription_count()
                                and true_pub.get_subscription_count()
                                and observe_pub.get_subscription_count())
            true_base = _base_facing(TRUTH_A)
            believed = true_base + [0.2, -0.1, 0.03]
            stamp = h.now_stamp(sensor)
            pose_pub.publish(pose2d_to_pose_stamped(believed[:2], believed[2], stamp, 'map'))
            assert h.wait_until(executor, probe, lambda: sensor._pose is not None)
            observe_pub.publish(String(data='a'))
            # the request waits for a fresh pose and its truth: the truth first, then both
            h.spin_for(executor, probe, 0.1)
            assert not results()
            stamp = h.now_stamp(sensor, 0.01)
            true_pub.publish(pose2d_to_pose_stamped(true_base[:2], true_base[2], stamp, 'map'))
            h.spin_for(executor, probe, 0.1)
            assert not results()  # the truth alone is not a fresh believed pose
            pose_pub.publish(pose2d_to_pose_stamped(believed[:2], believed[2], stamp, 'map'))
            assert h.wait_until(executor, probe, lambda: measurements)
            assert results()[-1]['result'] == 'hit', results()
            y, Q = pose_cov_to_numpy(measurements[0])
            c_t, h_t = _rig_by_hand(true_base)
            c_b, h_b = _rig_by_hand(believed)
            want = StereoModel(mission.sensor).simulate(TRUTH_A, c_t, h_t,
                                                        noise_streams(7, 2)[0], 'pixel',
                                                        believed=(c_b, h_b))
            np.testing.assert_allclose(y, want[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(Q, want[1], rtol=1e-9)
            exact = StereoModel(mission.sensor).simulate(TRUTH_A, c_t, h_t,
                                                         noise_streams(7, 2)[0], 'pixel')
            assert np.linalg.norm(y - exact[0]) > 0.2  # the believed pose moved the point
            # The truth turned away (the belief still faces a): a miss, at the believed pose.
            stamp = h.now_stamp(sensor, 0.02)
            away = true_base + [0.0, 0.0, math.pi]
            observe_pub.publish(String(data='a'))
            h.spin_for(executor, probe, 0.05)
            true_pub.publish(pose2d_to_pose_stamped(away[:2], away[2], stamp, 'map'))
            sent = pose2d_to_pose_stamped(believed[:2], believed[2], stamp, 'map')
            pose_pub.publish(sent)
            assert h.wait_until(executor, probe, lambda: misses)
            assert results()[-1]['reason'] == 'not visible', results()
            assert misses[0].header.stamp == stamp
            assert misses[0].pose.position == sent.pose.position
            assert misses[0].pose.orientation == sent.pose.orientation
