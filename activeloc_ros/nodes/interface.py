"""
The ROS interface of the package in one module (README, 'ROS 2 interface').

Everything two nodes (or a node and a test) must spell the same way lives here: topic names
and QoS profiles, the frame, node names, diagnostic status names and the closed sets of
values a status carries (results, reasons, categories, phases, states, events).

Every topic name is relative (no leading slash), so a node's namespace and remaps apply.
Both ends of a topic use the profile named here; latched state (the current goal, estimates,
belief clouds, plans) is reliable + transient local with depth 1 on both ends, so a late
subscriber gets the last message.

The value sets are ``str`` enums (:class:`WireText`): a member equals, hashes and formats as
its value, and :func:`activeloc_ros.nodes.conversions.make_status` puts the plain value into
a DiagnosticStatus, so what is published is exactly the documented string.
"""

from enum import Enum

from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# --- frame and topics ---------------------------------------------------------------------
FRAME_ID = 'map'
# Default frame_id of a stereo detector's pictures and camera_info (parameter camera_frame).
CAMERA_FRAME_ID = 'stereo_camera'

ROBOT_POSE_TOPIC = 'robot_pose'
# robot_sim's ground truth (same stamps as robot_pose): the simulated sensor takes its
# pictures from it, while robot_pose carries what the robot believes (pose noise).
TRUE_POSE_TOPIC = 'sim/true_pose'
GOAL_POSE_TOPIC = 'goal_pose'
OBSERVE_TARGET_TOPIC = 'observe_target'
PLANNER_PATH_TOPIC = 'planner/path'
# The kf's last event of every target, latched: what a restarted planner missed.
KF_STATUS_TOPIC = 'kf/status'
PLANNER_MARKERS_TOPIC = 'planner/markers'
# A stereo detector's pictures (sensor_msgs/PointCloud2, fields u_l, v, u_r: image pixels
# of the rectified pair; conversions.cloud_to_detections), stamped with the picture's time
# (a robot_pose stamp), frame_id the camera's; the empty cloud is a picture of nothing.
DETECTIONS_TOPIC = 'stereo/detections'
# The rectified cameras' intrinsics (sensor_msgs/CameraInfo): f, principal points, and
# the baseline from the right one's P[3] = -f b.
LEFT_CAMERA_INFO_TOPIC = 'stereo/left/camera_info'
RIGHT_CAMERA_INFO_TOPIC = 'stereo/right/camera_info'
# The believed base pose of each picture on stereo/detections (same stamp), kept with it,
# as targets/<name>/picture_pose is with a measurement.
STEREO_PICTURE_POSE_TOPIC = 'stereo/picture_pose'
DIAGNOSTICS_TOPIC = 'diagnostics'
# The site's obstacles (nav_msgs/OccupancyGrid, frame 'map'), as map_server publishes them:
# the planner, kf, stereo_sensor and robot_sim replace the mission's map with each valid one
# (conversions.occupancy_grid_to_map); `activeloc sim` publishes the mission's map here.
MAP_TOPIC = 'map'
# The waypoints of the drive robot_sim is on (nav_msgs/Path, frame 'map'), as Nav2 publishes
# its plan: from where the goal was accepted to where the drive ends; empty when it stands.
ROBOT_SIM_PLAN_TOPIC = 'robot_sim/plan'


def measurement_topic(target_name: str) -> str:
    """Return the relative measurement topic of a target: 'targets/<name>/measurement'."""
    return f'targets/{target_name}/measurement'


def estimate_topic(target_name: str) -> str:
    """Return the relative estimate topic of a target: 'targets/<name>/estimate'."""
    return f'targets/{target_name}/estimate'


def miss_topic(target_name: str) -> str:
    """Return the relative miss topic of a target: 'targets/<name>/miss'."""
    return f'targets/{target_name}/miss'


def picture_pose_topic(target_name: str) -> str:
    """Return the rig pose topic of a target's pictures: 'targets/<name>/picture_pose'."""
    return f'targets/{target_name}/picture_pose'


def belief_topic(target_name: str) -> str:
    """Return the relative belief (sample cloud) topic of a target: 'targets/<name>/belief'."""
    return f'targets/{target_name}/belief'


