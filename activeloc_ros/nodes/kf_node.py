"""
Target beliefs: node ``kf``.

One :class:`~activeloc_ros.estimation.target_belief.TargetBelief` per mission target, started
from the mission prior N(prior_mean, prior_cov). While the prior is wide the belief is a
weighted sample set, and misses are measurements (README, "Misses are information"): every
miss and every measurement updates the samples. Once they are tight the belief is handed
over to the filter of ``measurement_model``: a
:class:`~activeloc_ros.estimation.kalman.StaticTargetKF` on the triangulated point and its Q
(``world``, the default), or a :class:`~activeloc_ros.estimation.pixel_filter.PixelStereoFilter`
(``pixel``), which recovers the pixel columns (u_L, u_R) exactly from the point and the rig
pose and fuses them through the stereo projection model, with the gate in pixel space. A
miss after hand-over is fused by the filter too (the belief's moment match). The sample set
uses the sensor's detection model (``noise_mode``, ``dropout``) and its own random stream
(``seed``), exactly as the direct loop does, so a mission over DDS and in one process agree.

Topics (relative names, QoS from :mod:`activeloc_ros.nodes.interface`):

* subscribes ``targets/<name>/measurement`` (geometry_msgs/PoseWithCovarianceStamped),
  ``targets/<name>/picture_pose`` (geometry_msgs/PoseWithCovarianceStamped: the robot pose
  the sensor took that measurement from, same stamp, with its covariance) and
  ``targets/<name>/miss`` (geometry_msgs/PoseStamped: the robot's BASE pose of a picture of
  that target that measured nothing; the rig pose is that with ``camera_mount``) per
  target, each reliable, transient local, depth 10 (the sensor keeps its last ten: a kf
  started late or restarted receives them; :mod:`activeloc_ros.nodes.kf_state` skips what it
  had processed);
* subscribes ``stereo/detections`` (sensor_msgs/PointCloud2, fields u_l, v, u_r: a
  stereo detector's picture of every target in view, frame ``camera_frame``, stamped with
  the robot pose it was taken from; QoS ``detections_qos``, default reliable, transient
  local, depth 10) and ``stereo/picture_pose`` (as ``targets/<name>/picture_pose``: the
  robot pose of that stamp); ``observe_target`` (std_msgs/String, reliable, depth 10: the
  target the next picture is taken for); with ``intrinsics_source`` ``camera_info``,
  ``stereo/left/camera_info`` and ``stereo/right/camera_info`` (sensor_msgs/CameraInfo,
  best effort, depth 5). Pictures: :mod:`activeloc_ros.nodes.kf_pictures` and below;
* subscribes ``robot_pose`` (type ``robot_pose_type``: PoseStamped, Odometry or
  PoseWithCovarianceStamped; reliable, depth 10; :mod:`activeloc_ros.nodes.pose_input`) and
  keeps the last 200 valid poses (frame ``map``, finite, non-zero stamp) as rig poses
  (``camera_mount``) with their rig covariance: a measurement is fused with the pose whose
  stamp is nearest its own, within ``pose_tolerance_s`` (the stereo sensor stamps a
  measurement with the stamp of the pose it used); the picture_pose of its stamp first, if
  one came. If no pose that recent has arrived yet, the measurement waits (at most 20 of
  them) for the next pose, so a pose delivered after the measurement still counts, and one
  with no pose near its stamp waits 1 s for its picture_pose (a restarted kf may receive the
  two in either order);
* publishes ``kf/status`` (diagnostic_msgs/DiagnosticArray, reliable, transient local, depth
  1): the last ``kf`` status of every target, after each one (what a restarted planner
  missed);
* publishes ``targets/<name>/belief`` (sensor_msgs/PointCloud2, fields x, y, weight, float64,
  frame ``map``, reliable, transient local, depth 1; layout in
  :mod:`activeloc_ros.nodes.conversions`): the sample set while the belief is one, the
  empty cloud (width 0) once it is handed over;
* publishes ``targets/<name>/estimate`` (geometry_msgs/PoseWithCovarianceStamped, frame
  ``map``, reliable, transient local, depth 1): the belief's mean and covariance (while
  searching the samples' moments, honestly wide);
* publishes ``diagnostics`` (diagnostic_msgs/DiagnosticArray, one status per array).

At start each target's cloud and then its prior estimate are published, stamped zero (the
prior comes before every measurement, also one the sensor sent before this start and kept
for it); a target restored from the state file with the stamps it had. Each
fused measurement or miss (an event) publishes, in this order: the cloud (if the belief was a
sample set before the event or is one after it: a hand-over publishes the empty cloud, a
search the belief re-opens its new samples), the estimate, then the event's status, all
three stamped with the event's stamp. A rejection publishes its status only: the latched
cloud and estimate stay valid.

Diagnostics contract: every measurement or miss message received, and every target a
picture updates, gets exactly ONE status named ``kf`` (hardware_id = the node's fully
qualified name), level OK (``fused``, ``negative``) or WARN (``rejected``), with these keys,
all values strings, in this order:

=============  ============================================================================
key            value
=============  ============================================================================
target         the target whose topic it came in on (a picture: the target updated)
result         ``fused`` (a measurement) | ``negative`` (a miss) | ``rejected`` (either)
category       '' when fused; ``reinitialised`` when the belief restarted (see below); else
               ``frame_id`` (frame is not 'map'), ``non_finite`` (NaN/Inf in x, y or the 2x2
               covariance block), ``covariance`` (asymmetric, not positive definite or
               larger than 1e12: :class:`~activeloc_ros.estimation.kalman.FilterInputError`),
               ``gate`` (squared Mahalanobis distance above the chi-square gate, filter
               only), ``posterior`` (the update produced an unusable posterior, or in the
               pixel model: prior mean behind the camera, no converged MAP iterate),
               ``stamp`` (zero stamp of a
               miss, header.stamp older than the last event of this target, or more than
               ``max_future_s`` after the node's clock), ``pose`` (zero stamp of a
               measurement, no robot_pose within ``pose_tolerance_s`` of its stamp, the
               point behind the camera of that pose (pixel model or pixel noise), or the
               pose of a miss is not usable: non-finite, zero or vertical quaternion)
reason         '' when fused; else the human-readable reason
fused          measurements fused so far for this target
rejected       measurement and miss messages rejected so far for this target
last_reason    the latest rejection reason for this target ('' if none yet)
mahalanobis2   squared Mahalanobis distance of the innovation ('' if not computed)
trace          trace of the target's covariance after this event
negative       misses fused so far for this target
stamp          the message's header.stamp as '<sec>.<nanosec, 9 digits>' (on an event, the
               stamp of the cloud and estimate it published)
phase          ``search`` (the belief is a sample set) | ``filter``, after this event
=============  ============================================================================

Pose uncertainty. The robot pose's covariance over (x, y, yaw) is the message's (rows and
columns 0, 1, 5 of the 6x6) where it carries a non-zero one (Odometry,
PoseWithCovarianceStamped), else diag(``pose_stddev``^2) (default zeros: the pose is
exact, the fusion as without pose uncertainty bit for bit); with ``camera_mount`` it gives
the rig covariance S. A measurement y of covariance Q from rig centre c is fused as
y ~ N(x, Q + J S J^T), J = [I | perp(y - c)], in the world model and the sample belief
(gaussian mode); the pixel model and the pixel-mode samples add J_u S J_u^T,
J_u = d(u_L, u_R) / d(c, h) at y, to their pixel noise sigma^2 I
(:mod:`activeloc_ros.estimation.rig_pose`). A miss carries no covariance: it is fused at the
rig pose of its message, and the pose covariance does not enter the detection probability.
These terms are honest for pose errors independent between pictures; a bias constant over
the mission (a map offset) is not absorbed by them (README, "Pose uncertainty").

Pictures (``stereo/detections``). A picture names no target: the stereo front end
(:class:`~activeloc_ros.perception.frontend.StereoFrontEnd` on the mission's sensor, the
intrinsics in use, ``clutter_rate``, ``association``, the gate of ``gate_probability`` (also
with ``gate_enabled`` false: association needs a gate) and ``dropout``; the direct loop's
``detections='all'``) triangulates its detections from the rig pose of its stamp (found as
a measurement's: ``stereo/picture_pose``, else robot_pose, waiting the same way), associates
them with the targets in view and updates each one. Every target in view then gets its
usual event (cloud, estimate, ``kf`` status with result ``fused`` if the picture measured it,
else ``negative``; ``rejected`` with category ``gate`` or ``posterior`` if a tight filter
refused the detection it was given), counted as a measurement's or a miss's. The target
last named on ``observe_target`` is passed to the next picture processed and then cleared:
it is updated whatever its detection probability, so the planner always gets an outcome
event for the target it asked about. A picture processed before (its key in the book of any
target, :mod:`.kf_state`) is skipped without a status. Then ONE status ``kf/picture``, level
OK, message ``processed``, keys ``result`` (processed), ``category`` (''), ``reason``
(''), ``stamp``, ``detections`` (how many), ``associated`` (labelled with a target),
``clutter``, ``invalid`` (not triangulable: disparity below d_min), ``in_view`` (the
targets updated, comma-separated names), ``labels`` (each detection's most probable origin,
e.g. '0:T1,1:clutter,2:invalid'), ``association``, ``clutter_rate``, ``fallbacks``
(clusters jpda handed to gnn) and ``requested`` (the target passed, or ''). A refused
picture changes no belief and gets one ``kf/picture`` WARN, message ``refused``, keys
``result``, ``category``, ``reason`` and ``stamp``; categories ``frame_id`` (frame_id is
not ``camera_frame``), ``stamp`` (zero, more than ``max_future_s`` ahead, or older than the
last picture processed or any target's last event), ``cloud`` (malformed: a field missing
or of another type, sizes, a non-finite detection), ``camera_info`` (source camera_info and
no valid pair yet), ``pose`` (no robot_pose at its stamp) and ``posterior`` (the front end
raised; every belief is put back).

Status ``kf/camera_info`` (source ``camera_info``): the latest valid left/right pair is
used (:meth:`~activeloc_ros.perception.stereo_detections.StereoIntrinsics.from_projections`).
The first valid pair, and any change of it, publishes level OK, message ``received``, or
WARN ``mismatch`` when f, b or the image width differ from the mission's sensor (the
beliefs' model stays the mission's); keys ``result``, ``reason``, ``in_use``, ``focal_px``,
``baseline_m``, ``cx_left``, ``cx_right``, ``cy``, ``width``, ``height``, ``mismatch``. A
refused CameraInfo (non-finite P, image size 0) or pair (focal length <= 0, baseline <= 0,
left P[3] != 0, left and right focal lengths or image sizes differ) is ignored (the pair in
use stays) and publishes WARN ``refused`` with the reason, once per new reason (cameras
publish at frame rate); a pair whose two stamps differ is not refused but waited on (the
mate of a new calibration may be on its way), and a picture refused for want of intrinsics
names the pair's problem.

A rejected message leaves that target's belief unchanged and the node keeps running.
Restarts (category ``reinitialised``, reason saying which), so a wrong belief can never lock
a target out for good: the ``max_consecutive_rejections``-th gate rejection in a row of a
target's filter (the ones before it are rejected) restarts the filter from that
measurement, x = y, P = 10 Q (:data:`~activeloc_ros.estimation.kalman.REINIT_INFLATION`;
the pixel model restarts from its initial prior and the measurement); a measurement the
sample set cannot explain restarts the belief from it (``fused``); a miss the filter says
was nearly impossible, or that leaves it no longer tight, re-opens the search (``negative``,
phase ``search``, a new cloud). The rules are
:class:`~activeloc_ros.estimation.target_belief.TargetBelief`'s.

Parameters: ``robot_pose_type``, ``camera_mount`` (read-only) and ``pose_stddev``
(:mod:`activeloc_ros.nodes.pose_input`), ``mission`` (read-only), ``gate_enabled`` (bool,
default true), ``gate_probability`` (in [0.001, 0.99999], default 0.999: the chi-square (2
dof) quantile used as gate). Those two may change at run time and apply to every filter from
the next measurement on. ``max_consecutive_rejections`` (read-only int in [0, 1000], default
5; 0 disables the recovery). ``max_future_s`` (in [0, 1e6], default 10 s: how far a stamp
may lie ahead of the node's clock). ``measurement_model`` (read-only, ``world`` | ``pixel``,
default ``world``). ``pose_tolerance_s`` (in [0, 1], default 0.001: how far a pose's stamp
may be from a measurement's). ``noise_mode`` (read-only, ``gaussian`` | ``pixel``, default
``gaussian``), ``dropout`` (read-only, in [0, 1], default 0) and ``seed`` (read-only int >=
0, default 0): the sensor's, as the stereo_sensor node is given them; target i's samples are
seeded :func:`~activeloc_ros.estimation.target_belief.belief_seed` (seed, i).
``state_file`` (read-only, '' = none): the crash-safe state of :mod:`.kf_state`, written
after every message processed (once per picture) and restored at start. Pictures:
``clutter_rate`` (float in [0, 1e6], default 1.0: the detector's mean false detections per
picture) and ``association`` (``jpda`` | ``gnn``, default ``jpda``), both may change at run
time (the front end is rebuilt, as on a change of ``gate_probability``);
``intrinsics_source`` (read-only, ``mission`` | ``camera_info``, default ``mission``),
``camera_frame`` (read-only, default ``stereo_camera``), ``detections_qos`` (read-only,
``kept`` | ``reliable`` | ``sensor_data``, default ``kept``: the subscription's QoS, to match
a detector that publishes volatile or best effort).

Obstacles (:mod:`activeloc_ros.nodes.map_input`: ``occupied_thresh``, ``allow_unknown``,
``robot_radius_m``, read-only): the World of the mission's map at start, replaced by each
valid ``map`` message (nav_msgs/OccupancyGrid, reliable, transient local, depth 1; status
``kf/map``), is every belief's ``world``: its detection probability includes occlusion, so a
miss says nothing about what an obstacle hides. A refused map changes no belief.
"""

