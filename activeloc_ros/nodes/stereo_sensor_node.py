"""
Simulated stereo camera: node ``stereo_sensor``.

On each ``observe_target`` request (std_msgs/String, the target name) the node measures the
TRUE position of that target (the mission's ``true_position``; a target without one is
measured at its prior mean, and a WARN status says so at start) from the first
``robot_pose`` received after the request (centre = position, heading = yaw; the latest one
if none arrives within ``fresh_pose_timeout_s``), with
:meth:`activeloc_ros.estimation.stereo.StereoModel.simulate`, and publishes the result. Waiting
for a fresh pose makes the picture come from where the requester saw the robot arrive: in
separate processes the request can overtake the last pose of the drive.

Topics (relative names, QoS from :mod:`activeloc_ros.nodes.interface`):

* subscribes ``robot_pose`` (geometry_msgs/PoseStamped, frame ``map``; the latest valid one
  is kept) and ``observe_target`` (std_msgs/String);
* publishes ``targets/<name>/measurement`` (geometry_msgs/PoseWithCovarianceStamped, frame
  ``map``, stamp = the stamp of the pose it was taken from, or now if that stamp is zero;
  covariance layout as in :mod:`activeloc_ros.nodes.conversions`);
* publishes ``targets/<name>/miss`` (geometry_msgs/PoseStamped, frame ``map``, reliable,
  depth 10) for every picture of that target that measured nothing (not visible, dropout,
  or a measured disparity below d_min): the rig pose it was taken from, x, y and
  quaternion as received on ``robot_pose``, with the same stamp as a measurement would
  have. A miss is information (README, "Misses are information"): the kf node fuses it.
  A refused observation (``error``) took no picture and publishes no miss;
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
(``stereo_sensor/config`` at start, ``stereo_sensor/input`` for a rejected robot_pose) never
carry a ``result`` key.

Parameters: ``mission`` (read-only), ``noise_mode`` ('gaussian' | 'pixel', may change at run
time), ``seed`` (read-only int >= 0), ``dropout`` (probability in [0, 1]),
``fresh_pose_timeout_s`` (in [0, 60], default 0.5).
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
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import (
    numpy_to_pose_cov, pose_stamped_to_pose2d, restamped_pose, stamp_is_zero,
    stamp_to_seconds,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    FRAME_ID, MEASUREMENT_QOS, measurement_topic, MISS_QOS, miss_topic, NodeName,
    OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC, SensorReason,
    SensorResult, StatusKey, StatusName,
)
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.runner import run_node
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import numpy as np
from rclpy.node import Node
from std_msgs.msg import String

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
        p('fresh_pose_timeout_s', 0.5, 'Wall seconds an observation waits for a robot_pose '
          'newer than the request before it uses the latest one.', bounds=(0.0, 60.0))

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
        self._pose = None  # (centre (2,), heading, stamp, msg) of the latest valid robot_pose
        self._observations = 0
        self._pending = collections.deque()  # (target, observation, wall time) to measure

        self._status = StatusPublisher(self)
        self._measurement_pubs = {
            name: self.create_publisher(PoseWithCovarianceStamped, measurement_topic(name),
                                        MEASUREMENT_QOS)
            for name in self._truth}
        self._miss_pubs = {name: self.create_publisher(PoseStamped, miss_topic(name), MISS_QOS)
                           for name in self._truth}
        self._pose_sub = self.create_subscription(PoseStamped, ROBOT_POSE_TOPIC,
                                                  self._on_pose, ROBOT_POSE_QOS)
        self._observe_sub = self.create_subscription(String, OBSERVE_TARGET_TOPIC,
                                                     self._on_observe, OBSERVE_TARGET_QOS)
        self._pending_timer = self.create_timer(0.05, self._on_pending_timer)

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
    def _on_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id != FRAME_ID:
            self._reject_pose(f'frame_id must be {FRAME_ID!r}, got {msg.header.frame_id!r}')
            return
        try:
            centre, heading = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self._reject_pose(str(exc))
            return
        self._pose = (centre, heading, msg.header.stamp, msg)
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
        self._pending.append((name, self._observations, time.monotonic()))

    def _on_pending_timer(self) -> None:
        """Serve requests that waited too long for a new pose from the latest one."""
        wait = self.get_parameter('fresh_pose_timeout_s').value
        now = time.monotonic()
        while self._pending and now - self._pending[0][2] >= wait:
            self._measure(*self._pending.popleft()[:2])

    def _measure(self, name: str, observation: int) -> None:
        centre, heading, stamp, pose_msg = self._pose
        if stamp_is_zero(stamp):
            stamp = self.get_clock().now().to_msg()
        stamp_text = repr(stamp_to_seconds(stamp))
        truth = self._truth[name]
        dropped = self._dropout_rng.random() < self.get_parameter('dropout').value
        miss = None  # (reason, detail) of a picture that measured nothing
        if not bool(self._model.visible(truth, centre, heading)):
            miss = SensorReason.NOT_VISIBLE, ''
        elif dropped:
            miss = SensorReason.DROPOUT, ''
        else:
            mode = self.get_parameter('noise_mode').value
            measured = self._model.simulate(truth, centre, heading, self._noise_rngs[name],
                                            mode=mode)
            if measured is None:
                miss = (SensorReason.NOT_VISIBLE,
                        'measured disparity below min_disparity_px (pixel noise)')
        if miss is not None:
            self._miss_pubs[name].publish(restamped_pose(pose_msg, stamp, FRAME_ID))
            self._publish_result(name, SensorResult.MISS, miss[0], stamp_text, miss[1],
                                 observation)
            return
        y, cov = measured
        self._measurement_pubs[name].publish(numpy_to_pose_cov(y, cov, stamp, FRAME_ID))
        self._publish_result(name, SensorResult.HIT, SensorReason.NONE, stamp_text,
                             f'noise_mode {mode}', observation)

    # --- helpers --------------------------------------------------------------------------
    def _publish_result(self, name: str, result: SensorResult, reason: SensorReason,
                        stamp_text: str, detail: str,
                        observation: Optional[int] = None) -> None:
        level, message = RESULT_LEVELS[result]
        self._status.publish(StatusName.STEREO_SENSOR, level, message, [
            (StatusKey.TARGET, name), (StatusKey.RESULT, result), (StatusKey.REASON, reason),
            ('observation', self._observations if observation is None else observation),
            (StatusKey.STAMP, stamp_text), ('detail', detail)])

    def _reject_pose(self, reason: str) -> None:
        self.get_logger().warning(f'robot_pose rejected: {reason}', throttle_duration_sec=5.0)
        self._status.publish(StatusName.STEREO_SENSOR_INPUT, DiagnosticStatus.WARN,
                             'robot_pose rejected', [(StatusKey.REASON, reason)])


def main(args=None):
    """Run the stereo_sensor node until shutdown."""
    run_node(StereoSensorNode, NodeName.STEREO_SENSOR.value, args)


if __name__ == '__main__':
    main()