ROBOT_POSE_TYPES = {
    'PoseStamped': PoseStamped,  # no covariance: parameter pose_stddev applies
    'Odometry': Odometry,  # nav_msgs, as robot bases and simulators publish
    'PoseWithCovarianceStamped': PoseWithCovarianceStamped,  # as AMCL publishes amcl_pose
}
"""Values of parameter ``robot_pose_type``: the message type of ``robot_pose``."""

BELIEF_FIELDS = ('x', 'y', 'weight')
"""Fields of a belief cloud (sensor_msgs/PointCloud2), each one float64, in this order."""


# --- QoS ----------------------------------------------------------------------------------
def sensor_data(depth: int = 5) -> QoSProfile:
    """Return best effort, volatile, keep-last `depth`: matches any publisher (camera_info)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def reliable(depth: int = 10) -> QoSProfile:
    """Return a reliable, volatile, keep-last profile of `depth` (a fresh object)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched() -> QoSProfile:
    """Return the reliable, transient-local, depth-1 profile of latched state."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def kept(depth: int = 10) -> QoSProfile:
    """Return a reliable, transient-local, keep-last profile of `depth` (a fresh object)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


ROBOT_POSE_QOS = reliable(10)
TRUE_POSE_QOS = reliable(10)
GOAL_POSE_QOS = latched()
OBSERVE_TARGET_QOS = reliable(10)
# Measurements and misses are kept by their publisher (transient local): a kf that restarts
# receives what was sent while it was down, and skips by stamp what it had processed.
MEASUREMENT_QOS = kept(10)
MISS_QOS = kept(10)
# The robot pose of each measurement, kept with it: a restarted kf that never received the
# robot_pose of a measurement sent while it was down still finds it.
PICTURE_POSE_QOS = kept(10)
# Pictures are kept like measurements (a restarted kf gets them again); a detector that
# publishes volatile or best effort needs the kf's detections_qos 'reliable' or
# 'sensor_data' (DETECTIONS_QOS_CHOICES).
DETECTIONS_QOS = kept(10)
DETECTIONS_QOS_CHOICES = {'kept': DETECTIONS_QOS, 'reliable': reliable(10),
                          'sensor_data': sensor_data(10)}
# Camera drivers publish camera_info best effort with every image: a best-effort
# subscription matches them and a reliable (or latched) publisher alike.
CAMERA_INFO_QOS = sensor_data(5)
# The simulated camera's publishers: latched, so a late subscriber gets the intrinsics and
# a best-effort one (CAMERA_INFO_QOS) matches too.
CAMERA_INFO_PUBLISHER_QOS = latched()
ESTIMATE_QOS = latched()
BELIEF_QOS = latched()
PLANNER_PATH_QOS = latched()
KF_STATUS_QOS = latched()
PLANNER_MARKERS_QOS = latched()
# map_server's profile (reliable, transient local, depth 1): a node started after the map
# server still gets the map; RViz's Map display subscribes the same way.
MAP_QOS = latched()
ROBOT_SIM_PLAN_QOS = latched()
# 'default' in the README's interface table: the rmw default profile (reliable, volatile,
# keep last 10).
DIAGNOSTICS_QOS = reliable(10)


# --- names and values ---------------------------------------------------------------------
class WireText(str, Enum):
    """A closed set of strings on the wire: str() and format() give the plain value."""

    def __str__(self) -> str:
        return self.value


class NodeName(WireText):
    """Default node names."""

    PLANNER = 'planner'
    STEREO_SENSOR = 'stereo_sensor'
    KF = 'kf'
    ROBOT_SIM = 'robot_sim'


