"""
In-process tests of the kf node with ``measurement_model`` = pixel.

The node recovers (u_L, u_R) from each triangulated measurement and the robot_pose with the
measurement's stamp, and fuses them with the pixel-space estimator. Each test builds a fresh
rclpy Context, the node, a probe node and one executor, waits on futures completed by
callbacks with ``spin_until_future_complete`` (no sleeps) and tears down in nested
try/finally. Run inside ``../shared/bin/netns-run``.
"""

import math

from activeloc_ros.estimation.kalman import chi2_gate
from activeloc_ros.estimation.pixel_filter import PixelStereoFilter
from activeloc_ros.estimation.stereo import camera_to_world, StereoModel, world_to_camera
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    numpy_to_pose_cov, pose2d_to_pose_stamped, pose_cov_to_numpy, seconds_to_stamp,
    status_values,
)
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import mission_harness
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
import yaml

pytestmark = pytest.mark.ros

TIMEOUT = 5.0
PRIOR_MEAN = np.array([0.0, 0.0])
PRIOR_COV = np.eye(2)
MISSION = {
    'name': 'kf_pixel',
    'robot': {'start': [0.0, -6.0], 'start_yaw': math.pi / 2, 'max_speed_mps': 2.0},
    'targets': [{'name': 't0', 'prior_mean': PRIOR_MEAN.tolist(),
                 'prior_cov': PRIOR_COV.tolist(), 'true_position': [0.2, 0.3]}],
}
CENTRE = np.array([0.0, -6.0])
HEADING = math.pi / 2  # optical axis along +y, towards the prior mean


@pytest.fixture
def mission_path(tmp_path):
    path = tmp_path / 'kf_pixel.yaml'
    path.write_text(yaml.safe_dump(MISSION), encoding='utf-8')
    load_mission(str(path))
    return str(path)


class Probe(Node):
    """Publish robot_pose and measurements; record kf statuses and t0 estimates."""

    def __init__(self, ctx):
        super().__init__('probe', context=ctx)
        self.statuses = []
        self.estimates = []
        self.create_subscription(
            DiagnosticArray, interface.DIAGNOSTICS_TOPIC,
            lambda msg: self.statuses.extend(s for s in msg.status if s.name == 'kf'),
            interface.DIAGNOSTICS_QOS)
        self.create_subscription(PoseWithCovarianceStamped, interface.estimate_topic('t0'),
                                 self.estimates.append, interface.ESTIMATE_QOS)
        self.pose_pub = self.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                              interface.ROBOT_POSE_QOS)
        self.measurement_pub = self.create_publisher(
            PoseWithCovarianceStamped, interface.measurement_topic('t0'),
            interface.MEASUREMENT_QOS)

    def publish_pose(self, seconds, centre=CENTRE, heading=HEADING):
        self.pose_pub.publish(pose2d_to_pose_stamped(centre, heading,
                                                     seconds_to_stamp(seconds), 'map'))

    def publish_measurement(self, seconds, y, cov):
        self.measurement_pub.publish(numpy_to_pose_cov(y, cov, seconds_to_stamp(seconds)))

    def wait_until(self, executor, predicate, timeout=TIMEOUT):
        """Spin until predicate() holds (checked by a 100 Hz timer); return whether it did."""
        return mission_harness.wait_until(executor, self, predicate, timeout)


def _run(params, body):
    """Build a fresh context, the kf node and a probe on one executor; run body; tear down."""
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        kf = KalmanFilterNode(context=ctx, parameter_overrides=params)
        try:
            probe = Probe(ctx)
            try:
                executor = SingleThreadedExecutor(context=ctx)
                try:
                    executor.add_node(kf)
                    executor.add_node(probe)
                    assert probe.wait_until(executor, lambda: (
                        probe.pose_pub.get_subscription_count() >= 1
                        and probe.measurement_pub.get_subscription_count() >= 1
                        and probe.estimates)), 'kf not connected'
                    body(kf, probe, executor)
                finally:
                    executor.shutdown()
            finally:
                probe.destroy_node()
        finally:
            kf.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def _measurement(seed=3):
    """Return (y (2,), Q (2, 2)) of a seeded pixel-noise stereo measurement of the truth."""
    stereo = StereoModel(SensorConfig())  # MISSION has the default sensor
    truth = np.array(MISSION['targets'][0]['true_position'])
    y, cov = stereo.simulate(truth, CENTRE, HEADING, np.random.default_rng(seed), 'pixel')
    assert world_to_camera(y, CENTRE, HEADING)[1] > 0.0
    return y, cov


