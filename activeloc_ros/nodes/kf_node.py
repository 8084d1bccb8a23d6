"""
Static-target Kalman filters: node ``kf``.

One filter per mission target, started from the mission prior N(prior_mean, prior_cov):
a :class:`activeloc_ros.estimation.kalman.StaticTargetKF` on the triangulated point and its Q
(``measurement_model`` = ``world``, the default), or a
:class:`activeloc_ros.estimation.pixel_filter.PixelStereoFilter` (``pixel``), which recovers the
pixel columns (u_L, u_R) exactly from the triangulated point and the robot pose at the
measurement's stamp and fuses them through the stereo projection model, with the gate in
pixel space. The measurement's covariance block is still validated but not used.

Topics (relative names, QoS from :mod:`activeloc_ros.nodes.interface`):

* subscribes ``targets/<name>/measurement`` (geometry_msgs/PoseWithCovarianceStamped,
  reliable, depth 10) for every target;
* pixel model only: subscribes ``robot_pose`` (geometry_msgs/PoseStamped, reliable, depth
  10) and keeps the last 200 valid poses (frame ``map``, finite, non-zero stamp). A
  measurement uses the pose whose stamp is nearest its own, within ``pose_tolerance_s``
  (the stereo sensor stamps a measurement with the stamp of the pose it used). If no pose
  that recent has arrived yet, the measurement waits (at most 20 of them) for the next
  pose, so a pose delivered after the measurement still counts;
* publishes ``targets/<name>/estimate`` (geometry_msgs/PoseWithCovarianceStamped, frame
  ``map``, reliable, transient local, depth 1): the prior once at start (stamped now), then
  the posterior after each fused measurement (stamped with the measurement's stamp, or now
  if that is zero). Nothing is published on a rejection: the latched estimate stays valid.
* publishes ``diagnostics`` (diagnostic_msgs/DiagnosticArray, one status per array).

Diagnostics contract: every measurement message received gets exactly ONE status named
``kf`` (hardware_id = the node's fully qualified name), level OK ('fused') or WARN
('rejected'), with these keys, all values strings, in this order:

=============  ============================================================================
key            value
=============  ============================================================================
target         the target whose measurement topic it came in on
result         ``fused`` | ``rejected``
category       '' when fused, ``reinitialised`` when fused by restarting the filter
               from the measurement (see below); else ``frame_id`` (frame is not 'map'),
               ``non_finite`` (NaN/Inf in x, y or the 2x2 covariance block),
               ``covariance`` (asymmetric, not positive definite or larger than 1e12:
               :class:`~activeloc_ros.estimation.kalman.FilterInputError`), ``gate`` (squared
               Mahalanobis distance above the chi-square gate), ``posterior`` (the update
               produced an unusable posterior, or in the pixel model: prior mean behind
               the camera, no converged MAP iterate), ``stamp`` (header.stamp older than
               the last fused measurement of this target, or more than ``max_future_s``
               after the node's clock; a zero stamp counts as now), ``pose`` (pixel model:
               zero stamp, no robot_pose within ``pose_tolerance_s`` of the stamp, or the
               point is behind the camera of that pose)
reason         '' when fused; else the human-readable reason
fused          measurements fused so far for this target
rejected       measurements rejected so far for this target
last_reason    the latest rejection reason for this target ('' if none yet)
mahalanobis2   squared Mahalanobis distance of the innovation ('' if not computed)
trace          trace of the target's covariance after this event
=============  ============================================================================

A rejected measurement leaves that target's state unchanged and the node keeps running.
Lock-out recovery: the ``max_consecutive_rejections``-th gate rejection in a row of a
target (the ones before it are rejected) restarts its filter from that measurement, x = y,
P = 10 Q (:data:`~activeloc_ros.estimation.kalman.REINIT_INFLATION`), and publishes it
(category ``reinitialised``), so a wrong estimate can never lock a target out for good.

Parameters: ``mission`` (read-only), ``gate_enabled`` (bool, default true),
``gate_probability`` (in [0.001, 0.99999], default 0.999: the chi-square (2 dof) quantile
used as gate). Both may change at run time and apply to every filter from the next
measurement on. ``max_consecutive_rejections`` (read-only int in [0, 1000], default 5;
0 disables the recovery; the pixel model restarts from the prior and the measurement).
``max_future_s`` (in [0, 1e6], default 10 s: how far a stamp may lie ahead of the node's
clock). ``measurement_model`` (read-only, ``world`` | ``pixel``, default ``world``).
``pose_tolerance_s`` (in [0, 1], default 0.001: how far a pose's stamp may be from a
measurement's, pixel model).
"""