from collections import deque, OrderedDict
import contextlib
import functools
import time

from activeloc_ros.estimation.detection import MODES as NOISE_MODES
from activeloc_ros.estimation.kalman import (
    check_cov, chi2_gate, FilterInputError, MAX_CONSECUTIVE_REJECTIONS,
)
from activeloc_ros.estimation.pixel_filter import MIN_DEPTH_M
from activeloc_ros.estimation.rig_pose import rig_from_base
from activeloc_ros.estimation.stereo import world_to_camera
from activeloc_ros.estimation.target_belief import (
    belief_seed, BeliefUpdate, FUSED, REJECTED, SEARCH, TargetBelief,
)
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import kf_state
from activeloc_ros.nodes.conversions import (
    make_diagnostic_array, nanoseconds_to_stamp, numpy_to_cloud,
    numpy_to_pose_cov, pose_cov_to_numpy, pose_stamped_to_pose2d, stamp_is_zero,
    stamp_to_nanoseconds, stamp_to_text,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    BELIEF_QOS, belief_topic, BeliefPhase, ESTIMATE_QOS, estimate_topic, FRAME_ID,
    KF_STATUS_QOS, KF_STATUS_TOPIC, KfCategory, KfResult, MEASUREMENT_QOS, measurement_topic,
    MISS_QOS, miss_topic, NodeName, PICTURE_POSE_QOS, picture_pose_topic, StatusKey,
    StatusName,
)
from activeloc_ros.nodes.kf_pictures import PictureInput
from activeloc_ros.nodes.map_input import MapInput
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.pose_history import NONE, PoseHistory, WAIT
from activeloc_ros.nodes.pose_input import RobotPose, RobotPoseInput
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.persistence import restored_or_fresh, saved_or_logged
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2

