"""
RViz markers of the planner: targets, 95 % ellipses, the current grid and goal.

Namespaces (MarkerArray on ``planner/markers``, frame ``map``): ``estimates`` (a sphere per
target), ``ellipses`` (95 % confidence ellipse per target, a line strip), ``grid`` (the
views of the current target's grid, points), ``goal`` (an arrow at the current goal).
Colours: open targets blue, failed red, closed green.
"""

from activeloc_ros.nodes.conversions import yaw_to_quaternion
from activeloc_ros.nodes.interface import FRAME_ID
from activeloc_ros.planners.base import CLOSED, FAILED
from activeloc_ros.solver.covspace import ellipse_points
from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

_COLOURS = {CLOSED: (0.1, 0.7, 0.2), FAILED: (0.9, 0.1, 0.1)}


def _marker(ns: str, mid: int, kind: int, stamp, frame_id: str, rgb) -> Marker:
    m = Marker()
    m.header.frame_id = frame_id
    m.header.stamp = stamp
    m.ns = ns
    m.id = mid
    m.type = kind
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    m.color = ColorRGBA(r=float(rgb[0]), g=float(rgb[1]), b=float(rgb[2]), a=1.0)
    return m


def mission_markers(names, estimates, planner, goal, stamp,
                    frame_id: str = FRAME_ID) -> MarkerArray:
    """Build the planner's MarkerArray from the live estimates and its state."""
    out = MarkerArray()
    for i, (name, est) in enumerate(zip(names, estimates)):
        if est is None:
            continue
        x, P = est
        rgb = _COLOURS.get(planner.targets[i].status, (0.2, 0.4, 0.9))
        sphere = _marker('estimates', i, Marker.SPHERE, stamp, frame_id, rgb)
        sphere.pose.position.x, sphere.pose.position.y = float(x[0]), float(x[1])
        sphere.scale.x = sphere.scale.y = sphere.scale.z = 1.0
        sphere.text = name
        out.markers.append(sphere)
        strip = _marker('ellipses', i, Marker.LINE_STRIP, stamp, frame_id, rgb)
        strip.scale.x = 0.2
        strip.points = [Point(x=float(p[0]), y=float(p[1]), z=0.0)
                        for p in ellipse_points(x, P, n=48)]
        out.markers.append(strip)
    grid_fn = getattr(planner, 'grid_positions', None)
    if goal is not None and estimates[goal.target] is not None and grid_fn is not None:
        pts = grid_fn(goal.target, estimates[goal.target][0])
        grid = _marker('grid', 0, Marker.POINTS, stamp, frame_id, (0.6, 0.6, 0.6))
        grid.scale.x = grid.scale.y = 0.5
        grid.points = [Point(x=float(p[0]), y=float(p[1]), z=0.0) for p in pts]
        out.markers.append(grid)
    if goal is not None:
        arrow = _marker('goal', 0, Marker.ARROW, stamp, frame_id, (1.0, 0.6, 0.0))
        arrow.pose.position.x, arrow.pose.position.y = map(float, goal.position)
        arrow.pose.orientation = yaw_to_quaternion(goal.heading)
        arrow.scale.x, arrow.scale.y, arrow.scale.z = 3.0, 0.5, 0.5
        out.markers.append(arrow)
    return out
