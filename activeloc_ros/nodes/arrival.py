"""
When the robot has reached a goal, from the robot poses it publishes (the planner's rule).

A pose counts once it is received after the goal was sent and lies within the tolerance of
the goal. Within the tolerance is not yet there: robot_sim may publish a pose a few
centimetres short of the goal on its last step but one (a long wall-clock tick) and snaps to
it on the next, and a pose the robot published before it took the goal passes when the goal
is a short hop (a search view a millimetre from the last one). So, within the tolerance,
the robot has arrived when

* the pose is the goal exactly (position bit for bit, heading within 1e-9 rad): robot_sim's
  last step, so the picture and the next decision start exactly where the direct loop's do;
* or it stands still (the pose equals the one received before it) and differs from where the
  robot was when the goal was sent (unless it was at the goal already): a robot that stops
  short of the goal but within the tolerance;
* or it has been within the tolerance for SETTLE_S: a robot whose pose jitters at rest.
"""

import math
from typing import Optional, Tuple

import numpy as np

SETTLE_S = 1.0
"""Wall seconds within the tolerance after which the robot has arrived in any case."""

HEADING_TOL = 1e-9
"""Headings this close (rad) are the same (a heading crosses DDS as a quaternion)."""

Pose2D = Tuple[np.ndarray, float]  # (position (2,), heading)


def _same(a: Pose2D, b: Pose2D) -> bool:
    return bool(np.array_equal(a[0], b[0])) and a[1] == b[1]


def _at(pose: Pose2D, position, heading: float) -> bool:
    return bool(np.array_equal(pose[0], position)) and \
        abs(math.remainder(pose[1] - heading, 2.0 * math.pi)) <= HEADING_TOL


class ArrivalCheck:
    """Follow the robot's poses towards one goal at a time (module docstring)."""

    def __init__(self):
        self._goal = None  # (position (2,), heading)
        self._start: Optional[Pose2D] = None  # the robot's pose when the goal was sent
        self._previous: Optional[Pose2D] = None  # the pose received before the latest
        self._latest: Optional[Pose2D] = None  # the latest pose received after the goal
        self._near_since: Optional[float] = None

    def start(self, position, heading: float, robot: Pose2D) -> None:
        """Take a new goal, sent while the robot was at `robot` (its latest pose)."""
        self._goal = (np.array(position, dtype=float), float(heading))
        self._start = (np.array(robot[0], dtype=float), float(robot[1]))
        self._latest, self._near_since = None, None

    def pose(self, position, heading: float) -> None:
        """Note a robot pose as it is received."""
        pose = (np.array(position, dtype=float), float(heading))
        if self._goal is not None:
            self._previous, self._latest = self._latest, pose

    def arrived(self, tolerance: float, now: float) -> bool:
        """Return True once the robot has reached the goal (wall time `now`)."""
        if self._goal is None or self._latest is None:
            return False
        goal, heading = self._goal
        if float(np.linalg.norm(self._latest[0] - goal)) > tolerance:
            self._near_since = None
            return False
        if self._near_since is None:
            self._near_since = now
        if _at(self._latest, goal, heading):
            return True
        moved = _at(self._start, goal, heading) or not _same(self._latest, self._start)
        still = self._previous is not None and _same(self._latest, self._previous)
        return (moved and still) or now - self._near_since >= SETTLE_S