from collections import deque
import functools

from activeloc_ros.estimation.kalman import (
    check_cov, chi2_gate, FilterInputError, MAX_CONSECUTIVE_REJECTIONS, StaticTargetKF,
)
from activeloc_ros.estimation.pixel_filter import MIN_DEPTH_M, PixelStereoFilter
from activeloc_ros.estimation.stereo import world_to_camera
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import (
    numpy_to_pose_cov, pose_cov_to_numpy, pose_stamped_to_pose2d, stamp_is_zero,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    ESTIMATE_QOS, estimate_topic, FRAME_ID, KfCategory, KfResult, MEASUREMENT_QOS,
    measurement_topic, NodeName, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC, StatusKey, StatusName,
)
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.runner import run_node
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node

GATE_PROBABILITY_RANGE = (0.001, 0.99999)
MEASUREMENT_MODELS = ('world', 'pixel')
POSE_TOLERANCE_RANGE = (0.0, 1.0)
POSE_HISTORY = 200
MAX_PENDING = 20


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class KalmanFilterNode(Node):
    """
    Fuse per-target stereo measurements and publish latched estimates.

    :param kwargs: forwarded to :class:`rclpy.node.Node`.
    """

    def __init__(self, **kwargs):
        super().__init__(NodeName.KF.value, **kwargs)
        p = NodeParameters(self).declare
        mission_name = p('mission', 'hex10', 'Mission preset name or YAML path (target '
                         'priors).', read_only=True)
        p('gate_enabled', True, 'Reject measurements outside the chi-square gate.')
        p('gate_probability', 0.999, 'Chi-square (2 dof) probability of the gate.',
          bounds=GATE_PROBABILITY_RANGE)
        max_rej = p('max_consecutive_rejections', MAX_CONSECUTIVE_REJECTIONS,
                    'Gate rejections in a row after which a target restarts from the '
                    'measurement (0: never).', bounds=(0, 1000), read_only=True)
        p('max_future_s', 10.0, 'Reject measurements stamped more than this many seconds '
          'after the node clock.', bounds=(0.0, 1e6))
        model = p('measurement_model', 'world', "'world': KF on the triangulated point and "
                  "its Q; 'pixel': pixel-space estimator on (u_L, u_R) recovered with "
                  'robot_pose.', choices=MEASUREMENT_MODELS, read_only=True)
        p('pose_tolerance_s', 0.001, 'Largest stamp difference (s) between a measurement and '
          'the robot_pose it is matched with (pixel model).', bounds=POSE_TOLERANCE_RANGE)
        mission = load_mission(mission_name)
        gate = self._gate_threshold()
        if model == 'pixel':
            self._filters = {t.name: PixelStereoFilter(t.prior_mean, t.prior_cov,
                                                       mission.sensor, gate,
                                                       max_rejections=max_rej or None)
                             for t in mission.targets}
        else:
            self._filters = {t.name: StaticTargetKF(t.prior_mean, t.prior_cov, gate,
                                                    max_rejections=max_rej or None)
                             for t in mission.targets}
        self._fused = dict.fromkeys(self._filters, 0)
        self._rejected = dict.fromkeys(self._filters, 0)
        self._last_reason = dict.fromkeys(self._filters, '')
        self._last_stamp = dict.fromkeys(self._filters, -1)  # of the last fused, ns

        self._status = StatusPublisher(self)
        self._estimate_pubs = {}
        self._measurement_subs = {}
        for name in self._filters:
            self._estimate_pubs[name] = self.create_publisher(
                PoseWithCovarianceStamped, estimate_topic(name), ESTIMATE_QOS)
            self._measurement_subs[name] = self.create_subscription(
                PoseWithCovarianceStamped, measurement_topic(name),
                functools.partial(self._on_measurement, name), MEASUREMENT_QOS)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._poses = None  # pixel model: deque of (stamp ns, centre (2,), heading)
        self._pending = deque()  # pixel model: (name, msg) waiting for a later pose
        if model == 'pixel':
            self._poses = deque(maxlen=POSE_HISTORY)
            self._pose_sub = self.create_subscription(
                PoseStamped, ROBOT_POSE_TOPIC, self._on_pose, ROBOT_POSE_QOS)

        now = self.get_clock().now().to_msg()
        for name in self._filters:
            self._publish_estimate(name, now)
        self.get_logger().info(
            f'mission {mission.name!r}: {len(self._filters)} {model} filters, gate '
            f'{"disabled" if gate is None else f"d^2 <= {gate:.4g}"}')

    @property
    def filters(self):
        """Return the filters by target name (read them; the node owns their updates)."""
        return dict(self._filters)

    @property
    def pose_count(self) -> int:
        """Return the number of robot poses held for stamp matching (pixel model)."""
        return 0 if self._poses is None else len(self._poses)

    @property
    def pending_count(self) -> int:
        """Return the number of measurements waiting for a later robot pose."""
        return len(self._pending)

    # --- parameters -----------------------------------------------------------------------
    def _gate_threshold(self):
        """Return the chi-square threshold from the parameters, or None if disabled."""
        if not self.get_parameter('gate_enabled').value:
            return None
        return chi2_gate(self.get_parameter('gate_probability').value)

    def _on_parameters_set(self, parameters) -> None:
        if any(p.name in ('gate_enabled', 'gate_probability') for p in parameters):
            gate = self._gate_threshold()
            for kf in self._filters.values():
                kf.gate = gate

    # --- callbacks ------------------------------------------------------------------------
    def _on_measurement(self, name: str, msg: PoseWithCovarianceStamped) -> None:
        kf = self._filters[name]
        if msg.header.frame_id != FRAME_ID:
            self._reject(name, KfCategory.FRAME_ID,
                         f'frame_id must be {FRAME_ID!r}, got {msg.header.frame_id!r}')
            return
        now = self.get_clock().now()
        stamp = now.to_msg() if stamp_is_zero(msg.header.stamp) else msg.header.stamp
        nanoseconds = stamp.sec * 1_000_000_000 + stamp.nanosec  # exact, unlike float s
        ahead = (nanoseconds - now.nanoseconds) * 1e-9
        max_future = self.get_parameter('max_future_s').value
        if ahead > max_future:
            self._reject(name, KfCategory.STAMP,
                         f'stamp {stamp.sec}.{stamp.nanosec:09d} is {ahead:.3g} s in the '
                         f'future (max_future_s = {max_future:g})')
            return
        if nanoseconds < self._last_stamp[name]:
            last = self._last_stamp[name]
            self._reject(name, KfCategory.STAMP,
                         f'stamp {stamp.sec}.{stamp.nanosec:09d} is older than the last fused '
                         f'one ({last // 10 ** 9}.{last % 10 ** 9:09d})')
            return
        try:
            y, cov = pose_cov_to_numpy(msg)
        except ValueError as exc:
            self._reject(name, KfCategory.NON_FINITE, str(exc))
            return
        pose = None
        if self._poses is not None:
            pose = self._pose_for(name, msg)
            if pose is None:
                return  # rejected, or waiting for a later pose
        try:
            if pose is None:
                result = kf.update(y, cov)
            else:
                check_cov('measurement covariance', cov)  # the same input rules as 'world'
                if not world_to_camera(y, *pose)[1] > MIN_DEPTH_M:
                    self._reject(name, KfCategory.POSE, 'measurement is behind the camera '
                                                        'of the robot_pose at its stamp')
                    return
                result = kf.update_point(y, *pose)
        except FilterInputError as exc:
            self._reject(name, KfCategory.COVARIANCE, str(exc))
            return
        if not result.accepted:
            gated = kf.gate is not None and result.mahalanobis2 > kf.gate
            self._reject(name, KfCategory.GATE if gated else KfCategory.POSTERIOR,
                         result.reason, result.mahalanobis2)
            return
        self._fused[name] += 1
        self._last_stamp[name] = nanoseconds
        self._publish_estimate(name, stamp)
        if result.reinitialised:
            self.get_logger().warning(f'{name}: {result.reason}')
        self._publish_status(name, KfResult.FUSED,
                             KfCategory.REINITIALISED if result.reinitialised
                             else KfCategory.NONE,
                             result.reason, result.mahalanobis2)

    def _on_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id != FRAME_ID or stamp_is_zero(msg.header.stamp):
            self.get_logger().warning(
                f'robot_pose ignored: frame_id must be {FRAME_ID!r} and the stamp non-zero, '
                f'got {msg.header.frame_id!r}', throttle_duration_sec=5.0)
            return
        try:
            centre, heading = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self.get_logger().warning(f'robot_pose ignored: {exc}', throttle_duration_sec=5.0)
            return
        self._poses.append((_stamp_ns(msg.header.stamp), centre, heading))
        waiting, self._pending = self._pending, deque()
        for name, measurement in waiting:
            self._on_measurement(name, measurement)  # waits again if still too recent

    def _pose_for(self, name: str, msg: PoseWithCovarianceStamped):
        """Return (centre (2,), heading) of the pose at msg's stamp; None if rejected/waiting."""
        if stamp_is_zero(msg.header.stamp):
            self._reject(name, KfCategory.POSE, 'stamp is zero: no robot_pose can be matched')
            return None
        stamp = _stamp_ns(msg.header.stamp)
        tolerance_s = self.get_parameter('pose_tolerance_s').value
        tolerance = int(round(tolerance_s * 1e9))
        if not self._poses or max(p[0] for p in self._poses) < stamp - tolerance:
            if len(self._pending) >= MAX_PENDING:
                old_name, _ = self._pending.popleft()
                self._reject(old_name, KfCategory.POSE,
                             f'no robot_pose arrived for its stamp ({MAX_PENDING} '
                             f'measurements waiting)')
            self._pending.append((name, msg))
            return None
        nearest = min(self._poses, key=lambda p: abs(p[0] - stamp))
        if abs(nearest[0] - stamp) > tolerance:
            self._reject(name, KfCategory.POSE,
                         f'no robot_pose within {tolerance_s:g} s of stamp {stamp * 1e-9:.9f} '
                         f'(nearest {(nearest[0] - stamp) * 1e-9:+.3g} s away)')
            return None
        return nearest[1], nearest[2]

    # --- helpers --------------------------------------------------------------------------
    def _reject(self, name: str, category: KfCategory, reason: str,
                mahalanobis2=None) -> None:
        self._rejected[name] += 1
        self._last_reason[name] = reason
        self.get_logger().warning(f'{name}: measurement rejected ({category}): {reason}')
        self._publish_status(name, KfResult.REJECTED, category, reason, mahalanobis2)

    def _publish_estimate(self, name: str, stamp) -> None:
        kf = self._filters[name]
        self._estimate_pubs[name].publish(numpy_to_pose_cov(kf.x, kf.P, stamp, FRAME_ID))

    def _publish_status(self, name: str, result: KfResult, category: KfCategory,
                        reason: str, mahalanobis2) -> None:
        level = DiagnosticStatus.OK if result == KfResult.FUSED else DiagnosticStatus.WARN
        self._status.publish(StatusName.KF, level, result, [
            (StatusKey.TARGET, name), (StatusKey.RESULT, result),
            (StatusKey.CATEGORY, category), (StatusKey.REASON, reason),
            ('fused', self._fused[name]), ('rejected', self._rejected[name]),
            ('last_reason', self._last_reason[name]),
            ('mahalanobis2', '' if mahalanobis2 is None else float(mahalanobis2)),
            ('trace', float(np.trace(self._filters[name].P)))])


def main(args=None):
    """Run the kf node until shutdown."""
    run_node(KalmanFilterNode, NodeName.KF.value, args)


if __name__ == '__main__':
    main()
