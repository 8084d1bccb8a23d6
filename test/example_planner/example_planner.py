"""An out-of-tree planner: every target once, nearest first, from a standoff towards the robot."""

import math

from activeloc_ros import Action, Planner
import numpy as np


class OneLookPlanner(Planner):
    """Look at each open target until one picture measures it, nearest estimate first."""

    name = 'one_look'

    def __init__(self, mission, standoff_m=15.0, max_misses=None):
        super().__init__(mission.n_targets, max_misses or mission.planner.max_misses)
        self.standoff_m = float(standoff_m)

    def _decide(self, position, estimates):
        todo = [i for i, t in enumerate(self.targets) if t.status == 'open' and not t.measurements]
        if not todo:
            return None
        i = min(todo, key=lambda k: float(np.linalg.norm(estimates[k][0] - position)))
        x = np.asarray(estimates[i][0], dtype=float)
        away = position - x
        goal = x + self.standoff_m * away / max(float(np.linalg.norm(away)), 1e-9)
        return Action(target=i, position=goal, heading=math.atan2(x[1] - goal[1], x[0] - goal[0]))

    def grid_positions(self, target, centre):
        """Return no view grid (the planner node draws none)."""
        return np.zeros((0, 2))


def make(mission, policy=None, seed=0, **options):
    """Build the planner: the factory that the entry point names."""
    return OneLookPlanner(mission, **options)
