"""
The picture input of node ``kf``: a stereo detector's detections of every target in view.

A picture (``stereo/detections``, sensor_msgs/PointCloud2 of image pixels (u_L, v, u_R),
:func:`~activeloc_ros.nodes.conversions.cloud_to_detections`) names no target: the stereo
front end (:class:`~activeloc_ros.perception.frontend.StereoFrontEnd`, the direct loop's)
triangulates its detections from the rig pose of its stamp, associates them with the
targets in view (``jpda`` or ``gnn``) against ``clutter_rate`` false detections per
picture, and updates every target in view: a measurement, a mixture of hypotheses or a
miss. The kf node (:mod:`activeloc_ros.nodes.kf_node`) composes one :class:`PictureInput`;
each target's update is published through the node's own event path (cloud, estimate,
``kf`` status), then one ``kf/picture`` status says what the picture was made of.

The requested target: the last name received on ``observe_target`` is passed to the next
picture processed as the target it was taken for, and then cleared. That target is updated
by the picture whatever its detection probability (a target with P_D below the front end's
P_D_MIN is otherwise not in view and not touched), so the planner that asked always gets
an outcome event for it. The planner publishes observe_target before the camera takes the
picture, so it reaches the kf first in practice; DDS does not order two topics, though.

The intrinsics are the mission sensor's (``intrinsics_source`` ``mission``) or the
cameras' (``camera_info``: the latest valid pair of left and right CameraInfo).
"""

from typing import Optional

from activeloc_ros.estimation.kalman import FilterInputError
from activeloc_ros.estimation.target_belief import SEARCH
from activeloc_ros.nodes import kf_state
from activeloc_ros.nodes.conversions import (
    camera_info_projection, cloud_to_detections, stamp_is_zero, stamp_to_nanoseconds,
    stamp_to_text,
)
from activeloc_ros.nodes.interface import (
    CAMERA_FRAME_ID, CAMERA_INFO_QOS, DETECTIONS_QOS_CHOICES, DETECTIONS_TOPIC, KfResult,
    LEFT_CAMERA_INFO_TOPIC, OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC, PICTURE_POSE_QOS,
    RIGHT_CAMERA_INFO_TOPIC, StatusKey, StatusName, STEREO_PICTURE_POSE_TOPIC,
)
from activeloc_ros.perception.frontend import ASSOCIATIONS, StereoFrontEnd
from activeloc_ros.perception.stereo_detections import CLUTTER, INVALID, StereoIntrinsics
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_msgs.msg import String

INTRINSICS_SOURCES = ('mission', 'camera_info')
CLUTTER_RATE_RANGE = (0.0, 1e6)
PICTURE_PARAMETERS = ('clutter_rate', 'association', 'gate_probability')
"""The parameters the front end is built from that may change at run time."""

# Key ``result`` of status kf/picture (also its message), and key ``category`` of a refusal.
PROCESSED, REFUSED = 'processed', 'refused'
FRAME, STAMP, CLOUD, CAMERA, POSE, POSTERIOR = (
    'frame_id', 'stamp', 'cloud', 'camera_info', 'pose', 'posterior')
# Key ``result`` of status kf/camera_info (also its message).
RECEIVED, MISMATCH = 'received', 'mismatch'


