"""
Simulated stereo camera: node ``stereo_sensor``.

On each ``observe_target`` request (std_msgs/String, the target name) the node measures the
TRUE position of that target (the mission's ``true_position``; a target without one is
measured at its prior mean, and a WARN status says so at start) from the first
``robot_pose`` received after the request (the latest one if none arrives within
``fresh_pose_timeout_s``), with
:meth:`activeloc_ros.estimation.stereo.StereoModel.simulate`, and publishes the result. Waiting
for a fresh pose makes the picture come from where the requester saw the robot arrive: in
separate processes the request can overtake the last pose of the drive.

Robot pose input (:mod:`activeloc_ros.nodes.pose_input`): ``robot_pose_type``
(PoseStamped, Odometry or PoseWithCovarianceStamped), ``camera_mount`` [x, y, yaw] of the
rig in the base frame (rig centre c = p + Rz(yaw) m_xy, heading h = yaw + m_yaw), and
``pose_stddev`` (the covariance a picture_pose carries where robot_pose has none; the kf
fuses it). ``robot_pose`` is the pose
the robot BELIEVES it has. If robot_sim publishes its ground truth on ``sim/true_pose``
(PoseStamped, same stamps as robot_pose), the picture is taken from the TRUE rig pose of the
same stamp (visibility, dropout and pixel noise from the truth) and the camera-frame point is
expressed in the world with the BELIEVED rig pose, y = c_b + R(h_b) [X, Z], with Q the
model's at the believed pose: what a stereo front end on a robot with pose error reports.
Until a true pose has ever been received the believed pose is the truth (a real robot with
this simulated sensor; the behaviour without pose noise, bit for bit). Once true poses
arrive, a request waits (up to ``fresh_pose_timeout_s``) for the true pose of the stamp it
is served with; after that it uses the latest true pose, and ``detail`` says so.

Camera mode (``report_all`` true). Each picture reports EVERY target in view and clutter,
as a real camera and detector do, instead of one target's measurement or miss: it is
:func:`activeloc_ros.perception.camera_sim.simulate_picture` (sensor model, the intrinsics
of the mission's sensor, the truths and noise streams in mission order, the true rig, the
dropout and clutter streams, ``noise_mode``, ``dropout``, ``clutter_rate``, the believed
rig), the very call of :func:`activeloc_ros.direct_loop.run_mission` with
``detections='all'``, so a node mission and a direct-loop mission draw the same pictures.
A request is served as above (fresh pose, true pose of its stamp) and gets its status; with
``rate_hz`` > 0 the node also takes pictures on a timer of the node clock, while the robot
drives or stands, from the latest robot_pose and the true pose of its stamp (the latest true
pose if that one is not here), at most one per robot_pose (a timer picture is skipped while
no robot_pose newer than the last picture's has arrived, so no two pictures share a stamp
unless a request timed out waiting), and without a status. Each picture publishes, in this
order, ``stereo/picture_pose``, the left and right ``camera_info``, then
``stereo/detections``; a picture of nothing is the empty cloud, published all the same (it
says nothing was seen). The per-target topics are not created in this mode, nor the camera
topics in the other; with ``report_all`` false a non-zero ``rate_hz`` is ignored and says
so in a WARN ``stereo_sensor/config`` status (at start, and on each non-zero update).

Topics (relative names, QoS from :mod:`activeloc_ros.nodes.interface`):

* subscribes ``robot_pose`` (type ``robot_pose_type``, frame ``map``; the latest valid one
  is kept), ``sim/true_pose`` (geometry_msgs/PoseStamped, frame ``map``; the last 200
  kept) and ``observe_target`` (std_msgs/String);
* publishes ``targets/<name>/measurement`` (geometry_msgs/PoseWithCovarianceStamped, frame
  ``map``, stamp = the stamp of the pose it was taken from, or now if that stamp is zero;
  covariance layout as in :mod:`activeloc_ros.nodes.conversions`), just after
  ``targets/<name>/picture_pose`` (geometry_msgs/PoseWithCovarianceStamped, same stamp: the
  believed base pose as received and its (x, y, yaw) covariance, the message's or
  ``pose_stddev``'s), so a kf that was down when the pose came still has it;
* publishes ``targets/<name>/miss`` (geometry_msgs/PoseStamped, frame ``map``) for every
  picture of that target that measured nothing (not visible, dropout,
  or a measured disparity below d_min): the believed BASE pose it was taken from, x, y
  and quaternion as received on ``robot_pose`` (the kf applies ``camera_mount``), with the
  same stamp as a measurement would have. A miss is information (README, "Misses are
  information"): the kf node fuses it.
  A refused observation (``error``) took no picture and publishes no miss. The three are
  reliable, transient local, depth 10: this node keeps its last ten pictures for a kf that
  starts late or restarts;
* with ``report_all`` instead of the three: ``stereo/picture_pose``
  (geometry_msgs/PoseWithCovarianceStamped, frame ``map``: the believed base pose and its
  covariance, as ``targets/<name>/picture_pose``; reliable, transient local, depth 10),
  ``stereo/left/camera_info`` and ``stereo/right/camera_info`` (sensor_msgs/CameraInfo of
  :meth:`~activeloc_ros.perception.stereo_detections.StereoIntrinsics.from_sensor`: its
  projection matrices, width and height, rectified, no distortion; reliable, transient
  local, depth 1, which a best-effort subscriber matches too) and ``stereo/detections``
  (sensor_msgs/PointCloud2 of :func:`~activeloc_ros.nodes.conversions.detections_to_cloud`:
  (u_L, v, u_R) image pixels, detections of targets and clutter in random order, unlabelled;
  reliable, transient local, depth 10). All four carry the stamp a measurement would (the
  pose's, or now if it is zero); camera_info and detections the frame ``camera_frame``;
* publishes ``diagnostics`` (diagnostic_msgs/DiagnosticArray, one status per array).

Diagnostics contract. Every ``observe_target`` message gets exactly ONE status named
``stereo_sensor`` (hardware_id = the node's fully qualified name), published after the
measurement (on a hit) or the miss message (on a miss), with these keys, all values strings,
in this order:

==============  ==========================================================================
key             value
==============  ==========================================================================
target          the requested name, as received
result          ``hit`` | ``miss`` | ``error``
reason          hit: ``''``; miss: ``not visible`` | ``occluded`` | ``dropout``;
                error: ``unknown target`` | ``no robot pose``
observation     1, 2, 3, ...: count of observe_target messages received by this node
stamp           float seconds of the pose used (miss / hit), ``''`` on error
detail          free text ('' when there is nothing to add)
detections      ``report_all`` only: the number of detections in the picture (targets and
                clutter), ``''`` on error
clutter         ``report_all`` only: how many of them are false, ``''`` on error
==============  ==========================================================================

With ``report_all`` the result is about the requested target in its picture: ``hit`` if it
was detected, else ``miss`` with ``not visible`` (from the true rig; in ``pixel`` mode also a
measured disparity below d_min, detail says so) or ``dropout`` (visible, dropped); no
measurement or miss message is published (the status follows the picture's detections), and
timer pictures get no status.

Levels and messages: hit -> OK, 'measurement'; miss -> WARN, 'no measurement'; error ->
ERROR, 'observation refused'. ``not visible`` means outside the field of view, behind the
rig, or beyond the disparity limit; in ``pixel`` mode a measured disparity below d_min is
also ``not visible`` (detail says so). ``occluded`` means visible but with no free line of
sight on the map (an obstacle cell touches the segment from the rig centre to the target,
the target's own cell spared: :func:`~activeloc_ros.perception.camera_sim.in_sight`).
``dropout`` happens with probability ``dropout`` when the target is in sight. A subscriber
that counts results filters ``status.name == 'stereo_sensor'`` and reads ``result``; other
status names this node uses (``stereo_sensor/config`` at start and for an ignored
``rate_hz``, ``stereo_sensor/input`` for a rejected robot_pose or sim/true_pose) never carry
a ``result`` key.

Obstacles (:mod:`activeloc_ros.nodes.map_input`; ``occupied_thresh``, ``allow_unknown``,
``robot_radius_m``, read-only): the World of the mission's map at start, replaced by each
valid ``map`` message (nav_msgs/OccupancyGrid, reliable, transient local, depth 1; status
``stereo_sensor/map``). A target is seen only with a free line of sight from the TRUE rig:
a requested observation of an occluded target is a miss with reason ``occluded`` (one
dropout number is still drawn, so the streams stay those of the direct loop), and a
``report_all`` picture is :func:`~activeloc_ros.perception.camera_sim.simulate_picture` with
the World (occluded targets are not detected). Without a map nothing is occluded.

Parameters: ``mission`` (read-only), ``noise_mode`` ('gaussian' | 'pixel', may change at run
time), ``seed`` (read-only int >= 0), ``dropout`` (probability in [0, 1]),
``fresh_pose_timeout_s`` (in [0, 60], default 0.5), ``report_all`` (read-only bool,
default false: the camera mode above), ``clutter_rate`` (in [0, 100], default 0: Poisson
mean of false detections per picture, ``report_all`` only), ``rate_hz`` (in [0, 100],
default 0 = on request only: timer pictures, ``report_all`` only; may change at run time),
``camera_frame`` (read-only, not empty, default 'stereo_camera': frame_id of detections and
camera_info), ``state_file`` (read-only, '' = none: the random streams (clutter's too), the
observation count, its own log of hits and misses per target, the last ten pictures of
each and, with ``report_all``, the last ten detection pictures with their picture_pose,
written atomically after every picture and restored at start, when the pictures are
published again; a file holding the other mode's pictures is refused;
:mod:`activeloc_ros.persistence`). With ``report_all`` the log counts, per target, the
pictures (timer ones included) that detected it (hits) and those that did not (misses).
Random streams: one noise generator per target, one dropout generator and one clutter
generator, derived from the seed exactly as the direct loop does
(:func:`activeloc_ros.direct_loop.noise_streams`,
:func:`~activeloc_ros.direct_loop.dropout_stream`,
:func:`~activeloc_ros.perception.camera_sim.clutter_stream`). Without ``report_all`` one
dropout number is drawn per observation of a known target with a pose (the clutter stream is
unused), so a run is reproducible from the seed and the request sequence, and a target's
n-th measurement draws the same noise whatever the planner does elsewhere. With
``report_all`` each picture (request or timer, in the order they are taken) draws as
:mod:`activeloc_ros.perception.camera_sim` says: per visible target in mission order a
dropout number and, if kept, its noise; then the clutter count, positions and order.
"""

