"""
When the robot has reached a goal, or given it up, from the robot poses it publishes.

The planner's rule, on the BASE pose received against the base goal. A pose counts once it
is received after the goal was sent; it is *within the tolerance* when its distance to the
goal is at most ``tolerance`` (m) and its heading differs from the goal's by at most
``yaw_tolerance`` (rad), Nav2's goal checker defaults being 0.25 m and 0.25 rad. Within the
tolerance is not yet there: robot_sim may publish a pose short of the goal on its last step
but one (a long wall-clock tick) and snaps to it on the next, and a pose the robot published
before it took the goal passes when the goal is a short hop (a search view a millimetre from
the last one). So, within the tolerance, the robot has arrived when

* the pose is the goal exactly (position bit for bit, heading within 1e-9 rad): robot_sim's
  last step, so the picture and the next decision start exactly where the direct loop's do;
* or it stands still (the pose equals the one received before it) and differs from where the
  robot was when the goal was sent (unless it was at the goal already): a robot that stops
  short of the goal but within the tolerance;
* or it has been within the tolerance for SETTLE_S: a robot whose pose jitters at rest.

The robot has *stalled* (it gave the goal up: a Nav2 robot simply stops) when it is outside
the tolerance and has stayed within STILL_FRACTION of both tolerances of one pose for
``stall_s``. Times are seconds of the caller's clock (the node's: ROS time, so ``/clock``
drives them under ``use_sim_time``).
"""

import math
from typing import Optional, Tuple

import numpy as np

SETTLE_S = 1.0
"""Seconds within the tolerance after which the robot has arrived in any case."""

HEADING_TOL = 1e-9
"""Headings this close (rad) are the same (a heading crosses DDS as a quaternion)."""

STILL_FRACTION = 0.5
"""A robot that moved less than this fraction of the tolerances stands still (stall)."""

Pose2D = Tuple[np.ndarray, float]  # (position (2,), heading)


def _same(a: Pose2D, b: Pose2D) -> bool:
    return bool(np.array_equal(a[0], b[0])) and a[1] == b[1]


def _yaw_error(a: float, b: float) -> float:
    return abs(math.remainder(a - b, 2.0 * math.pi))


def _at(pose: Pose2D, position, heading: float) -> bool:
    return bool(np.array_equal(pose[0], position)) and \
        _yaw_error(pose[1], heading) <= HEADING_TOL


def _near(a: Pose2D, b: Pose2D, tolerance: float, yaw_tolerance: float) -> bool:
    return float(np.linalg.norm(a[0] - b[0])) <= tolerance and \
        _yaw_error(a[1], b[1]) <= yaw_tolerance


class ArrivalCheck:
    """Follow the robot's poses towards one goal at a time (module docstring)."""

    def __init__(self):
        self._goal: Optional[Pose2D] = None
        self._start: Optional[Pose2D] = None  # the robot's pose when the goal was sent
        self._previous: Optional[Pose2D] = None  # the pose received before the latest
        self._latest: Optional[Pose2D] = None  # the latest pose received after the goal
        self._near_since: Optional[float] = None
        self._anchor: Optional[Pose2D] = None  # where the robot has stood since _anchor_at
        self._anchor_at = 0.0

    def start(self, position, heading: float, robot: Pose2D, now: float) -> None:
        """Take a new goal (or the same one again), sent at `now` with the robot at `robot`."""
        self._goal = (np.array(position, dtype=float), float(heading))
        self._start = (np.array(robot[0], dtype=float), float(robot[1]))
        self._latest, self._near_since = None, None
        self._anchor, self._anchor_at = self._start, now

    def pose(self, position, heading: float, now: float, tolerance: float = 0.0,
             yaw_tolerance: float = 0.0) -> None:
        """Note a robot pose as it is received at `now` (tolerances: for the stall check)."""
        pose = (np.array(position, dtype=float), float(heading))
        if self._goal is None:
            return
        self._previous, self._latest = self._latest, pose
        if not _near(pose, self._anchor, STILL_FRACTION * tolerance,
                     STILL_FRACTION * yaw_tolerance):
            self._anchor, self._anchor_at = pose, now  # it moves: the stall clock restarts

    def within(self, tolerance: float, yaw_tolerance: float) -> bool:
        """Return True if the latest pose since the goal is within the tolerance of it."""
        return self._goal is not None and self._latest is not None and \
            _near(self._latest, self._goal, tolerance, yaw_tolerance)

    def arrived(self, tolerance: float, yaw_tolerance: float, now: float) -> bool:
        """Return True once the robot has reached the goal (time `now`)."""
        if not self.within(tolerance, yaw_tolerance):
            self._near_since = None
            return False
        if self._near_since is None:
            self._near_since = now
        goal, heading = self._goal
        if _at(self._latest, goal, heading):
            return True
        moved = _at(self._start, goal, heading) or not _same(self._latest, self._start)
        still = self._previous is not None and _same(self._latest, self._previous)
        return (moved and still) or now - self._near_since >= SETTLE_S

    def stalled(self, tolerance: float, yaw_tolerance: float, stall_s: float,
                now: float) -> bool:
        """Return True if the robot stands still outside the tolerance for `stall_s`."""
        if self._goal is None or self.within(tolerance, yaw_tolerance):
            return False
        return now - self._anchor_at >= stall_s
