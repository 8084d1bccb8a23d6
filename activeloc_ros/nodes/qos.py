"""
Topic names and QoS profiles of the ROS interface (DESIGN.md section 4).

Every name is relative (no leading slash), so a node's namespace and remaps apply. Both ends
of a topic use the profile named here; latched state (the current goal, estimates, plans) is
reliable + transient local with depth 1 on both ends, so a late subscriber gets the last
message.
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

ROBOT_POSE_TOPIC = 'robot_pose'
GOAL_POSE_TOPIC = 'goal_pose'
OBSERVE_TARGET_TOPIC = 'observe_target'
PLANNER_PATH_TOPIC = 'planner/path'
PLANNER_MARKERS_TOPIC = 'planner/markers'
DIAGNOSTICS_TOPIC = 'diagnostics'


def measurement_topic(target_name: str) -> str:
    """Return the relative measurement topic of a target: 'targets/<name>/measurement'."""
    return f'targets/{target_name}/measurement'


def estimate_topic(target_name: str) -> str:
    """Return the relative estimate topic of a target: 'targets/<name>/estimate'."""
    return f'targets/{target_name}/estimate'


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


ROBOT_POSE_QOS = reliable(10)
GOAL_POSE_QOS = latched()
OBSERVE_TARGET_QOS = reliable(10)
MEASUREMENT_QOS = reliable(10)
ESTIMATE_QOS = latched()
PLANNER_PATH_QOS = latched()
PLANNER_MARKERS_QOS = latched()
# 'default' in DESIGN.md: the rmw default profile (reliable, volatile, keep last 10).
DIAGNOSTICS_QOS = reliable(10)