import collections
import copy
import time
from typing import Optional

from activeloc_ros.direct_loop import dropout_stream, noise_streams
from activeloc_ros.estimation.detection import MODES as NOISE_MODES
from activeloc_ros.estimation.rig_pose import rig_from_base
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import (
    camera_info_message, COV_XY_INDICES, detections_to_cloud, nanoseconds_to_stamp,
    numpy_to_pose_cov, pose2d_to_pose_stamped, pose_stamped_to_pose2d, restamped_pose,
    stamp_is_zero, stamp_to_nanoseconds, stamp_to_seconds,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    CAMERA_FRAME_ID, CAMERA_INFO_PUBLISHER_QOS, DETECTIONS_QOS, DETECTIONS_TOPIC, FRAME_ID,
    LEFT_CAMERA_INFO_TOPIC, MEASUREMENT_QOS, measurement_topic, MISS_QOS, miss_topic,
    NodeName, OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC, PICTURE_POSE_QOS,
    picture_pose_topic, RIGHT_CAMERA_INFO_TOPIC, SensorReason, SensorResult, StatusKey,
    StatusName, STEREO_PICTURE_POSE_TOPIC, TRUE_POSE_QOS, TRUE_POSE_TOPIC,
)
from activeloc_ros.nodes.map_input import MapInput
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.pose_input import (
    picture_pose_message, POSE_COV_INDICES, RobotPose, RobotPoseInput,
)
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.perception.camera_sim import clutter_stream, in_sight, simulate_picture
from activeloc_ros.perception.stereo_detections import CLUTTER, StereoIntrinsics
from activeloc_ros.persistence import (
    read_state, restore_rng, restored_or_fresh, rng_state, saved_or_logged, StateError,
    StateReader, write_state,
)
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped, Quaternion
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_msgs.msg import String