class StatusName(WireText):
    """DiagnosticStatus.name of every status the nodes publish on ``diagnostics``."""

    PLANNER = 'planner'  # mission state
    PLANNER_INPUT = 'planner/input'  # a rejected robot_pose or estimate
    STEREO_SENSOR = 'stereo_sensor'  # one per observe_target message, key result
    STEREO_SENSOR_CONFIG = 'stereo_sensor/config'  # once at start
    STEREO_SENSOR_INPUT = 'stereo_sensor/input'  # a rejected robot_pose
    KF = 'kf'  # one per measurement or miss message, key result
    KF_PICTURE = 'kf/picture'  # one per detections message: association and clutter
    KF_CAMERA = 'kf/camera_info'  # intrinsics received, refused or unlike the mission's
    ROBOT_SIM = 'robot_sim'  # one per goal event, key event
    # One per message on `map`, keys result (MapResult) and reason; and once at start.
    PLANNER_MAP = 'planner/map'
    STEREO_SENSOR_MAP = 'stereo_sensor/map'
    KF_MAP = 'kf/map'
    ROBOT_SIM_MAP = 'robot_sim/map'


class StatusKey(WireText):
    """Status keys that carry the value sets below (and the target a status is about)."""

    TARGET = 'target'
    RESULT = 'result'
    REASON = 'reason'
    CATEGORY = 'category'
    STATE = 'state'
    EVENT = 'event'
    STAMP = 'stamp'  # stereo_sensor: float seconds; kf: '<sec>.<nanosec, 9 digits>'
    PHASE = 'phase'


class PlannerState(WireText):
    """Key ``state`` of status ``planner``."""

    WAITING = 'waiting'
    DRIVING = 'driving'
    OBSERVING = 'observing'
    COMPLETE = 'complete'


class PlannerReason(WireText):
    """Values of key ``reason`` of status ``planner`` that the node itself sets."""

    # The goal was not reached within goal_timeout_s, or given up after max_goal_attempts
    # sends with a map: the view is unreachable for that target, the planner decides again.
    GOAL_UNREACHABLE = 'goal unreachable'


class SensorResult(WireText):
    """Key ``result`` of status ``stereo_sensor``."""

    HIT = 'hit'
    MISS = 'miss'
    ERROR = 'error'


class SensorReason(WireText):
    """Key ``reason`` of status ``stereo_sensor``."""

    NONE = ''  # hit
    NOT_VISIBLE = 'not visible'  # miss
    OCCLUDED = 'occluded'  # miss: in the field of view and range, an obstacle in between
    DROPOUT = 'dropout'  # miss
    UNKNOWN_TARGET = 'unknown target'  # error
    NO_ROBOT_POSE = 'no robot pose'  # error: not ready yet, says nothing about visibility


class KfResult(WireText):
    """Key ``result`` of status ``kf`` (also its message)."""

    FUSED = 'fused'  # a measurement was fused
    REJECTED = 'rejected'  # a measurement or miss message was refused
    NEGATIVE = 'negative'  # a miss was fused (negative information)


class BeliefPhase(WireText):
    """Key ``phase`` of status ``kf``: the form of the target's belief after the event."""

    SEARCH = 'search'  # a sample set, published on targets/<name>/belief
    FILTER = 'filter'  # handed over to the Gaussian filter: the belief cloud is empty


class KfCategory(WireText):
    """Key ``category`` of status ``kf``."""

    NONE = ''  # fused
    REINITIALISED = 'reinitialised'  # fused by restarting the filter from the measurement
    FRAME_ID = 'frame_id'
    NON_FINITE = 'non_finite'
    COVARIANCE = 'covariance'
    GATE = 'gate'
    POSTERIOR = 'posterior'
    STAMP = 'stamp'
    POSE = 'pose'


class RobotSimEvent(WireText):
    """Key ``event`` of status ``robot_sim``."""

    GOAL_ACCEPTED = 'goal_accepted'
    GOAL_REJECTED = 'goal_rejected'
    GOAL_REACHED = 'goal_reached'
    GOAL_ABORTED = 'goal_aborted'  # also a goal with no path on the map (not driven)


class MapResult(WireText):
    """Key ``result`` of the ``<node>/map`` statuses."""

    MISSION = 'mission'  # at start: the mission's map (or none: free space) is in use
    ACCEPTED = 'accepted'  # a map message replaced the map in use
    UNCHANGED = 'unchanged'  # a map message equal to the one in use (kept, caches too)
    REFUSED = 'refused'  # a bad map message: the map in use is kept
