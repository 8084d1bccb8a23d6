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
reason          hit: ``''``; miss: ``not visible`` | ``dropout``;
                error: ``unknown target`` | ``no robot pose``
observation     1, 2, 3, ...: count of observe_target messages received by this node
stamp           float seconds of the pose used (miss / hit), ``''`` on error
detail          free text ('' when there is nothing to add)
==============  ==========================================================================

Levels and messages: hit -> OK, 'measurement'; miss -> WARN, 'no measurement';
error -> ERROR, 'observation refused'. ``not visible`` means outside the field of view,
behind the rig, or beyond the disparity limit; in ``pixel`` mode a measured disparity below
d_min is also ``not visible`` (detail says so). ``dropout`` happens with probability
``dropout`` when the target is visible. A subscriber that counts results filters
``status.name == 'stereo_sensor'`` and reads ``result``; other status names this node uses
(``stereo_sensor/config`` at start, ``stereo_sensor/input`` for a rejected robot_pose or
sim/true_pose) never carry a ``result`` key.

Parameters: ``mission`` (read-only), ``noise_mode`` ('gaussian' | 'pixel', may change at run
time), ``seed`` (read-only int >= 0), ``dropout`` (probability in [0, 1]),
``fresh_pose_timeout_s`` (in [0, 60], default 0.5), ``state_file`` (read-only, '' = none:
the random streams, the observation count, its own log of hits and misses per target and the
last ten pictures of each, written atomically after every picture and restored at start,
when the pictures are published again; :mod:`activeloc_ros.persistence`).
Random streams: one noise generator per target and one dropout generator, derived from the
seed exactly as the direct loop does (:func:`activeloc_ros.direct_loop.noise_streams`,
:func:`~activeloc_ros.direct_loop.dropout_stream`); one dropout number is drawn per
observation of a known target with a pose, so a run is reproducible from the seed and the
request sequence, and a target's n-th measurement draws the same noise whatever the planner
does elsewhere.
"""

import collections
import time
from typing import Optional

from activeloc_ros.direct_loop import dropout_stream, noise_streams
from activeloc_ros.estimation.detection import MODES as NOISE_MODES
from activeloc_ros.estimation.rig_pose import rig_from_base
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import (
    COV_XY_INDICES, nanoseconds_to_stamp, numpy_to_pose_cov, pose2d_to_pose_stamped,
    pose_stamped_to_pose2d, restamped_pose, stamp_is_zero, stamp_to_nanoseconds,
    stamp_to_seconds,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    FRAME_ID, MEASUREMENT_QOS, measurement_topic, MISS_QOS, miss_topic, NodeName,
    OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC, PICTURE_POSE_QOS, picture_pose_topic,
    SensorReason, SensorResult, StatusKey, StatusName, TRUE_POSE_QOS, TRUE_POSE_TOPIC,
)
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.pose_input import (
    picture_pose_message, POSE_COV_INDICES, RobotPose, RobotPoseInput,
)
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.persistence import (
    read_state, restore_rng, restored_or_fresh, rng_state, saved_or_logged, StateError,
    StateReader, write_state,
)
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped, Quaternion
import numpy as np
from rclpy.node import Node
from std_msgs.msg import String

TRUE_POSE_HISTORY = 200
"""True poses kept for matching by stamp (2 s of a 100 Hz robot_sim)."""

SENSOR_KIND = 'stereo_sensor'
HIT_NUMBERS = 21  # measurement x, y, 2x2 covariance; robot pose x, y, quaternion, 3x3 cov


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
        self._pose_input = RobotPoseInput(self, p, self._on_pose, self._reject_pose)

        mission = load_mission(mission_name)
        self._model = StereoModel(mission.sensor)
        # The same streams as the direct loop (core.mission_sim), so a node mission and a
        # direct-loop mission with the same seed draw the same noise.
        self._noise_rngs = dict(zip((t.name for t in mission.targets),
                                    noise_streams(seed, mission.n_targets)))
        self._dropout_rng = dropout_stream(seed)
        self._truth = {}
        without_truth = []
        for target in mission.targets:
            if target.true_position is None:
                without_truth.append(target.name)
                self._truth[target.name] = np.array(target.prior_mean, dtype=float)
            else:
                self._truth[target.name] = np.array(target.true_position, dtype=float)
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

        self._status = StatusPublisher(self)
        self._measurement_pubs = {
            name: self.create_publisher(PoseWithCovarianceStamped, measurement_topic(name),
                                        MEASUREMENT_QOS)
            for name in self._truth}
        self._miss_pubs = {name: self.create_publisher(PoseStamped, miss_topic(name), MISS_QOS)
                           for name in self._truth}
        self._picture_pose_pubs = {
            name: self.create_publisher(PoseWithCovarianceStamped, picture_pose_topic(name),
                                        PICTURE_POSE_QOS)
            for name in self._truth}
        self._true_pose_sub = self.create_subscription(PoseStamped, TRUE_POSE_TOPIC,
                                                       self._on_true_pose, TRUE_POSE_QOS)
        self._observe_sub = self.create_subscription(String, OBSERVE_TARGET_TOPIC,
                                                     self._on_observe, OBSERVE_TARGET_QOS)
        self._pending_timer = self.create_timer(0.05, self._on_pending_timer)
        self._restore()

        config = [('mission', mission.name), ('targets', ','.join(self._truth)),
                  ('no_true_position', ','.join(without_truth)), ('seed', seed)]
        if without_truth:
            message = 'targets without true_position are measured at their prior mean'
            self.get_logger().warning(f'{message}: {", ".join(without_truth)}')
            self._status.publish(StatusName.STEREO_SENSOR_CONFIG, DiagnosticStatus.WARN,
                                 message, config)
        else:
            self._status.publish(StatusName.STEREO_SENSOR_CONFIG, DiagnosticStatus.OK,
                                 'started', config)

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

    def _measure(self, name: str, observation: int) -> None:
        pose = self._pose
        self._fresh = False
        stamp = pose.stamp
        if stamp_is_zero(stamp):
            stamp = self.get_clock().now().to_msg()
        stamp_text = repr(stamp_to_seconds(stamp))
        note = ''
        true_rig = self._true_rig(pose)
        if true_rig is None:  # waited fresh_pose_timeout_s for it: the latest truth
            true_rig = next(reversed(self._truths.values()))
            note = 'no sim/true_pose with this stamp: the latest one used; '
        centre, heading = true_rig
        truth = self._truth[name]
        dropped = self._dropout_rng.random() < self.get_parameter('dropout').value
        miss = None  # (reason, detail) of a picture that measured nothing
        if not bool(self._model.visible(truth, centre, heading)):
            miss = SensorReason.NOT_VISIBLE, ''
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

    # --- state file -----------------------------------------------------------------------
    def _record(self, name: str, kind: str, stamp, msg, base=None) -> None:
        """Keep a picture just published, then write the state file (its own log)."""
        if kind == 'hit':
            p, q = base.pose.pose.position, base.pose.pose.orientation
            numbers = [msg.pose.pose.position.x, msg.pose.pose.position.y,
                       *(msg.pose.covariance[i] for i in COV_XY_INDICES),
                       p.x, p.y, q.x, q.y, q.z, q.w,
                       *(base.pose.covariance[6 * r + c] for r in POSE_COV_INDICES
                         for c in POSE_COV_INDICES)]
        else:
            q = msg.pose.orientation
            numbers = [msg.pose.position.x, msg.pose.position.y, q.x, q.y, q.z, q.w]
        self._sent[name].append((kind, stamp_to_nanoseconds(stamp), [float(v) for v in numbers]))
        if not self._state_file:
            return
        payload = {
            'observations': self._observations, 'hits': dict(self._hits),
            'misses': dict(self._misses), 'dropout_rng': rng_state(self._dropout_rng),
            'noise_rngs': {n: rng_state(r) for n, r in self._noise_rngs.items()},
            'sent': {n: [[k, t, v] for k, t, v in d] for n, d in self._sent.items()}}
        saved_or_logged(lambda: write_state(self._state_file, SENSOR_KIND, self._mission_sha,
                                            payload), self.get_logger())

    def _restore(self) -> None:
        if not self._state_file:
            return
        log = self.get_logger()
        sent = restored_or_fresh(self._state_file, lambda: read_state(
            self._state_file, SENSOR_KIND, self._mission_sha, restore=self._read_payload),
            log)
        if sent is None:
            return
        # Publish the last pictures again, oldest first: a kf that missed them (it was
        # down when they were sent, and this process died with its history) gets them; one
        # that has them skips them by stamp.
        for stamp_ns, name, kind, numbers in sorted(sent):
            stamp = nanoseconds_to_stamp(stamp_ns)
            if kind == 'hit':
                x, y, *cov = numbers[:6]
                pose = Pose()
                pose.position.x, pose.position.y = numbers[6:8]
                pose.orientation = Quaternion(x=numbers[8], y=numbers[9], z=numbers[10],
                                              w=numbers[11])
                self._picture_pose_pubs[name].publish(picture_pose_message(
                    pose, np.reshape(numbers[12:], (3, 3)), stamp))
                self._measurement_pubs[name].publish(numpy_to_pose_cov(
                    [x, y], np.reshape(cov, (2, 2)), stamp, FRAME_ID))
            else:
                msg = pose2d_to_pose_stamped([numbers[0], numbers[1]], 0.0, stamp, FRAME_ID)
                msg.pose.orientation = Quaternion(x=numbers[2], y=numbers[3], z=numbers[4],
                                                  w=numbers[5])
                self._miss_pubs[name].publish(msg)
        log.info(f'restored from {self._state_file}: {self._observations} observations, '
                 f'hits {self._hits}, {len(sent)} pictures sent again')

    def _read_payload(self, payload) -> list:
        """Check every field of a state payload, then apply it; return the pictures."""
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
        for step in apply:
            step()
        self._observations, self._sent = observations, kept
        self._hits, self._misses = counts['hits'], counts['misses']
        return sent

    @property
    def hits(self):
        """Return the measurements published so far, by target name (the sensor's log)."""
        return dict(self._hits)

    # --- helpers --------------------------------------------------------------------------
    def _publish_result(self, name: str, result: SensorResult, reason: SensorReason,
                        stamp_text: str, detail: str,
                        observation: Optional[int] = None) -> None:
        level, message = RESULT_LEVELS[result]
        self._status.publish(StatusName.STEREO_SENSOR, level, message, [
            (StatusKey.TARGET, name), (StatusKey.RESULT, result), (StatusKey.REASON, reason),
            ('observation', self._observations if observation is None else observation),
            (StatusKey.STAMP, stamp_text), ('detail', detail)])

    def _reject_pose(self, reason: str, topic: str = 'robot_pose') -> None:
        self.get_logger().warning(f'{topic} rejected: {reason}', throttle_duration_sec=5.0)
        self._status.publish(StatusName.STEREO_SENSOR_INPUT, DiagnosticStatus.WARN,
                             f'{topic} rejected', [(StatusKey.REASON, reason)])


def main(args=None):
    """Run the stereo_sensor node until shutdown."""
    run_node(StereoSensorNode, NodeName.STEREO_SENSOR.value, args)


if __name__ == '__main__':
    main()