TRUE_POSE_HISTORY = 200
"""True poses kept for matching by stamp (2 s of a 100 Hz robot_sim)."""

SENSOR_KIND = 'stereo_sensor'
HIT_NUMBERS = 21  # measurement x, y, 2x2 covariance; robot pose x, y, quaternion, 3x3 cov
PICTURE_POSE_NUMBERS = 15  # a detection picture's robot pose x, y, quaternion, 3x3 cov


# Level and message of a stereo_sensor status, by result.
RESULT_LEVELS = {
    SensorResult.HIT: (DiagnosticStatus.OK, 'measurement'),
    SensorResult.MISS: (DiagnosticStatus.WARN, 'no measurement'),
    SensorResult.ERROR: (DiagnosticStatus.ERROR, 'observation refused'),
}


class StereoSensorNode(Node):
    """
    Answer observe_target requests with simulated stereo measurements.

    :param kwargs: forwarded to :class:`rclpy.node.Node`.
    """

    def __init__(self, **kwargs):
        super().__init__(NodeName.STEREO_SENSOR.value, **kwargs)
        p = NodeParameters(self).declare
        mission_name = p('mission', 'hex10', 'Mission preset name or YAML path (sensor, true '
                         'positions).', read_only=True)
        p('noise_mode', 'gaussian', 'Measurement noise model.', choices=NOISE_MODES)
        seed = p('seed', 0, 'Seed of the noise and dropout generators.',
                 bounds=(0, 2 ** 31 - 1), read_only=True)
        p('dropout', 0.0, 'Probability of no measurement although the target is visible.',
          bounds=(0.0, 1.0))
        self._state_file = p('state_file', '', 'State file (JSON) of the random streams, '
                             'counts and last pictures, restored at start; empty: none.',
                             read_only=True)
        p('fresh_pose_timeout_s', 0.5, 'Wall seconds an observation waits for a robot_pose '
          'newer than the request (and its sim/true_pose) before it uses the latest one.',
          bounds=(0.0, 60.0))
        self._report_all = p('report_all', False, 'Publish the detections of every visible '
                             'target and clutter on stereo/detections (with '
                             'stereo/picture_pose and camera_info) instead of per-target '
                             'measurement or miss.', read_only=True)
        p('clutter_rate', 0.0, 'Poisson mean number of false detections per picture '
          '(report_all).', bounds=(0.0, 100.0))
        rate_hz = p('rate_hz', 0.0, 'Also take pictures at this rate (node clock), at most one '
                    'per robot_pose; 0: on request only. report_all only (ignored, with a '
                    'WARN, otherwise).', bounds=(0.0, 100.0))
        self._camera_frame = p('camera_frame', CAMERA_FRAME_ID, 'frame_id of '
                               'stereo/detections and camera_info.', read_only=True,
                               check=lambda v: '' if v.strip() else 'must not be empty')
        self._pose_input = RobotPoseInput(self, p, self._on_pose, self._reject_pose)

        mission = load_mission(mission_name)
        self._model = StereoModel(mission.sensor)
        # The same streams as the direct loop (core.mission_sim), so a node mission and a
        # direct-loop mission with the same seed draw the same noise.
        self._noise_rngs = dict(zip((t.name for t in mission.targets),
                                    noise_streams(seed, mission.n_targets)))
        self._dropout_rng = dropout_stream(seed)
        # The direct loop's camera stream (detections='all'): false detections and order.
        self._clutter_rng = clutter_stream(seed)
        self._intrinsics = StereoIntrinsics.from_sensor(mission.sensor)
        self._truth = {}
        without_truth = []
        for target in mission.targets:
            if target.true_position is None:
                without_truth.append(target.name)
                self._truth[target.name] = np.array(target.prior_mean, dtype=float)
            else:
                self._truth[target.name] = np.array(target.true_position, dtype=float)
        self._truth_array = np.array(list(self._truth.values()))  # (M, 2), mission order
        self._pose: Optional[RobotPose] = None  # the latest valid robot_pose (believed)
        self._fresh = False  # a robot_pose arrived after the oldest pending request
        self._truths = collections.OrderedDict()  # stamp ns -> (centre (2,), heading) true rig
        self._observations = 0
        self._pending = collections.deque()  # (target, observation, wall time) to measure
        self._mission_sha = mission.sha256
        self._hits = dict.fromkeys(self._truth, 0)
        self._misses = dict.fromkeys(self._truth, 0)
        # The last pictures of each target (kind, stamp ns, numbers), sent again after a
        # restart: what the transient-local history held when the process died.
        self._sent = {name: collections.deque(maxlen=MEASUREMENT_QOS.depth)
                      for name in self._truth}
        # The last detection pictures (stamp ns, robot pose numbers, detections), likewise.
        self._pictures = collections.deque(maxlen=DETECTIONS_QOS.depth)
        self._last_picture_ns = None  # pose stamp of the last picture (one per pose on a timer)

        self._status = StatusPublisher(self)
        self._map = MapInput(self, p, mission, self._status, StatusName.STEREO_SENSOR_MAP,
                             lambda world: None)  # read at each picture
        # A camera reporting every target has no per-target topics, and the other mode no
        # camera topics: each mode's graph is only what it publishes.
        names = () if self._report_all else tuple(self._truth)
        self._measurement_pubs = {
            name: self.create_publisher(PoseWithCovarianceStamped, measurement_topic(name),
                                        MEASUREMENT_QOS)
            for name in names}
        self._miss_pubs = {name: self.create_publisher(PoseStamped, miss_topic(name), MISS_QOS)
                           for name in names}
        self._picture_pose_pubs = {
            name: self.create_publisher(PoseWithCovarianceStamped, picture_pose_topic(name),
                                        PICTURE_POSE_QOS)
            for name in names}
        if self._report_all:
            self._stereo_pose_pub = self.create_publisher(
                PoseWithCovarianceStamped, STEREO_PICTURE_POSE_TOPIC, PICTURE_POSE_QOS)
            self._camera_info_pubs = [
                self.create_publisher(CameraInfo, topic, CAMERA_INFO_PUBLISHER_QOS)
                for topic in (LEFT_CAMERA_INFO_TOPIC, RIGHT_CAMERA_INFO_TOPIC)]
            self._detections_pub = self.create_publisher(PointCloud2, DETECTIONS_TOPIC,
                                                         DETECTIONS_QOS)
        self._true_pose_sub = self.create_subscription(PoseStamped, TRUE_POSE_TOPIC,
                                                       self._on_true_pose, TRUE_POSE_QOS)
        self._observe_sub = self.create_subscription(String, OBSERVE_TARGET_TOPIC,
                                                     self._on_observe, OBSERVE_TARGET_QOS)
        self._pending_timer = self.create_timer(0.05, self._on_pending_timer)
        self._rate_timer = None
        self._restore()

        config = [('mission', mission.name), ('targets', ','.join(self._truth)),
                  ('no_true_position', ','.join(without_truth)), ('seed', seed)]
        warnings = []
        if without_truth:
            message = 'targets without true_position are measured at their prior mean'
            self.get_logger().warning(f'{message}: {", ".join(without_truth)}')
            warnings.append(message)
        if self._report_all:
            config += [('report_all', True),
                       ('clutter_rate', self.get_parameter('clutter_rate').value),
                       ('rate_hz', rate_hz), ('camera_frame', self._camera_frame)]
            self._set_rate(rate_hz)
        elif rate_hz:
            config.append(('rate_hz', rate_hz))
            warnings.append(self._rate_ignored(rate_hz))
        if warnings:
            self._status.publish(StatusName.STEREO_SENSOR_CONFIG, DiagnosticStatus.WARN,
                                 '; '.join(warnings), config)
        else:
            self._status.publish(StatusName.STEREO_SENSOR_CONFIG, DiagnosticStatus.OK,
                                 'started', config)
        self.add_post_set_parameters_callback(self._on_parameters_set)

    # --- callbacks ------------------------------------------------------------------------
    def _on_pose(self, pose: RobotPose) -> None:
        self._pose = pose
        self._fresh = True
        self._serve_pending()

    def _on_true_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id != FRAME_ID:
            self._reject_pose(f'sim/true_pose frame_id must be {FRAME_ID!r}, got '
                              f'{msg.header.frame_id!r}', 'sim/true_pose')
            return
        try:
            position, yaw = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self._reject_pose(f'sim/true_pose: {exc}', 'sim/true_pose')
            return
        self._truths[stamp_to_nanoseconds(msg.header.stamp)] = rig_from_base(
            position, yaw, self._pose_input.mount)
        while len(self._truths) > TRUE_POSE_HISTORY:
            self._truths.popitem(last=False)
        self._serve_pending()

    def _true_rig(self, pose: RobotPose):
        """Return the true rig (centre, heading) at pose's stamp; None if not (yet) received."""
        if not self._truths:
            return pose.centre, pose.heading  # no ground truth: the belief is the truth
        return self._truths.get(stamp_to_nanoseconds(pose.stamp))

    def _serve_pending(self) -> None:
        """Measure the requests waiting for a fresh pose, once its true pose is here too."""
        if not self._fresh or self._true_rig(self._pose) is None:
            return
        while self._pending:
            self._measure(*self._pending.popleft()[:2])

    def _on_observe(self, msg: String) -> None:
        self._observations += 1
        name = msg.data
        if name not in self._truth:
            self._publish_result(name, SensorResult.ERROR, SensorReason.UNKNOWN_TARGET, '',
                                 f'known targets: {", ".join(self._truth)}')
            return
        if self._pose is None:
            self._publish_result(name, SensorResult.ERROR, SensorReason.NO_ROBOT_POSE, '',
                                 'no valid robot_pose received yet')
            return
        # Take the picture from the next robot_pose, not the one in hand: the requester saw
        # the robot arrive on a pose this node may not have received yet (separate
        # processes deliver the two topics in no fixed order).
        if not self._pending:
            self._fresh = False  # only a robot_pose received from now on is fresh
        self._pending.append((name, self._observations, time.monotonic()))

    def _on_pending_timer(self) -> None:
        """Serve requests that waited too long for a new pose from the latest one."""
        wait = self.get_parameter('fresh_pose_timeout_s').value
        now = time.monotonic()
        while self._pending and now - self._pending[0][2] >= wait:
            self._measure(*self._pending.popleft()[:2])

    def _picture_rig(self, pose: RobotPose):
        """Return (stamp, true rig (centre, heading), note) of a picture from `pose`."""
        stamp = pose.stamp
        if stamp_is_zero(stamp):
            stamp = self.get_clock().now().to_msg()
        note = ''
        true_rig = self._true_rig(pose)
        if true_rig is None:  # waited fresh_pose_timeout_s for it (or a timer): the latest
            true_rig = next(reversed(self._truths.values()))
            note = 'no sim/true_pose with this stamp: the latest one used; '
        return stamp, true_rig, note

    def _measure(self, name: str, observation: int) -> None:
        pose = self._pose
        self._fresh = False
        stamp, true_rig, note = self._picture_rig(pose)
        stamp_text = repr(stamp_to_seconds(stamp))
        if self._report_all:
            self._observe_in_picture(name, observation, pose, stamp, true_rig, note)
            return
        centre, heading = true_rig
        truth = self._truth[name]
        dropped = self._dropout_rng.random() < self.get_parameter('dropout').value
        miss = None  # (reason, detail) of a picture that measured nothing
        if not bool(self._model.visible(truth, centre, heading)):
            miss = SensorReason.NOT_VISIBLE, ''
        elif not in_sight(self._model, truth, centre, heading, world=self._map.world):
            miss = SensorReason.OCCLUDED, ''
        elif dropped:
            miss = SensorReason.DROPOUT, ''
        else:
            mode = self.get_parameter('noise_mode').value
            # The picture from the true rig, expressed with the believed one.
            measured = self._model.simulate(truth, centre, heading, self._noise_rngs[name],
                                            mode=mode, believed=(pose.centre, pose.heading))
            if measured is None:
                miss = (SensorReason.NOT_VISIBLE,
                        'measured disparity below min_disparity_px (pixel noise)')
        if miss is not None:
            base = PoseStamped()
            base.pose = pose.pose  # the believed base pose as received
            msg = restamped_pose(base, stamp, FRAME_ID)
            self._miss_pubs[name].publish(msg)
            self._misses[name] += 1
            self._record(name, 'miss', stamp, msg)
            self._publish_result(name, SensorResult.MISS, miss[0], stamp_text,
                                 (note + miss[1]).rstrip('; '), observation)
            return
        y, cov = measured
        # The robot pose of the picture first, kept with it: a kf that restarts after this
        # finds it even if it never received that robot_pose.
        base = picture_pose_message(pose.pose, pose.cov, stamp)
        self._picture_pose_pubs[name].publish(base)
        msg = numpy_to_pose_cov(y, cov, stamp, FRAME_ID)
        self._measurement_pubs[name].publish(msg)
        self._hits[name] += 1
        self._record(name, 'hit', stamp, msg, base)
        self._publish_result(name, SensorResult.HIT, SensorReason.NONE, stamp_text,
                             f'{note}noise_mode {mode}', observation)

    # --- report_all: pictures of every target in view -------------------------------------
    def _observe_in_picture(self, name: str, observation: int, pose: RobotPose, stamp,
                            true_rig, note: str) -> None:
        """Take a picture for an observe_target request; its status is about `name`."""
        picture, seen, by_dropout, mode = self._take_picture(pose, stamp, true_rig)
        i = list(self._truth).index(name)
        extra = [('detections', len(picture.labels)),
                 ('clutter', int(np.sum(picture.labels == CLUTTER)))]
        stamp_text = repr(stamp_to_seconds(stamp))
        if i in picture.detected:
            self._publish_result(name, SensorResult.HIT, SensorReason.NONE, stamp_text,
                                 f'{note}noise_mode {mode}', observation, extra)
            return
        if i not in seen:
            in_view = bool(self._model.visible(self._truth_array[i], *true_rig))
            reason = SensorReason.OCCLUDED if in_view else SensorReason.NOT_VISIBLE
            text = ''
        elif i in by_dropout:
            reason, text = SensorReason.DROPOUT, ''
        else:  # visible, not dropped, yet lost: the measured disparity (pixel noise)
            reason = SensorReason.NOT_VISIBLE
            text = 'measured disparity below min_disparity_px (pixel noise)'
        self._publish_result(name, SensorResult.MISS, reason, stamp_text,
                             (note + text).rstrip('; '), observation, extra)

    def _on_rate_timer(self) -> None:
        """Take a picture from the latest pose, unless the last picture was taken from it."""
        pose = self._pose
        if pose is None:
            return
        if not stamp_is_zero(pose.stamp) and \
                stamp_to_nanoseconds(pose.stamp) == self._last_picture_ns:
            return  # no new robot_pose: a second picture would repeat its stamp
        stamp, true_rig, _ = self._picture_rig(pose)
        self._take_picture(pose, stamp, true_rig)

    def _take_picture(self, pose: RobotPose, stamp, true_rig):
        """
        Simulate and publish one picture of every target; return what the status needs.

        :returns: (SimulatedPicture, indices of the targets in sight of the true rig (visible
            and, with a map, a free line of sight), those of them the dropout stream dropped,
            noise mode).
        """
        mode = self.get_parameter('noise_mode').value
        dropout = self.get_parameter('dropout').value
        centre, heading = true_rig
        world = self._map.world
        seen = [i for i, truth in enumerate(self._truth_array)
                if in_sight(self._model, truth, centre, heading, world=world)]
        # simulate_picture draws one dropout number per target in sight, in mission order:
        # the same draws from a copy tell a dropout from a loss to pixel noise.
        ahead = copy.deepcopy(self._dropout_rng)
        by_dropout = {i for i in seen if ahead.random() < dropout}
        # Exactly direct_loop.run_mission(detections='all')'s call, on the same streams.
        picture = simulate_picture(self._model, self._intrinsics, self._truth_array,
                                   (centre, heading), list(self._noise_rngs.values()),
                                   self._dropout_rng, self._clutter_rng, mode, dropout,
                                   self.get_parameter('clutter_rate').value,
                                   (pose.centre, pose.heading), world=world)
        base = picture_pose_message(pose.pose, pose.cov, stamp)
        self._publish_picture(base, picture.detections, stamp)
        self._last_picture_ns = None if stamp_is_zero(pose.stamp) else \
            stamp_to_nanoseconds(pose.stamp)
        for i, name in enumerate(self._truth):
            if i in picture.detected:
                self._hits[name] += 1
            else:
                self._misses[name] += 1
        self._pictures.append((stamp_to_nanoseconds(stamp), _pose_numbers(base),
                               picture.detections.tolist()))
        self._save()
        return picture, seen, by_dropout, mode

    def _publish_picture(self, base: PoseWithCovarianceStamped, detections, stamp) -> None:
        """Publish picture_pose, the two camera_info and the detections, in this order."""
        self._stereo_pose_pub.publish(base)
        width, height = self._intrinsics.width, self._intrinsics.height
        for pub, P in zip(self._camera_info_pubs, self._intrinsics.projection_matrices()):
            pub.publish(camera_info_message(P, width, height, stamp, self._camera_frame))
        self._detections_pub.publish(
            detections_to_cloud(detections, stamp, self._camera_frame))

    # --- rate_hz --------------------------------------------------------------------------
    def _set_rate(self, rate_hz: float) -> None:
        if self._rate_timer is not None:
            self.destroy_timer(self._rate_timer)
            self._rate_timer = None
        if rate_hz > 0.0:
            self._rate_timer = self.create_timer(1.0 / rate_hz, self._on_rate_timer)

    def _rate_ignored(self, rate_hz: float) -> str:
        message = f'rate_hz {rate_hz!r} is ignored: pictures on a timer need report_all'
        self.get_logger().warning(message)
        return message

    def _on_parameters_set(self, parameters) -> None:
        """Follow a new rate_hz (the values were checked by NodeParameters already)."""
        for parameter in parameters:
            if parameter.name != 'rate_hz':
                continue
            if self._report_all:
                self._set_rate(parameter.value)
            elif parameter.value:
                self._status.publish(StatusName.STEREO_SENSOR_CONFIG, DiagnosticStatus.WARN,
                                     self._rate_ignored(parameter.value),
                                     [('rate_hz', parameter.value)])

    # --- state file -----------------------------------------------------------------------
    def _record(self, name: str, kind: str, stamp, msg, base=None) -> None:
        """Keep a picture just published, then write the state file (its own log)."""
        if kind == 'hit':
            numbers = [msg.pose.pose.position.x, msg.pose.pose.position.y,
                       *(msg.pose.covariance[i] for i in COV_XY_INDICES), *_pose_numbers(base)]
        else:
            q = msg.pose.orientation
            numbers = [msg.pose.position.x, msg.pose.position.y, q.x, q.y, q.z, q.w]
        self._sent[name].append((kind, stamp_to_nanoseconds(stamp), [float(v) for v in numbers]))
        self._save()

    def _save(self) -> None:
        """Write the state file (if there is one): streams, counts, last pictures."""
        if not self._state_file:
            return
        payload = {
            'observations': self._observations, 'hits': dict(self._hits),
            'misses': dict(self._misses), 'dropout_rng': rng_state(self._dropout_rng),
            'noise_rngs': {n: rng_state(r) for n, r in self._noise_rngs.items()},
            'sent': {n: [[k, t, v] for k, t, v in d] for n, d in self._sent.items()},
            'clutter_rng': rng_state(self._clutter_rng),
            'pictures': [[t, v, d] for t, v, d in self._pictures]}
        saved_or_logged(lambda: write_state(self._state_file, SENSOR_KIND, self._mission_sha,
                                            payload), self.get_logger())

    def _restore(self) -> None:
        if not self._state_file:
            return
        log = self.get_logger()
        restored = restored_or_fresh(self._state_file, lambda: read_state(
            self._state_file, SENSOR_KIND, self._mission_sha, restore=self._read_payload),
            log)
        if restored is None:
            return
        sent, pictures = restored
        # Publish the last pictures again, oldest first: a kf that missed them (it was
        # down when they were sent, and this process died with its history) gets them; one
        # that has them skips them by stamp.
        for stamp_ns, name, kind, numbers in sorted(sent):
            stamp = nanoseconds_to_stamp(stamp_ns)
            if kind == 'hit':
                x, y, *cov = numbers[:6]
                self._picture_pose_pubs[name].publish(picture_pose_message(
                    _pose_of(numbers[6:12]), np.reshape(numbers[12:], (3, 3)), stamp))
                self._measurement_pubs[name].publish(numpy_to_pose_cov(
                    [x, y], np.reshape(cov, (2, 2)), stamp, FRAME_ID))
            else:
                msg = pose2d_to_pose_stamped([numbers[0], numbers[1]], 0.0, stamp, FRAME_ID)
                msg.pose.orientation = Quaternion(x=numbers[2], y=numbers[3], z=numbers[4],
                                                  w=numbers[5])
                self._miss_pubs[name].publish(msg)
        for stamp_ns, numbers, detections in pictures:  # report_all's, oldest first
            stamp = nanoseconds_to_stamp(stamp_ns)
            self._publish_picture(picture_pose_message(
                _pose_of(numbers), np.reshape(numbers[6:], (3, 3)), stamp), detections, stamp)
        log.info(f'restored from {self._state_file}: {self._observations} observations, '
                 f'hits {self._hits}, {len(sent) + len(pictures)} pictures sent again')

    def _read_payload(self, payload) -> tuple:
        """Check every field of a state payload, then apply it; return (sent, pictures)."""
        reader = StateReader(payload, 'stereo_sensor')
        names = list(self._truth)
        observations = reader.integer('observations', 0)
        counts = {}
        for key in ('hits', 'misses'):
            sub = reader.sub(key)
            if sorted(sub.tree) != sorted(names):
                raise StateError(f'{sub.where}: targets {sorted(sub.tree)}, the mission has '
                                 f'{sorted(names)}')
            counts[key] = {n: sub.integer(n, 0) for n in names}
        apply = [restore_rng(reader, 'dropout_rng', self._dropout_rng)]
        rngs = reader.sub('noise_rngs')
        apply += [restore_rng(rngs, n, self._noise_rngs[n]) for n in names]
        sent, kept = [], {}
        sub = reader.sub('sent')
        for n in names:
            kept[n] = collections.deque(maxlen=MEASUREMENT_QOS.depth)
            for k, item in enumerate(sub.items(n, max_length=MEASUREMENT_QOS.depth)):
                where = f'{sub.path(n)}[{k}]'
                if not (isinstance(item, list) and len(item) == 3 and
                        item[0] in ('hit', 'miss') and isinstance(item[2], list)):
                    raise StateError(f'{where}: expected [kind, stamp, numbers]')
                kind, stamp = item[0], StateReader.check_int(item[1], where, 1)
                numbers = StateReader({'v': item[2]}, where).numbers(
                    'v', (HIT_NUMBERS if kind == 'hit' else 6,))
                kept[n].append((kind, stamp, numbers.tolist()))
                sent.append((stamp, n, kind, numbers.tolist()))
        apply.append(restore_rng(reader, 'clutter_rng', self._clutter_rng))
        pictures = []
        for k, item in enumerate(reader.items('pictures', max_length=DETECTIONS_QOS.depth)):
            where = f'{reader.path("pictures")}[{k}]'
            if not (isinstance(item, list) and len(item) == 3 and isinstance(item[2], list)):
                raise StateError(f'{where}: expected [stamp, robot pose numbers, detections]')
            stamp = StateReader.check_int(item[0], where, 1)
            numbers = StateReader({'pose': item[1], 'detections': item[2]}, where)
            pictures.append((stamp, numbers.numbers('pose', (PICTURE_POSE_NUMBERS,)).tolist(),
                             numbers.numbers('detections', (len(item[2]), 3)).tolist()))
        # Each mode keeps the pictures it publishes: the other mode's cannot be sent again.
        if pictures and not self._report_all:
            raise StateError(f'{reader.path("pictures")}: {len(pictures)} detection pictures, '
                             f'but report_all is false')
        if sent and self._report_all:
            raise StateError(f'{sub.where}: {len(sent)} per-target pictures, but report_all '
                             f'is true')
        for step in apply:
            step()
        self._observations, self._sent = observations, kept
        self._hits, self._misses = counts['hits'], counts['misses']
        self._pictures = collections.deque(pictures, maxlen=DETECTIONS_QOS.depth)
        if pictures:
            self._last_picture_ns = pictures[-1][0]
        return sent, pictures

    @property
    def world(self):
        """Return the World the camera sees in (None: free space)."""
        return self._map.world

    @property
    def hits(self):
        """Return the measurements published so far, by target name (the sensor's log)."""
        return dict(self._hits)

    # --- helpers --------------------------------------------------------------------------
    def _publish_result(self, name: str, result: SensorResult, reason: SensorReason,
                        stamp_text: str, detail: str, observation: Optional[int] = None,
                        picture=None) -> None:
        """
        Publish the one stereo_sensor status of an observation.

        :param picture: report_all: [('detections', n), ('clutter', k)] of its picture;
            None: no picture (an error), both ''.
        """
        level, message = RESULT_LEVELS[result]
        values = [
            (StatusKey.TARGET, name), (StatusKey.RESULT, result), (StatusKey.REASON, reason),
            ('observation', self._observations if observation is None else observation),
            (StatusKey.STAMP, stamp_text), ('detail', detail)]
        if self._report_all:
            values += picture or [('detections', ''), ('clutter', '')]
        self._status.publish(StatusName.STEREO_SENSOR, level, message, values)

    def _reject_pose(self, reason: str, topic: str = 'robot_pose') -> None:
        self.get_logger().warning(f'{topic} rejected: {reason}', throttle_duration_sec=5.0)
        self._status.publish(StatusName.STEREO_SENSOR_INPUT, DiagnosticStatus.WARN,
                             f'{topic} rejected', [(StatusKey.REASON, reason)])


def _pose_numbers(base: PoseWithCovarianceStamped) -> list:
    """Return [x, y, qx, qy, qz, qw, the (x, y, yaw) covariance 3x3] of a picture_pose."""
    p, q = base.pose.pose.position, base.pose.pose.orientation
    return [float(v) for v in (p.x, p.y, q.x, q.y, q.z, q.w, *(
        base.pose.covariance[6 * r + c] for r in POSE_COV_INDICES for c in POSE_COV_INDICES))]


def _pose_of(numbers) -> Pose:
    """Return the geometry_msgs/Pose of numbers [x, y, qx, qy, qz, qw, ...] of a picture."""
    pose = Pose()
    pose.position.x, pose.position.y = numbers[0], numbers[1]
    pose.orientation = Quaternion(x=numbers[2], y=numbers[3], z=numbers[4], w=numbers[5])
    return pose


def main(args=None):
    """Run the stereo_sensor node until shutdown."""
    run_node(StereoSensorNode, NodeName.STEREO_SENSOR.value, args)


if __name__ == '__main__':
    main()