class PictureInput:
    """
    Subscribe a stereo detector's pictures and fuse each one into every target in view.

    :param node: the kf node (its beliefs, books, pose lookup and event path are used).
    :param declare: the node's NodeParameters.declare.
    :param mission: the mission (its sensor is the beliefs' model).
    :param dropout: the sensor's dropout (the beliefs').
    """

    def __init__(self, node, declare, mission, dropout: float):
        p = declare
        p('clutter_rate', 1.0, "The detector's mean number of false detections per picture "
          '(uniform over the region a picture measures).', bounds=CLUTTER_RATE_RANGE)
        p('association', 'jpda', "Association of a picture's detections with the targets: "
          "'jpda' (probabilistic, keeps hypotheses) or 'gnn' (the single best assignment).",
          choices=ASSOCIATIONS)
        self.source = p('intrinsics_source', 'mission', 'Stereo intrinsics of the detections: '
                        "'mission' (the mission's sensor) or 'camera_info' (the left and right "
                        'CameraInfo).', choices=INTRINSICS_SOURCES, read_only=True)
        self.frame = p('camera_frame', CAMERA_FRAME_ID, 'frame_id a picture on '
                       'stereo/detections must carry.', read_only=True,
                       check=lambda v: '' if v else 'must not be empty')
        qos = p('detections_qos', 'kept', 'QoS of the stereo/detections subscription: '
                "'kept' (reliable, transient local), 'reliable' (volatile) or 'sensor_data' "
                '(best effort).', choices=tuple(DETECTIONS_QOS_CHOICES), read_only=True)
        self._node = node
        self._sensor = mission.sensor
        self._dropout = float(dropout)
        self._names = list(node._beliefs)
        self._requested: Optional[int] = None
        self.intrinsics: Optional[StereoIntrinsics] = None  # from camera_info
        self._cameras = {}  # side -> (P (12,), width, height, stamp ns): its latest usable
        self.camera_problem = ''  # why the latest pair is not valid ('' if it is)
        self._camera_note = None  # (result, reason or intrinsics) last said on kf/camera_info
        # A restarted kf has no picture stamp of its own: the last event of any target bounds
        # every picture it had processed.
        self.last_stamp = max(b.last_stamp for b in node._books.values())
        self.processed = self.refused = self.skipped = 0
        self.frontend = None
        self.rebuild()
        self._subs = [
            node.create_subscription(PointCloud2, DETECTIONS_TOPIC, self.on_detections,
                                     DETECTIONS_QOS_CHOICES[qos]),
            node.create_subscription(PoseWithCovarianceStamped, STEREO_PICTURE_POSE_TOPIC,
                                     node._on_picture_pose, PICTURE_POSE_QOS),
            node.create_subscription(String, OBSERVE_TARGET_TOPIC, self._on_observe_target,
                                     OBSERVE_TARGET_QOS)]
        if self.source == 'camera_info':
            for side, topic in (('left', LEFT_CAMERA_INFO_TOPIC),
                                ('right', RIGHT_CAMERA_INFO_TOPIC)):
                self._subs.append(node.create_subscription(
                    CameraInfo, topic, lambda msg, side=side: self._on_camera_info(side, msg),
                    CAMERA_INFO_QOS))

    @property
    def requested(self) -> Optional[str]:
        """Return the target the next picture is taken for (observe_target), or None."""
        return None if self._requested is None else self._names[self._requested]

    # --- configuration --------------------------------------------------------------------
    def rebuild(self) -> None:
        """Build the front end from the parameters and the intrinsics in use."""
        get = self._node.get_parameter
        self.frontend = StereoFrontEnd(self._sensor, self.intrinsics, get('clutter_rate').value,
                                       get('association').value,
                                       get('gate_probability').value, self._dropout)

    def on_parameters(self, parameters) -> None:
        """Rebuild the front end after a change of clutter_rate, association or the gate."""
        if any(p.name in PICTURE_PARAMETERS for p in parameters):
            self.rebuild()

    def _on_observe_target(self, msg: String) -> None:
        if msg.data not in self._names:
            self._node.get_logger().warning(
                f'observe_target {msg.data!r} is not a target of the mission: ignored')
            return
        self._requested = self._names.index(msg.data)

    # --- camera_info ----------------------------------------------------------------------
    def _on_camera_info(self, side: str, msg: CameraInfo) -> None:
        """
        Keep the latest usable message of each camera; use the pair once it is valid.

        A pair that is not valid (f, b, sizes) leaves the intrinsics in use as they are.
        It is refused on kf/camera_info unless its two stamps differ: then one camera's
        message may be of a new calibration whose mate is still on its way.
        """
        try:
            P, width, height = camera_info_projection(msg)
        except ValueError as exc:
            self._camera_refused(f'{side} camera_info refused: {exc}')
            return
        self._cameras[side] = (P, width, height, stamp_to_nanoseconds(msg.header.stamp))
        if len(self._cameras) < 2:
            return
        (P_left, w_left, h_left, t_left), (P_right, w_right, h_right, t_right) = \
            self._cameras['left'], self._cameras['right']
        try:
            if (w_left, h_left) != (w_right, h_right):
                raise ValueError(f'left and right image sizes differ ({w_left} x {h_left}, '
                                 f'{w_right} x {h_right})')
            intrinsics = StereoIntrinsics.from_projections(P_left, P_right, w_left, h_left)
        except ValueError as exc:
            self.camera_problem = f'camera_info pair refused: {exc}'
            if t_left == t_right or 0 in (t_left, t_right):
                self._camera_refused(self.camera_problem)
            return
        self.camera_problem = ''
        if intrinsics == self.intrinsics:
            self._camera_note = None  # the next refusal is news again
            return
        self.intrinsics = intrinsics
        self.rebuild()
        mismatch = intrinsics.mismatch(self._sensor)
        self._camera_status(MISMATCH if mismatch else RECEIVED, DiagnosticStatus.WARN if
                            mismatch else DiagnosticStatus.OK, (
                                f"the beliefs' model is the mission's sensor: {mismatch}"
                                if mismatch else ''), intrinsics, mismatch)

    def _camera_refused(self, reason: str) -> None:
        """Ignore a camera_info; say so on kf/camera_info once per new reason (30 Hz feeds)."""
        self._node.get_logger().warning(reason, throttle_duration_sec=5.0)
        if self._camera_note != (REFUSED, reason):
            self._camera_status(REFUSED, DiagnosticStatus.WARN, reason, self.intrinsics, '')

    def _camera_status(self, result: str, level, reason: str, intrinsics, mismatch) -> None:
        self._camera_note = (result, reason)
        numbers = ('focal_px', 'baseline_m', 'cx_left', 'cx_right', 'cy', 'width', 'height')
        values = [(StatusKey.RESULT, result), (StatusKey.REASON, reason),
                  ('in_use', 'camera_info' if intrinsics is not None else 'none'),
                  *[(key, '' if intrinsics is None else getattr(intrinsics, key))
                    for key in numbers], ('mismatch', mismatch)]
        if result != REFUSED:
            self._node.get_logger().info(
                f'camera_info: f {intrinsics.focal_px:g} px, b {intrinsics.baseline_m:g} m, '
                f'{intrinsics.width} x {intrinsics.height}' + (f' ({reason})' if reason else ''))
        self._node._status.publish(StatusName.KF_CAMERA, level, result, values)

    # --- pictures -------------------------------------------------------------------------
    def on_detections(self, msg: PointCloud2, deadline=None) -> None:
        """Fuse one picture (module docstring); refuse it on kf/picture if it is unusable."""
        node = self._node
        key = kf_state.message_key(msg)
        stamp = msg.header.stamp
        if key is not None and any(key in b.seen for b in node._books.values()):
            self.skipped += 1
            node.get_logger().debug(f'picture {stamp_to_text(stamp)} was processed before: '
                                    'skipped')
            return
        if msg.header.frame_id != self.frame:
            self._refuse(FRAME, f'frame_id must be camera_frame {self.frame!r}, got '
                                f'{msg.header.frame_id!r}', stamp)
            return
        if stamp_is_zero(stamp):
            self._refuse(STAMP, 'stamp is zero: a picture is stamped with the robot pose it '
                                'was taken from', stamp)
            return
        if not self._check_stamp(stamp):
            return
        try:
            detections = cloud_to_detections(msg)
        except ValueError as exc:
            self._refuse(CLOUD, f'malformed detection cloud: {exc}', stamp)
            return
        if self.source == 'camera_info' and self.intrinsics is None:
            self._refuse(CAMERA, 'no valid camera_info pair received yet (intrinsics_source '
                                 "'camera_info'): the detections cannot be triangulated" + (
                                     f' ({self.camera_problem})' if self.camera_problem
                                     else ''), stamp)
            return
        found = node._pose_for(msg, self.on_detections, self._refuse_waiting, deadline)
        if found is None:
            return  # refused, or waiting for a later pose
        (centre, heading), pose_cov = found
        self._fuse(msg, key, detections, centre, heading, pose_cov)

    def _fuse(self, msg, key, detections, centre, heading, pose_cov) -> None:
        node = self._node
        stamp = msg.header.stamp
        beliefs = [node._beliefs[name] for name in self._names]  # mission order
        searching = [b.phase == SEARCH for b in beliefs]
        before = [b.state() for b in beliefs]  # a picture is fused whole or not at all
        requested, self._requested = self._requested, None
        try:
            report = self.frontend.process(beliefs, detections, centre, heading, pose_cov,
                                           requested)
        except (FilterInputError, ValueError) as exc:
            for belief, state in zip(beliefs, before):
                belief.restore(state)
            self._requested = requested
            self._refuse(POSTERIOR, f'the picture could not be fused: {exc}', stamp)
            return
        node._key = key  # noted in the book of every target the picture updated
        with node._one_save():
            for outcome in report.targets:
                name = self._names[outcome.index]
                update = outcome.update
                if update.accepted:
                    if outcome.measured:
                        node._books[name].fused += 1
                    node._event(name, stamp, searching[outcome.index], update,
                                KfResult.FUSED if outcome.measured else KfResult.NEGATIVE)
                else:  # a tight belief's filter refused the detection it was given
                    node._refused_update(name, stamp, searching[outcome.index], update)
        self.last_stamp = max(self.last_stamp, stamp_to_nanoseconds(stamp))
        self.processed += 1
        self._picture_status(stamp, report, requested)

    def _check_stamp(self, stamp) -> bool:
        """Refuse (and return False) a stamp too far ahead, or older than the last picture."""
        node = self._node
        nanoseconds = stamp_to_nanoseconds(stamp)
        ahead = (nanoseconds - node.get_clock().now().nanoseconds) * 1e-9
        max_future = node.get_parameter('max_future_s').value
        if ahead > max_future:
            self._refuse(STAMP, f'stamp {stamp_to_text(stamp)} is {ahead:.3g} s in the future '
                                f'(max_future_s = {max_future:g})', stamp)
            return False
        last, name = max((b.last_stamp, name) for name, b in node._books.items())
        what = f'the last event of target {name}'
        if self.last_stamp >= last:
            last, what = self.last_stamp, 'the last picture processed'
        if nanoseconds < last:
            self._refuse(STAMP, f'stamp {stamp_to_text(stamp)} is older than {what} '
                                f'({last // 10 ** 9}.{last % 10 ** 9:09d})', stamp)
            return False
        return True

    def _refuse_waiting(self, msg: PointCloud2, reason: str) -> None:
        self._refuse(POSE, reason, msg.header.stamp)

    def _refuse(self, category: str, reason: str, stamp) -> None:
        """Say on kf/picture (WARN) why a picture was refused; no belief changed."""
        self.refused += 1
        self._node.get_logger().warning(f'picture refused ({category}): {reason}')
        self._node._status.publish(StatusName.KF_PICTURE, DiagnosticStatus.WARN, REFUSED, [
            (StatusKey.RESULT, REFUSED), (StatusKey.CATEGORY, category),
            (StatusKey.REASON, reason), (StatusKey.STAMP, stamp_to_text(stamp))])

    def _picture_status(self, stamp, report, requested) -> None:
        names = self._names
        labels = ','.join(f'{j}:' + ('clutter' if label == CLUTTER else 'invalid'
                                     if label == INVALID else names[label])
                          for j, label in enumerate(report.labels))
        self._node._status.publish(StatusName.KF_PICTURE, DiagnosticStatus.OK, PROCESSED, [
            (StatusKey.RESULT, PROCESSED), (StatusKey.CATEGORY, ''), (StatusKey.REASON, ''),
            (StatusKey.STAMP, stamp_to_text(stamp)), ('detections', len(report.labels)),
            ('associated', report.n_associated), ('clutter', report.n_clutter),
            ('invalid', len(report.invalid)),
            ('in_view', ','.join(names[t.index] for t in report.targets if t.in_view)),
            ('labels', labels), ('association', self.frontend.association),
            ('clutter_rate', f'{self.frontend.clutter_rate:g}'),
            ('fallbacks', report.fallbacks),
            ('requested', '' if requested is None else names[requested])])
