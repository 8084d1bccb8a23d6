"""One registry of the planners by name: what `make_planner` and the planner node offer."""

from typing import Optional

from activeloc_ros.planners import baselines
from activeloc_ros.planners.base import Planner
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver.policy import Policy

PLANNERS = ('dp', 'greedy', 'nearest', 'random')


def make_planner(kind: str, mission, policy: Optional[Policy] = None, seed: int = 0,
                 views_per_target: int = 6, max_misses: Optional[int] = None) -> Planner:
    """
    Build a planner by name: 'dp' (needs `policy`), 'greedy', 'nearest' or 'random'.

    :param views_per_target: views per target of the 'nearest' and 'random' baselines.
    """
    if kind == 'dp':
        if policy is None:
            raise ValueError("planner 'dp' needs a policy")
        return DPPlanner(policy, max_misses)
    if kind == 'greedy':
        return baselines.GreedyPlanner(mission, max_misses)
    if kind == 'nearest':
        return baselines.NearestFirstPlanner(mission, views_per_target, max_misses)
    if kind == 'random':
        return baselines.RandomPlanner(mission, views_per_target, seed, max_misses)
    raise ValueError(f'planner must be one of {PLANNERS}, got {kind!r}')
