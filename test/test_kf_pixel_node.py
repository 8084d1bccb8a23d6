"""
In-process tests of the kf node with ``measurement_model`` = pixel.

The node recovers (u_L, u_R) from each triangulated measurement and the robot_pose with the
measurement's stamp, and fuses them with the pixel-space estimator; its lock-out recovery
restarts from the mission prior (checked against a scipy MAP of its own). Each test builds
a fresh rclpy Context in a ROS domain claimed for it (``mission_harness.fresh_context``),
the node, a probe node and one executor, waits on futures completed by callbacks with
``spin_until_future_complete`` (no sleeps) and tears down in nested try/finally. DDS
stays on this host (``conftest.py``).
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
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy.optimize import least_squares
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
    with mission_harness.fresh_context() as ctx:  # a ROS domain claimed for this test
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
    with mission_harness.fresh_context() as ctx:
        kf = KalmanFilterNode(context=ctx,
                              parameter_overrides=[Parameter('mission', value=mission_path)])
        try:
            assert kf.get_parameter('measurement_model').value == 'world'
            # Both models match every measurement with its rig pose (the sample belief
            # needs it whatever the filter after hand-over).
            assert '/robot_pose' in {s.topic_name for s in kf.subscriptions}
            [result] = kf.set_parameters([Parameter('measurement_model', value='pixel')])
            assert not result.successful and 'read-only' in result.reason
        finally:
            kf.destroy_node()
        with pytest.raises(InvalidParameterValueException):
            KalmanFilterNode(context=ctx, parameter_overrides=[
                Parameter('mission', value=mission_path),
                Parameter('measurement_model', value='banana')])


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


def _map_reference(x0, P0, measurements):
    """
    Return (x, P) of prior N(x0, P0) and pixel measurements, computed with scipy.

    x minimises J(x) = 1/2 |L0^-1 (x - x0)|^2 + 1/2 sum |z - h(x)|^2 / sigma^2 (P0 = L0
    L0^T, h(x) = project(world_to_camera(x, c, heading))), found by scipy's least_squares;
    P is the inverse of J's Hessian at x by central differences of J (the Laplace
    approximation, which the batch pixel filter uses). Independent of PixelStereoFilter.

    :param measurements: (z (2,), centre (2,), heading) triples.
    """
    stereo = StereoModel(SensorConfig())
    x0 = np.asarray(x0, dtype=float)
    L0 = np.linalg.cholesky(np.asarray(P0, dtype=float))

    def residuals(x):
        r = [np.linalg.solve(L0, x - x0)]
        for z, centre, heading in measurements:
            r.append((z - stereo.project(world_to_camera(x, centre, heading))) / stereo.sigma)
        return np.concatenate(r)

    def cost(x):
        r = residuals(x)
        return 0.5 * float(r @ r)

    x = least_squares(residuals, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    eps = 1e-4
    steps = eps * np.eye(2)
    hessian = np.array([[(cost(x + steps[i] + steps[j]) - cost(x + steps[i] - steps[j])
                          - cost(x - steps[i] + steps[j]) + cost(x - steps[i] - steps[j]))
                         / (4.0 * eps ** 2) for j in range(2)] for i in range(2)])
    return x, np.linalg.inv(0.5 * (hessian + hessian.T))


def test_consecutive_gate_rejections_after_fusing_restart_from_the_initial_prior(
        mission_path):
    """
    The lock-out recovery restarts from the mission prior, not from the current state.

    Three measurements of the truth are fused first, so the current state (lateral sigma
    1.7 cm) is far from the prior N(0, I). Then a point 0.6 m to the side, outside the
    gate: rejected 4 times, and the 5th (max_consecutive_rejections) restarts the filter
    from the prior and that measurement alone (kf node docstring; PixelStereoFilter).
    """
    params = [Parameter('mission', value=mission_path),
              Parameter('measurement_model', value='pixel')]
    stereo = StereoModel(SensorConfig())
    truth = np.array(MISSION['targets'][0]['true_position'])
    far = truth + [0.6, 0.0]
    z_far = stereo.project(world_to_camera(far, CENTRE, HEADING))

    def body(kf, probe, executor):
        assert kf.get_parameter('max_consecutive_rejections').value == 5

        def send(seconds, y, cov):
            """Publish a pose and a measurement stamped `seconds`; return the kf status."""
            count, poses = len(probe.statuses), kf.pose_count
            probe.publish_pose(seconds)
            assert probe.wait_until(executor, lambda: kf.pose_count > poses)
            probe.publish_measurement(seconds, y, cov)
            assert probe.wait_until(executor, lambda: len(probe.statuses) > count)
            return status_values(probe.statuses[-1])

        fused = []
        for k, seed in enumerate((3, 4, 5)):
            y, cov = _measurement(seed)
            values = send(40.0 + k, y, cov)
            assert (values['result'], values['category']) == ('fused', ''), values
            fused.append((stereo.project(world_to_camera(y, CENTRE, HEADING)), CENTRE,
                          HEADING))
        x_cur, P_cur = kf.filters['t0'].x.copy(), kf.filters['t0'].P.copy()
        # The state before the rejections is the posterior of the prior and those three.
        ref_x, ref_P = _map_reference(PRIOR_MEAN, PRIOR_COV, fused)
        np.testing.assert_allclose(x_cur, ref_x, rtol=0, atol=1e-7)
        np.testing.assert_allclose(P_cur, ref_P, rtol=1e-5, atol=1e-10)
        assert np.sqrt(P_cur[0, 0]) < 0.02  # lateral (x) sigma: the far point is > 30 off
        for k in range(4):
            values = send(50.0 + k, far, 0.01 * np.eye(2))
            assert (values['result'], values['category']) == ('rejected', 'gate'), values
            np.testing.assert_array_equal(kf.filters['t0'].x, x_cur)
        published = len(probe.estimates)
        values = send(54.0, far, 0.01 * np.eye(2))
        assert (values['result'], values['category']) == ('fused', 'reinitialised'), values
        assert (values['fused'], values['rejected']) == ('4', '4')
        assert 'prior' in values['reason'] and '5 consecutive' in values['reason']
        filt = kf.filters['t0'].filter  # the prior N(0, I) is tight: a filter from the start
        assert isinstance(filt, PixelStereoFilter)
        assert filt.n_reinitialised == 1 and filt.consecutive_rejections == 0
        # The restart: the prior and the far measurement alone ...
        restart_x, restart_P = _map_reference(PRIOR_MEAN, PRIOR_COV,
                                              [(z_far, CENTRE, HEADING)])
        np.testing.assert_allclose(filt.x, restart_x, rtol=0, atol=1e-7)
        np.testing.assert_allclose(filt.P, restart_P, rtol=1e-5, atol=1e-10)
        # ... clearly not the current state updated by it (nor the old state kept).
        from_current, _ = _map_reference(x_cur, P_cur, [(z_far, CENTRE, HEADING)])
        assert np.linalg.norm(filt.x - from_current) > 0.1, (filt.x, from_current)
        assert np.linalg.norm(filt.x - x_cur) > 0.1
        # Published, stamped with that measurement.
        assert probe.wait_until(executor, lambda: len(probe.estimates) == published + 1)
        x, P = pose_cov_to_numpy(probe.estimates[-1])
        np.testing.assert_array_equal(x, filt.x)
        np.testing.assert_array_equal(P, filt.P)
        assert probe.estimates[-1].header.stamp == seconds_to_stamp(54.0)

    _run(params, body)
