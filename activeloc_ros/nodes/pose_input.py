"""
The robot pose input every node shares: three message types, the mount, the covariance.

Parameter ``robot_pose_type`` (read-only; one of
:data:`~activeloc_ros.nodes.interface.ROBOT_POSE_TYPES`) picks the message type of
``robot_pose``: geometry_msgs/PoseStamped, nav_msgs/Odometry (``pose`` with its covariance;
``child_frame_id`` and ``twist`` are not used) or geometry_msgs/PoseWithCovarianceStamped
(AMCL's ``amcl_pose``). Users remap ``robot_pose`` to their topic. The frame must be ``map``
(the mission's frame; there is no tf2 here to transform another one).

The pose received is the robot base's. Parameter ``camera_mount`` (read-only, [x, y, yaw]
of the rig in the base frame, default [0, 0, 0]) gives the rig pose
(:mod:`activeloc_ros.estimation.rig_pose`). Its covariance over (x, y, yaw) is the message's
(rows and columns 0, 1, 5 of the 6x6) where it carries one; where it carries none
(PoseStamped) or only zeros (many odometry sources publish zeros for 'unknown'), parameter
``pose_stddev`` [sigma_x m, sigma_y m, sigma_yaw rad] (default zeros: exact) gives a
diagonal one.
"""

from dataclasses import dataclass
from typing import Callable, Optional

from activeloc_ros.estimation.rig_pose import (
    check_pose_cov, NO_MOUNT, rig_covariance, rig_from_base,
)
from activeloc_ros.nodes.conversions import pose2d_to_pose_stamped, quaternion_to_yaw
from activeloc_ros.nodes.interface import (
    FRAME_ID, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC, ROBOT_POSE_TYPES,
)
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, Quaternion
from nav_msgs.msg import Odometry
import numpy as np

POSE_COV_INDICES = (0, 1, 5)
"""Rows/columns of x, y and yaw in a ROS 6x6 pose covariance."""


@dataclass
class RobotPose:
    """A robot pose as received, and the rig pose it gives."""

    stamp: Time
    position: np.ndarray  # (2,) base
    yaw: float
    cov: np.ndarray  # (3, 3) base (x, y, yaw)
    centre: np.ndarray  # (2,) rig
    heading: float
    rig_cov: np.ndarray  # (3, 3) rig (x, y, heading)
    pose: object  # the geometry_msgs/Pose received


def _finite(name: str, value) -> float:
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f'{name} must be finite, got {value!r}')
    return value


def message_covariance(cov36) -> Optional[np.ndarray]:
    """
    Return the (x, y, yaw) block (3, 3) of a 6x6 row-major pose covariance, or None if zero.

    :raises ValueError: on a wrong length, a non-finite entry, an asymmetric block or one
        with a negative eigenvalue.
    """
    if len(cov36) != 36:
        raise ValueError(f'pose covariance must have 36 entries, got {len(cov36)}')
    full = np.asarray(cov36, dtype=float).reshape(6, 6)
    S = full[np.ix_(POSE_COV_INDICES, POSE_COV_INDICES)]
    if not np.all(np.isfinite(S)):
        raise ValueError(f'pose covariance (x, y, yaw block) must be finite, got {S.tolist()}')
    if not np.any(S):
        return None
    return check_pose_cov(S)


def stddev_covariance(stddev) -> np.ndarray:
    """Return diag(stddev^2) (3, 3) of [sigma_x, sigma_y, sigma_yaw]."""
    s = np.asarray(stddev, dtype=float)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s < 0.0):
        raise ValueError(f'pose_stddev must be 3 finite numbers >= 0 [x, y, yaw], got '
                         f'{list(stddev)!r}')
    return np.diag(s ** 2)


def parse_robot_pose(msg, mount, stddev) -> RobotPose:
    """
    Return the RobotPose of a PoseStamped, Odometry or PoseWithCovarianceStamped.

    :param mount: [x, y, yaw] of the rig in the base frame.
    :param stddev: [sigma_x, sigma_y, sigma_yaw], used when the message carries no
        covariance (or only zeros).
    :raises ValueError: wrong frame, non-finite numbers, an unusable quaternion or a bad
        covariance, with the reason.
    """
    if msg.header.frame_id != FRAME_ID:
        raise ValueError(f'frame_id must be {FRAME_ID!r}, got {msg.header.frame_id!r}')
    cov = None
    if isinstance(msg, PoseStamped):
        pose = msg.pose
    elif isinstance(msg, (Odometry, PoseWithCovarianceStamped)):
        pose = msg.pose.pose
        cov = message_covariance(msg.pose.covariance)
    else:
        raise ValueError(f'robot pose of type {type(msg).__name__} is not supported')
    position = np.array([_finite('position.x', pose.position.x),
                         _finite('position.y', pose.position.y)])
    yaw = quaternion_to_yaw(pose.orientation)
    if cov is None:
        cov = stddev_covariance(stddev)
    centre, heading = rig_from_base(position, yaw, mount)
    return RobotPose(msg.header.stamp, position, yaw, cov, centre, heading,
                     rig_covariance(yaw, mount, cov), pose)


