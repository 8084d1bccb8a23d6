"""A solved mission: the arrays the online planner reads, with the mission they solve."""

from dataclasses import dataclass, field
from typing import Dict

from activeloc_ros.mission.model import Mission
import numpy as np


@dataclass
class Policy:
    """
    A solved mission: every array the planner needs (layouts in README, 'Policy file').

    Arrays: views (G, V, 2), covariances (G, C, 2, 2), local_beta (G,),
    local_value / local_policy (G, V, C), local_next_cov (G, C, V), entry_views (E,),
    target_local (M,), target_centers (M, 2),
    entry_cov (M,), trajectory_view / trajectory_cov (M, E, K + 1), trajectory_steps (M, E),
    global_value / global_policy (2^W', W', E, K + 1) of the global DP's window,
    value_at_start (), start_target (), start_entry (); global_mode () 'exact' | 'approx',
    window_size () W, window_targets (W,) and tail_target () (-1: none; else W' = W + 1).
    An exact policy's window is every target (W' = W = M, format version 1's layout); an
    approximate one's is the first window of solver.window_dp, the DP planner solving the
    others online.
    """

    mission: Mission
    arrays: Dict[str, np.ndarray]
    stats: Dict[str, object] = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        """Return K, the padded local trajectory length."""
        return self.arrays['trajectory_view'].shape[-1] - 1