def test_pixel_model_fuses_a_measurement_whose_stamp_matches_a_pose(mission_path):
    params = [Parameter('mission', value=mission_path),
              Parameter('measurement_model', value='pixel')]
    y, cov = _measurement()

    def body(kf, probe, executor):
        assert kf.get_parameter('measurement_model').value == 'pixel'
        own = {s.topic_name for s in kf.subscriptions}
        assert '/robot_pose' in own
        probe.publish_pose(9.9, centre=CENTRE + [0.0, -1.0])
        probe.publish_pose(10.0)
        probe.publish_pose(10.1, centre=CENTRE + [0.0, 1.0])
        probe.publish_measurement(10.0, y, cov)
        assert probe.wait_until(executor, lambda: probe.statuses and len(probe.estimates) >= 2)
        status = probe.statuses[-1]
        values = status_values(status)
        assert status.level == DiagnosticStatus.OK, values
        assert (values['result'], values['category'], values['fused']) == ('fused', '', '1')
        x, P = pose_cov_to_numpy(probe.estimates[-1])
        reference = PixelStereoFilter(PRIOR_MEAN, PRIOR_COV, load_mission(mission_path).sensor,
                                      gate=chi2_gate(0.999))
        assert reference.update_point(y, CENTRE, HEADING).accepted  # the pose at 10.0 s
        np.testing.assert_allclose(x, reference.x, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(P, reference.P, rtol=1e-12, atol=1e-15)
        assert probe.estimates[-1].header.stamp == seconds_to_stamp(10.0)

    _run(params, body)


def test_pixel_model_rejects_a_measurement_with_no_pose_near_its_stamp(mission_path):
    params = [Parameter('mission', value=mission_path),
              Parameter('measurement_model', value='pixel')]
    y, cov = _measurement()

    def body(kf, probe, executor):
        tolerance = kf.get_parameter('pose_tolerance_s').value
        assert tolerance == pytest.approx(1e-3)
        probe.publish_pose(20.0)
        assert probe.wait_until(executor, lambda: kf.pose_count >= 1)
        # Older than every pose in the history, and between poses: no pose within 1 ms.
        probe.publish_measurement(5.0, y, cov)
        probe.publish_measurement(20.0 - 5.0 * tolerance, y, cov)
        assert probe.wait_until(executor, lambda: len(probe.statuses) >= 2)
        for status in probe.statuses:
            values = status_values(status)
            assert status.level == DiagnosticStatus.WARN
            assert (values['result'], values['category']) == ('rejected', 'pose'), values
            assert 'no robot_pose within' in values['reason']
            assert values['fused'] == '0' and values['trace'] == repr(2.0)
        assert [status_values(s)['rejected'] for s in probe.statuses] == ['1', '2']
        assert len(probe.estimates) == 1, 'a rejection must not publish an estimate'
        np.testing.assert_array_equal(kf.filters['t0'].x, PRIOR_MEAN)

        # A measurement newer than the newest pose waits for the next pose; that one is
        # 1 s later, so the measurement has no pose near its stamp and is rejected.
        probe.publish_measurement(20.5, y, cov)
        assert probe.wait_until(executor, lambda: kf.pending_count == 1)
        assert len(probe.statuses) == 2
        probe.publish_pose(21.0)
        assert probe.wait_until(executor, lambda: len(probe.statuses) >= 3)
        values = status_values(probe.statuses[-1])
        assert (values['result'], values['category']) == ('rejected', 'pose'), values
        assert kf.pending_count == 0

        # Within the tolerance of a pose: fused.
        probe.publish_measurement(21.0 + 0.5 * tolerance, y, cov)
        assert probe.wait_until(executor, lambda: len(probe.statuses) >= 4)
        values = status_values(probe.statuses[-1])
        assert (values['result'], values['fused'], values['rejected']) == ('fused', '1', '3')

    _run(params, body)


def test_world_model_is_the_default_and_a_bad_model_is_refused(mission_path):
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        kf = KalmanFilterNode(context=ctx,
                              parameter_overrides=[Parameter('mission', value=mission_path)])
        try:
            assert kf.get_parameter('measurement_model').value == 'world'
            assert '/robot_pose' not in {s.topic_name for s in kf.subscriptions}
            [result] = kf.set_parameters([Parameter('measurement_model', value='pixel')])
            assert not result.successful and 'read-only' in result.reason
        finally:
            kf.destroy_node()
        with pytest.raises(InvalidParameterValueException):
            KalmanFilterNode(context=ctx, parameter_overrides=[
                Parameter('mission', value=mission_path),
                Parameter('measurement_model', value='banana')])
    finally:
        rclpy.try_shutdown(context=ctx)


def test_measurement_behind_the_camera_of_its_pose_is_rejected(mission_path):
    params = [Parameter('mission', value=mission_path),
              Parameter('measurement_model', value='pixel')]

    def body(kf, probe, executor):
        probe.publish_pose(30.0)
        behind = camera_to_world([0.0, -2.0], CENTRE, HEADING)
        probe.publish_measurement(30.0, behind, np.eye(2))
        assert probe.wait_until(executor, lambda: probe.statuses)
        values = status_values(probe.statuses[-1])
        assert (values['result'], values['category']) == ('rejected', 'pose'), values
        assert 'behind the camera' in values['reason']

    _run(params, body)
