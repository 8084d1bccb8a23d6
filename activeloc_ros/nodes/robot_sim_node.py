"""
Kinematic robot simulator: node ``robot_sim``.

Motion model (deliberately simple): the robot drives in a straight line towards the latest
accepted goal at ``max_speed_mps`` (simulated metres per simulated second) with its yaw along
the direction of travel; once the remaining distance fits in one step it snaps to the goal
position and takes the goal's yaw. Simulated time runs ``time_scale`` times faster than the
steady (wall) clock, measured between timer ticks, so missions can run faster than real
time. Header stamps are the node clock's time (ROS time), not simulated time.

Topics (relative names, QoS from :mod:`activeloc_ros.nodes.interface`):

* publishes ``robot_pose`` (geometry_msgs/PoseStamped, frame ``frame_id``) at
  ``publish_rate_hz``;
* subscribes ``goal_pose`` (geometry_msgs/PoseStamped, reliable, transient local, depth 1);
* publishes ``diagnostics`` (diagnostic_msgs/DiagnosticArray), one status per goal event,
  name ``robot_sim``, key ``event``:

  - ``goal_accepted`` (OK, message 'goal accepted'): keys x, y, yaw;
  - ``goal_rejected`` (WARN, message 'goal rejected'): keys reason, frame_id; the previous
    goal is kept. A goal is rejected if its frame_id is not ``frame_id`` or a coordinate or
    the quaternion is not finite (or the quaternion is zero);
  - ``goal_reached`` (OK, message 'goal reached'): keys x, y, yaw.

Parameters: ``mission`` (read-only, preset name or YAML path; gives the start pose and the
default speed), ``start`` (read-only, [x, y, yaw]; default the mission's robot.start and
robot.start_yaw), ``max_speed_mps`` (> 0; default the mission's), ``time_scale``
([0.1, 1e4]), ``publish_rate_hz`` (read-only), ``frame_id`` (read-only, 'map').
``max_speed_mps`` and ``time_scale`` may change at run time.
"""

import math
import time

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import pose2d_to_pose_stamped, pose_stamped_to_pose2d
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    FRAME_ID, GOAL_POSE_QOS, GOAL_POSE_TOPIC, NodeName, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC,
    RobotSimEvent, StatusKey, StatusName,
)
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.runner import run_node
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import numpy as np
from rclpy.node import Node


class RobotSimNode(Node):
    """
    Integrate a point robot towards the latest goal and publish its pose.

    :param kwargs: forwarded to :class:`rclpy.node.Node` (context, parameter_overrides,
        cli_args, namespace, ...).
    """

    def __init__(self, **kwargs):
        super().__init__(NodeName.ROBOT_SIM.value, **kwargs)
        p = NodeParameters(self).declare
        mission_name = p('mission', 'hex10', 'Mission preset name or YAML path (start pose, '
                         'default speed).', read_only=True)
        mission = load_mission(mission_name)
        robot = mission.robot
        start = p('start', [float(robot.start[0]), float(robot.start[1]),
                            float(robot.start_yaw)],
                  'Start pose [x, y, yaw] in frame_id (default: from the mission).',
                  read_only=True)
        if len(start) != 3 or not all(math.isfinite(v) for v in start):
            raise ValueError(f'parameter start must be 3 finite numbers [x, y, yaw], got '
                             f'{list(start)}')
        p('max_speed_mps', float(robot.max_speed_mps), 'Speed in simulated m/s (default: '
          'from the mission).', bounds=(0.001, 1000.0))
        p('time_scale', 1.0, 'Simulated seconds per wall-clock second.', bounds=(0.1, 1e4))
        rate = p('publish_rate_hz', 20.0, 'robot_pose publication (and integration) rate, '
                 'wall-clock Hz.', bounds=(0.1, 1000.0), read_only=True)
        self._frame_id = p('frame_id', FRAME_ID, 'Frame of robot_pose; goals in any other '
                           'frame are rejected.', read_only=True)

        self._position = np.array(start[:2], dtype=float)
        self._yaw = float(start[2])
        self._goal = None  # (position (2,), yaw) of the latest accepted goal
        self._goal_reached = False

        self._pose_pub = self.create_publisher(PoseStamped, ROBOT_POSE_TOPIC, ROBOT_POSE_QOS)
        self._status = StatusPublisher(self)
        self._goal_sub = self.create_subscription(PoseStamped, GOAL_POSE_TOPIC, self._on_goal,
                                                  GOAL_POSE_QOS)
        self._last_tick = time.monotonic()
        self._timer = self.create_timer(1.0 / rate, self._on_timer)
        self.get_logger().info(
            f'mission {mission.name!r}: start ({self._position[0]:.3f}, '
            f'{self._position[1]:.3f}, yaw {self._yaw:.3f}) in {self._frame_id!r}')

    # --- callbacks ------------------------------------------------------------------------
    def _on_goal(self, msg: PoseStamped) -> None:
        if msg.header.frame_id != self._frame_id:
            self._reject_goal(f'frame_id must be {self._frame_id!r}, got '
                              f'{msg.header.frame_id!r}', msg.header.frame_id)
            return
        try:
            position, yaw = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self._reject_goal(str(exc), msg.header.frame_id)
            return
        self._goal = (position, yaw)
        self._goal_reached = False
        self._publish_status(DiagnosticStatus.OK, 'goal accepted', RobotSimEvent.GOAL_ACCEPTED,
                             [('x', position[0]), ('y', position[1]), ('yaw', yaw)])

    def _on_timer(self) -> None:
        now = time.monotonic()
        dt = (now - self._last_tick) * self.get_parameter('time_scale').value
        self._last_tick = now
        if self._goal is not None and not self._goal_reached:
            self._advance(dt)
        self._pose_pub.publish(pose2d_to_pose_stamped(
            self._position, self._yaw, self.get_clock().now().to_msg(), self._frame_id))

    # --- helpers --------------------------------------------------------------------------
    def _advance(self, dt: float) -> None:
        """Move up to max_speed * dt along the straight line to the goal."""
        goal_position, goal_yaw = self._goal
        delta = goal_position - self._position
        distance = float(np.hypot(delta[0], delta[1]))
        step = self.get_parameter('max_speed_mps').value * dt
        if distance <= step:
            self._position = goal_position.copy()
            self._yaw = goal_yaw
            self._goal_reached = True
            self._publish_status(DiagnosticStatus.OK, 'goal reached',
                                 RobotSimEvent.GOAL_REACHED,
                                 [('x', goal_position[0]), ('y', goal_position[1]),
                                  ('yaw', goal_yaw)])
            return
        self._position = self._position + delta * (step / distance)
        self._yaw = math.atan2(delta[1], delta[0])  # face the direction of travel

    def _reject_goal(self, reason: str, frame_id: str) -> None:
        self.get_logger().warning(f'goal rejected: {reason}')
        self._publish_status(DiagnosticStatus.WARN, 'goal rejected',
                             RobotSimEvent.GOAL_REJECTED,
                             [(StatusKey.REASON, reason), ('frame_id', frame_id)])

    def _publish_status(self, level, message: str, event: RobotSimEvent, values) -> None:
        self._status.publish(StatusName.ROBOT_SIM, level, message,
                             [(StatusKey.EVENT, event), *values])


def main(args=None):
    """Run the robot_sim node until shutdown."""
    run_node(RobotSimNode, NodeName.ROBOT_SIM.value, args)


if __name__ == '__main__':
    main()
