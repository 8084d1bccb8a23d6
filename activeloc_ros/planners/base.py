"""
The interface every planner implements, and the per-target bookkeeping they share.

A planner is asked for the next action (where to go, which target to observe) given the
robot position and the live estimates, and is told whether that observation produced a
measurement. It never touches ROS: the planner node converts messages and publishes.
"""

from dataclasses import dataclass
import math
from typing import List, Optional, Sequence, Tuple

import numpy as np

Estimate = Tuple[np.ndarray, np.ndarray]  # (x (2,), P (2, 2))

OPEN, CLOSED, FAILED = 'open', 'closed', 'failed'


@dataclass
class Action:
    """Drive to `position` (2,) facing `heading`, then observe target `target`."""

    target: int
    position: np.ndarray
    heading: float
    view: int = -1
    radius: float = math.nan
    note: str = ''


@dataclass
class TargetLog:
    """Per-target counters kept by every planner."""

    status: str = OPEN
    measurements: int = 0
    misses: int = 0
    consecutive_misses: int = 0
    miss_radius: Optional[float] = None


class Planner:
    """
    Interface of every planner (the DP planner and the baselines).

    Call `next_action(robot_position, estimates)`; execute the action; call
    `report(measured)`; repeat until `next_action` returns None (mission complete).
    """

    name = 'planner'

    def __init__(self, n_targets: int, max_misses: int = 5):
        if max_misses < 1:
            raise ValueError(f'max_misses must be >= 1, got {max_misses}')
        self.max_misses = int(max_misses)
        self.targets: List[TargetLog] = [TargetLog() for _ in range(n_targets)]
        self.last: Optional[Action] = None
        self.last_measured = False
        self.done = False
        self.done_reason = ''

    def next_action(self, robot_position, estimates: Sequence[Estimate]) -> Optional[Action]:
        """Return the next action, or None when the mission is complete."""
        if self.done:
            return None
        action = self._decide(np.asarray(robot_position, dtype=float), estimates)
        if action is None:
            self.done = True
            self.done_reason = self.done_reason or 'policy stops'
        self.last = action
        return action

    def _decide(self, robot_position, estimates) -> Optional[Action]:
        raise NotImplementedError

    def report(self, measured: bool) -> None:
        """Record whether the last action's observation produced a measurement."""
        self.last_measured = bool(measured)
        if self.last is None:
            raise RuntimeError('report() called before any action')
        log = self.targets[self.last.target]
        if measured:
            log.measurements += 1
            log.consecutive_misses = 0
            log.miss_radius = None
            return
        log.misses += 1
        log.consecutive_misses += 1
        if math.isfinite(self.last.radius):
            # Exclude views at or beyond the closest radius that missed so far.
            log.miss_radius = min(self.last.radius, log.miss_radius or math.inf)
        if log.consecutive_misses >= self.max_misses and log.status != FAILED:
            log.status = FAILED

    def planned_path(self, estimates: Sequence[Estimate]) -> List[np.ndarray]:
        """Return the positions the planner expects to visit next (for display)."""
        return [] if self.last is None else [self.last.position]

    def allowed_views(self, target: int, radii: np.ndarray) -> np.ndarray:
        """
        Return the views (V,) of `target` that the miss rule still allows.

        Views at or beyond the radius of a miss are excluded until a measurement arrives;
        when that leaves nothing, the innermost ring stays allowed, except the view that
        just missed (with no measurement the estimate, and so that view's pose, is
        unchanged and would miss again).
        """
        log = self.targets[target]
        if log.miss_radius is None:
            return np.ones(radii.shape, dtype=bool)
        allowed = radii < log.miss_radius - 1e-9
        if not allowed.any():
            allowed = radii <= radii.min() + 1e-9
            last = self.last
            if last is not None and last.target == target and log.consecutive_misses \
                    and 0 <= last.view < allowed.size and allowed.sum() > 1:
                allowed[last.view] = False
        return allowed

    def grid_positions(self, target: int, centre) -> np.ndarray:
        """Return the world positions (V, 2) of target's views around `centre`."""
        raise NotImplementedError


def facing(position, target) -> float:
    """Return the heading (rad) from position towards target."""
    d = np.asarray(target, dtype=float) - np.asarray(position, dtype=float)
    return math.atan2(d[1], d[0])