def robot_pose_message(type_name: str, position, yaw: float, cov=None, stamp=None,
                       frame_id: str = FRAME_ID, child_frame_id: str = 'base_link'):
    """
    Build a robot pose message of type `type_name` (what robot_sim publishes).

    :param cov: (3, 3) over (x, y, yaw) for the types that carry one (default zeros).
    """
    base = pose2d_to_pose_stamped(position, yaw, stamp, frame_id)
    if type_name == 'PoseStamped':
        return base
    cls = ROBOT_POSE_TYPES[type_name]
    msg = cls()
    msg.header = base.header
    msg.pose.pose = base.pose
    cov6 = np.zeros((6, 6))
    if cov is not None:
        cov6[np.ix_(POSE_COV_INDICES, POSE_COV_INDICES)] = np.asarray(cov, dtype=float)
    msg.pose.covariance = cov6.ravel().tolist()
    if cls is Odometry:
        msg.child_frame_id = child_frame_id
    return msg


def picture_pose_message(pose, cov, stamp) -> PoseWithCovarianceStamped:
    """
    Return the picture_pose of a picture, in frame map.

    :param pose: the robot (base) geometry_msgs/Pose as received.
    :param cov: its (x, y, yaw) covariance (3, 3).
    """
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = FRAME_ID
    msg.header.stamp = stamp
    msg.pose.pose.position.x = float(pose.position.x)
    msg.pose.pose.position.y = float(pose.position.y)
    q = pose.orientation
    msg.pose.pose.orientation = Quaternion(x=float(q.x), y=float(q.y), z=float(q.z),
                                           w=float(q.w))
    cov6 = np.zeros((6, 6))
    cov6[np.ix_(POSE_COV_INDICES, POSE_COV_INDICES)] = np.asarray(cov, dtype=float)
    msg.pose.covariance = cov6.ravel().tolist()
    return msg


def _stddev_problem(value) -> str:
    """Return why `value` is no [sigma_x, sigma_y, sigma_yaw] ('' if it is one)."""
    try:
        stddev_covariance(value)
    except (ValueError, TypeError):
        return f'must be 3 finite numbers >= 0 [x, y, yaw], got {list(value)!r}'
    return ''


class RobotPoseInput:
    """
    Declare a node's robot pose parameters and subscribe ``robot_pose`` with them.

    :param node: the node.
    :param declare: its :meth:`NodeParameters.declare`.
    :param on_pose: called with each valid :class:`RobotPose`.
    :param on_reject: called with the reason of each refused message.
    :param mount: declare ``camera_mount`` (nodes that only need the base pose do not).
    """

    def __init__(self, node, declare, on_pose: Callable[[RobotPose], None],
                 on_reject: Callable[[str], None], *, topic: str = ROBOT_POSE_TOPIC,
                 mount: bool = True):
        self.type_name = declare(
            'robot_pose_type', 'PoseStamped', 'Message type of robot_pose: PoseStamped, '
            'Odometry (nav_msgs) or PoseWithCovarianceStamped (as amcl_pose).',
            choices=tuple(ROBOT_POSE_TYPES), read_only=True)
        self.mount = list(NO_MOUNT)
        if mount:
            self.mount = declare('camera_mount', list(NO_MOUNT), 'Rig pose [x, y, yaw] '
                                 '(m, m, rad) in the robot base frame.', read_only=True)
            if len(self.mount) != 3 or not all(np.isfinite(v) for v in self.mount):
                raise ValueError(f'parameter camera_mount must be 3 finite numbers '
                                 f'[x, y, yaw], got {list(self.mount)}')
        declare('pose_stddev', [0.0, 0.0, 0.0], 'Robot pose standard deviations [x, y, yaw] '
                '(m, m, rad) where robot_pose carries no covariance (or zeros).',
                check=_stddev_problem)
        self._node = node
        self._on_pose, self._on_reject = on_pose, on_reject
        self.subscription = node.create_subscription(
            ROBOT_POSE_TYPES[self.type_name], topic, self._callback, ROBOT_POSE_QOS)

    def parse(self, msg) -> RobotPose:
        """Return the RobotPose of `msg` with this node's mount and pose_stddev."""
        return parse_robot_pose(msg, self.mount,
                                self._node.get_parameter('pose_stddev').value)

    def _callback(self, msg) -> None:
        try:
            pose = self.parse(msg)
        except ValueError as exc:
            self._on_reject(str(exc))
            return
        self._on_pose(pose)