GATE_PROBABILITY_RANGE = (0.001, 0.99999)
MEASUREMENT_MODELS = ('world', 'pixel')
POSE_TOLERANCE_RANGE = (0.0, 1.0)
MAX_PENDING = 20
POSE_WAIT_S = 1.0
"""Wall seconds a measurement without a matching pose waits for its picture_pose."""
MAX_PICTURE_POSES = 100


class KalmanFilterNode(Node):
    """
    Fuse per-target measurements and misses; publish latched beliefs and estimates.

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
        p('max_future_s', 10.0, 'Reject measurements and misses stamped more than this many '
          'seconds after the node clock.', bounds=(0.0, 1e6))
        model = p('measurement_model', 'world', "Filter after hand-over. 'world': KF on the "
                  "triangulated point and its Q; 'pixel': pixel-space estimator on (u_L, u_R) "
                  'recovered with robot_pose.', choices=MEASUREMENT_MODELS, read_only=True)
        p('pose_tolerance_s', 0.001, 'Largest stamp difference (s) between a measurement and '
          'the robot_pose it is matched with.', bounds=POSE_TOLERANCE_RANGE)
        noise = p('noise_mode', 'gaussian', "The sensor's noise mode: its detection model, "
                  'what a miss says.', choices=NOISE_MODES, read_only=True)
        dropout = p('dropout', 0.0, "The sensor's dropout: probability of no measurement "
                    'although the target is visible.', bounds=(0.0, 1.0), read_only=True)
        seed = p('seed', 0, 'Seed of the sample beliefs (target i: belief_seed(seed, i)).',
                 bounds=(0, 2 ** 31 - 1), read_only=True)
        self._state_file = p('state_file', '', 'State file (JSON) written after every '
                             'message processed and restored at start; empty: none.',
                             read_only=True)
        self._pose_input = RobotPoseInput(self, p, self._on_pose, self._reject_pose_input)
        mission = load_mission(mission_name)
        gate = self._gate_threshold()
        self._beliefs = {
            t.name: TargetBelief(t.prior_mean, t.prior_cov, mission.sensor, noise, model, gate,
                                 seed=belief_seed(seed, i), dropout=dropout,
                                 max_rejections=max_rej or None)
            for i, t in enumerate(mission.targets)}
        self._check_depth = model == 'pixel' or noise == 'pixel'
        names = list(self._beliefs)
        self._mission_sha = mission.sha256
        self._books = {name: kf_state.TargetBook() for name in names}
        self._key = None  # kf_state.message_key of the message being processed
        self._deferred = None  # statuses of a picture's events, until its one save
        self._restore()

        self._status = StatusPublisher(self)
        # Obstacles: a miss behind a wall says nothing about what is behind it (the beliefs'
        # detection probability includes occlusion).
        self._map = MapInput(self, p, mission, self._status, StatusName.KF_MAP, self._on_world)
        self._on_world(self._map.world)
        self._kf_status_pub = self.create_publisher(DiagnosticArray, KF_STATUS_TOPIC,
                                                    KF_STATUS_QOS)
        self._belief_pubs, self._estimate_pubs, self._subs = {}, {}, []
        for name in names:
            self._belief_pubs[name] = self.create_publisher(PointCloud2, belief_topic(name),
                                                            BELIEF_QOS)
            self._estimate_pubs[name] = self.create_publisher(
                PoseWithCovarianceStamped, estimate_topic(name), ESTIMATE_QOS)
            self._subs.append(self.create_subscription(
                PoseWithCovarianceStamped, measurement_topic(name),
                functools.partial(self._on_measurement, name), MEASUREMENT_QOS))
            self._subs.append(self.create_subscription(
                PoseStamped, miss_topic(name), functools.partial(self._on_miss, name),
                MISS_QOS))
            self._subs.append(self.create_subscription(
                PoseWithCovarianceStamped, picture_pose_topic(name),
                self._on_picture_pose, PICTURE_POSE_QOS))
        self._pictures = PictureInput(self, p, mission, dropout)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._poses = PoseHistory()
        self._pending = deque()  # (retry, refuse, msg, deadline or None) waiting for a pose
        self._picture_poses = OrderedDict()  # stamp ns -> (pose, S) from picture_pose
        self._pending_timer = self.create_timer(0.1, self._retry_pending)

        for name in names:
            # A restored target is published again with the stamps it had, so a planner that
            # holds them takes it as the same estimate, and any later event is newer. A prior
            # is stamped zero: it comes before every measurement, also one sent before this
            # start and kept for it by the sensor (transient local).
            book = self._books[name]
            stamp = nanoseconds_to_stamp(max(book.published_stamp, 0))
            self._publish_belief(name, stamp, searching=True)
        self._publish_kf_status()
        searching = sum(b.phase == SEARCH for b in self._beliefs.values())
        self.get_logger().info(
            f'mission {mission.name!r}: {len(names)} targets ({searching} searched with '
            f'{noise} detection, dropout {dropout:g}), {model} filters, gate '
            f'{"disabled" if gate is None else f"d^2 <= {gate:.4g}"}')

    def _on_world(self, world) -> None:
        """Give every belief the World (None: free space): its p_d includes occlusion."""
        for belief in self._beliefs.values():
            belief.world = world

    @property
    def world(self):
        """Return the World the beliefs see through (None: free space)."""
        return self._map.world

    @property
    def filters(self):
        """Return the beliefs by target name (read them; the node owns their updates)."""
        return dict(self._beliefs)

    @property
    def pictures(self) -> PictureInput:
        """Return the picture input (its front end, intrinsics and counts; read them)."""
        return self._pictures

    @property
    def fused_counts(self):
        """Return the number of measurements fused so far, by target name."""
        return {name: book.fused for name, book in self._books.items()}

    @property
    def negative_counts(self):
        """Return the number of misses fused so far, by target name."""
        return {name: b.n_negative for name, b in self._beliefs.items()}

    @property
    def pose_count(self) -> int:
        """Return the number of robot poses held for stamp matching."""
        return len(self._poses)

    def has_pose(self, stamp) -> bool:
        """Return True if a robot_pose with exactly this stamp (a Time) is held."""
        return stamp_to_nanoseconds(stamp) in self._poses

    @property
    def pending_count(self) -> int:
        """Return the number of measurements and pictures waiting for a later robot pose."""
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
            for belief in self._beliefs.values():
                belief.gate = gate  # the filter a hand-over builds
                if belief.filter is not None:
                    belief.filter.gate = gate
        self._pictures.on_parameters(parameters)

    # --- callbacks ------------------------------------------------------------------------
    def _check_stamp(self, name: str, stamp, what: str = 'stamp') -> bool:
        """Reject (and return False) a stamp older than the last event or too far ahead."""
        nanoseconds = stamp_to_nanoseconds(stamp)
        now = self.get_clock().now()
        ahead = (nanoseconds - now.nanoseconds) * 1e-9
        max_future = self.get_parameter('max_future_s').value
        if ahead > max_future:
            self._reject(name, KfCategory.STAMP, f'{what} {stamp_to_text(stamp)} is {ahead:.3g} '
                         f's in the future (max_future_s = {max_future:g})', stamp)
            return False
        last = self._books[name].last_stamp
        if nanoseconds < last:
            self._reject(name, KfCategory.STAMP,
                         f'{what} {stamp_to_text(stamp)} is older than the last event of '
                         f'this target ({last // 10 ** 9}.{last % 10 ** 9:09d})', stamp)
            return False
        return True

    def _processed_before(self, name: str, msg, what: str) -> bool:
        """Return True for a message processed already (kf_state); note its key if not."""
        self._key = kf_state.message_key(msg)
        if self._key is not None and self._key in self._books[name].seen:
            self.get_logger().debug(f'{name}: {what} {stamp_to_text(msg.header.stamp)} was '
                                    'processed before: skipped')
            return True
        return False

    def _on_measurement(self, name: str, msg: PoseWithCovarianceStamped,
                        deadline=None) -> None:
        stamp = msg.header.stamp
        if self._processed_before(name, msg, 'measurement'):
            return
        if msg.header.frame_id != FRAME_ID:
            self._reject(name, KfCategory.FRAME_ID,
                         f'frame_id must be {FRAME_ID!r}, got {msg.header.frame_id!r}', stamp)
            return
        if stamp_is_zero(stamp):
            self._reject(name, KfCategory.POSE, 'stamp is zero: no robot_pose can be matched',
                         stamp)
            return
        if not self._check_stamp(name, stamp):
            return
        try:
            y, cov = pose_cov_to_numpy(msg)
        except ValueError as exc:
            self._reject(name, KfCategory.NON_FINITE, str(exc), stamp)
            return
        found = self._pose_for(msg, functools.partial(self._on_measurement, name),
                               functools.partial(self._refuse_measurement, name), deadline)
        if found is None:
            return  # rejected, or waiting for a later pose
        pose, pose_cov = found
        belief = self._beliefs[name]
        try:
            check_cov('measurement covariance', cov)  # the same input rules in every phase
            if self._check_depth and not world_to_camera(y, *pose)[1] > MIN_DEPTH_M:
                self._reject(name, KfCategory.POSE, 'measurement is behind the camera of the '
                                                    'robot_pose at its stamp', stamp)
                return
            searching = belief.phase == SEARCH
            update = belief.detect(y, cov, *pose, pose_cov=pose_cov)
        except FilterInputError as exc:
            self._reject(name, KfCategory.COVARIANCE, str(exc), stamp)
            return
        if update.result == REJECTED:
            self._refused_update(name, stamp, searching, update)
            return
        self._books[name].fused += 1
        self._event(name, stamp, searching, update, KfResult.FUSED)

    def _on_miss(self, name: str, msg: PoseStamped) -> None:
        stamp = msg.header.stamp
        if self._processed_before(name, msg, 'miss'):
            return
        if msg.header.frame_id != FRAME_ID:
            self._reject(name, KfCategory.FRAME_ID, f'miss frame_id must be {FRAME_ID!r}, got '
                         f'{msg.header.frame_id!r}', stamp)
            return
        if stamp_is_zero(stamp):
            self._reject(name, KfCategory.STAMP, 'miss stamp is zero: a miss is stamped with '
                                                 'the pose of its picture', stamp)
            return
        if not self._check_stamp(name, stamp, 'miss stamp'):
            return
        try:
            position, yaw = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self._reject(name, KfCategory.POSE, f'miss pose unusable: {exc}', stamp)
            return
        centre, heading = rig_from_base(position, yaw, self._pose_input.mount)
        belief = self._beliefs[name]
        searching = belief.phase == SEARCH
        try:
            update = belief.miss(centre, heading)
        except FilterInputError as exc:
            self._reject(name, KfCategory.POSE, f'miss pose unusable: {exc}', stamp)
            return
        self._event(name, stamp, searching, update, KfResult.NEGATIVE)

    def _reject_pose_input(self, reason: str) -> None:
        self.get_logger().warning(f'robot_pose ignored: {reason}', throttle_duration_sec=5.0)

    def _on_pose(self, pose: RobotPose) -> None:
        if stamp_is_zero(pose.stamp):
            self._reject_pose_input('the stamp must be non-zero (it matches measurements)')
            return
        # S = 0 (an exact pose) is passed as None: the fusion without pose terms, bit for bit
        cov = pose.rig_cov if np.any(pose.rig_cov) else None
        self._poses.add(stamp_to_nanoseconds(pose.stamp), pose.centre, pose.heading, cov)
        self._retry_pending()

    def _on_picture_pose(self, msg: PoseWithCovarianceStamped) -> None:
        """Keep the robot pose the sensor sent with a measurement (matched by exact stamp)."""
        try:
            pose = self._pose_input.parse(msg)
        except ValueError as exc:
            self._reject_pose_input(f'picture_pose: {exc}')
            return
        cov = pose.rig_cov if np.any(pose.rig_cov) else None
        self._picture_poses[stamp_to_nanoseconds(pose.stamp)] = (
            (pose.centre, pose.heading), cov)
        while len(self._picture_poses) > MAX_PICTURE_POSES:
            self._picture_poses.popitem(last=False)
        self._retry_pending()

    def _retry_pending(self) -> None:
        """Try the messages waiting for a pose again (each waits again, or is done)."""
        waiting, self._pending = self._pending, deque()
        for retry, _, msg, deadline in waiting:
            retry(msg, deadline)

    def _pose_for(self, msg, retry, refuse, deadline=None):
        """
        Return ((centre (2,), heading), S (3, 3) or None) of the rig pose at msg's stamp.

        The sensor's picture_pose of that stamp, else the robot_pose nearest it. None if the
        message (a measurement or a picture) was refused or waits: for a later robot_pose,
        or (POSE_WAIT_S) for its picture_pose, which a restarted kf may receive after it.
        A waiting message is processed again by retry(msg, deadline) once a pose arrives;
        refuse(msg, reason) refuses it (no pose for its stamp).
        """
        stamp_ns = stamp_to_nanoseconds(msg.header.stamp)
        if stamp_ns in self._picture_poses:
            return self._picture_poses[stamp_ns]
        tolerance = int(round(self.get_parameter('pose_tolerance_s').value * 1e9))
        found = self._poses.lookup(stamp_ns, tolerance)
        if found.outcome == NONE:
            now = time.monotonic()
            deadline = now + POSE_WAIT_S if deadline is None else deadline
            if now < deadline:
                self._pending.append((retry, refuse, msg, deadline))
                return None
        if found.outcome == WAIT:
            if len(self._pending) >= MAX_PENDING:
                _, old_refuse, old, _ = self._pending.popleft()
                old_refuse(old, f'no robot_pose arrived for its stamp ({MAX_PENDING} '
                           f'messages waiting)')
            self._pending.append((retry, refuse, msg, deadline))
            return None
        if found.outcome == NONE:
            refuse(msg, found.reason)
            return None
        return found.pose, found.cov

    def _refuse_measurement(self, name: str, msg: PoseWithCovarianceStamped,
                            reason: str) -> None:
        """Reject a measurement that has no rig pose (it may be a waiting one: its own key)."""
        key, self._key = self._key, kf_state.message_key(msg)
        self._reject(name, KfCategory.POSE, reason, msg.header.stamp)
        self._key = key

    # --- outputs --------------------------------------------------------------------------
    def _event(self, name: str, stamp, searching: bool, update: BeliefUpdate,
               result: KfResult) -> None:
        """Publish a fused measurement or miss: cloud (if it was searching), estimate, status."""
        belief = self._beliefs[name]
        book = self._books[name]
        book.last_stamp = stamp_to_nanoseconds(stamp)
        self._mark_processed(name)
        if update.handed_over:
            self.get_logger().info(f'{name}: belief tight, handed over to the filter')
        if update.reinitialised or (update.reason and update.result != FUSED):
            self.get_logger().warning(f'{name}: {update.reason}')
        self._publish_belief(name, stamp, searching or belief.phase == SEARCH)
        self._publish_status(name, result, KfCategory.REINITIALISED if update.reinitialised
                             else KfCategory.NONE, update.reason, stamp, update.mahalanobis2)

    def _refused_update(self, name: str, stamp, searching: bool, update: BeliefUpdate) -> None:
        """Reject a detection the belief refused: its filter's gate, or the posterior."""
        belief = self._beliefs[name]
        gated = not searching and belief.gate is not None and \
            update.mahalanobis2 > belief.gate
        self._reject(name, KfCategory.GATE if gated else KfCategory.POSTERIOR,
                     update.reason, stamp, update.mahalanobis2)

    def _reject(self, name: str, category: KfCategory, reason: str, stamp,
                mahalanobis2=None) -> None:
        book = self._books[name]
        book.rejected += 1
        book.last_reason = reason
        self._mark_processed(name)
        self.get_logger().warning(f'{name}: rejected ({category}): {reason}')
        self._publish_status(name, KfResult.REJECTED, category, reason, stamp, mahalanobis2)

    def _publish_belief(self, name: str, stamp, searching: bool) -> None:
        """Publish the cloud (if the belief is, or was, a sample set) and the estimate."""
        belief = self._beliefs[name]
        self._books[name].published_stamp = stamp_to_nanoseconds(stamp)
        if searching:
            self._belief_pubs[name].publish(numpy_to_cloud(belief.cloud(), stamp, FRAME_ID))
        self._estimate_pubs[name].publish(numpy_to_pose_cov(belief.x, belief.P, stamp,
                                                            FRAME_ID))

    def _publish_status(self, name: str, result: KfResult, category: KfCategory,
                        reason: str, stamp, mahalanobis2) -> None:
        level = DiagnosticStatus.WARN if result == KfResult.REJECTED else DiagnosticStatus.OK
        belief = self._beliefs[name]
        if mahalanobis2 is not None and not np.isfinite(mahalanobis2):
            mahalanobis2 = None
        book = self._books[name]
        values = [
            (StatusKey.TARGET, name), (StatusKey.RESULT, result),
            (StatusKey.CATEGORY, category), (StatusKey.REASON, reason),
            ('fused', book.fused), ('rejected', book.rejected),
            ('last_reason', book.last_reason),
            ('mahalanobis2', '' if mahalanobis2 is None else float(mahalanobis2)),
            ('trace', float(np.trace(belief.P))), ('negative', belief.n_negative),
            (StatusKey.STAMP, stamp_to_text(stamp)),
            (StatusKey.PHASE, BeliefPhase(belief.phase))]
        status = self._status.make(StatusName.KF, level, result, values)
        book.last_status = (status.level[0], status.message,
                            [(kv.key, kv.value) for kv in status.values])
        if self._deferred is not None:
            self._deferred.append(status)  # a picture: sent after its one save
            return
        self._save()  # before anything says what happened: a restart then knows it too
        self._status.send(status)
        self._publish_kf_status()

    @contextlib.contextmanager
    def _one_save(self):
        """
        Save the state once for every event inside, then send their statuses in order.

        A picture updates several targets: one write holds all of them (with the picture's
        key in each one's book), so a restart finds the picture whole or not at all.
        """
        self._deferred = []
        try:
            yield
        finally:
            deferred, self._deferred = self._deferred, None
            if deferred:
                self._save()
                for status in deferred:
                    self._status.send(status)
                self._publish_kf_status()

    def _publish_kf_status(self) -> None:
        """Publish the last status of every target that has one on kf/status (latched)."""
        statuses = [self._status.make(StatusName.KF, level, message, values)
                    for level, message, values in
                    (b.last_status for b in self._books.values() if b.last_status)]
        if statuses:
            self._kf_status_pub.publish(make_diagnostic_array(
                statuses, self.get_clock().now().to_msg()))

    # --- state file -----------------------------------------------------------------------
    def _mark_processed(self, name: str) -> None:
        """Note the message being processed (its key) as processed."""
        if self._key is not None:
            self._books[name].seen.add(self._key)

    def _save(self) -> None:
        if self._state_file:
            saved_or_logged(lambda: kf_state.save(self._state_file, self._mission_sha,
                                                  self._beliefs, self._books),
                            self.get_logger())

    def _restore(self) -> None:
        if not self._state_file:
            return
        log = self.get_logger()
        books = restored_or_fresh(self._state_file, lambda: kf_state.load(
            self._state_file, self._mission_sha, self._beliefs), log)
        if books is None:
            return
        self._books = books
        log.info(f'restored from {self._state_file}: ' + ', '.join(
            f'{name} {b.fused} fused, {self._beliefs[name].n_negative} negative'
            for name, b in books.items()))


def main(args=None):
    """Run the kf node until shutdown."""
    run_node(KalmanFilterNode, NodeName.KF.value, args)


if __name__ == '__main__':
    main()
