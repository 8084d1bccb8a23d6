"""
Switch costs of the global DP among obstacles: grid path lengths instead of straight lines.

In free space the global DP prices a switch from a trajectory position p to entry j' of
target i' by |p - entry_i'j'| (eq. 15-16). Among obstacles (README, "Obstacles") it is the
path length on the inflated grid, and an entry that is not allowed (inside an obstacle, or
out of sight of the target's prior mean) is not an entry: inf. A target none of whose
entries is allowed is entered at its nearest allowed view instead, whatever the entry's
name (the length from the nearest allowed view's cell centre, within sqrt(2) / 2 cell). A
trajectory position where the robot cannot stand is one it never takes online (its
views are only allowed ones), so the switch from there keeps the straight line.

The graph is undirected, so one Dijkstra from each entry gives its length to every
trajectory position: M E runs (100 for hex10), not one per position.
"""

from activeloc_ros.world.world import World
import numpy as np


def switch_lengths(world: World, positions, entry_positions, centres, grid_views):
    """
    Return the switch lengths (..., M, E) and the allowed entries (M, E).

    :param positions: (..., 2) where the robot switches from: its position along each local
        trajectory (M, E, K + 1, 2), and its start.
    :param entry_positions: (M, E, 2) the entries of every target's grid.
    :param centres: (M, 2) the grids' centres (the prior means).
    :param grid_views: (M, V, 2) every view of each target's grid, in the world.
    """
    positions = np.asarray(positions, dtype=float)
    m, n_e = entry_positions.shape[:2]
    flat = positions.reshape(-1, 2)
    out = np.empty((len(flat), m, n_e))
    allowed = np.zeros((m, n_e), dtype=bool)
    for i in range(m):
        allowed[i] = world.allowed(centres[i], entry_positions[i])
        if allowed[i].any():
            for j in range(n_e):
                out[:, i, j] = world.travel(entry_positions[i, j], flat) if allowed[i, j] \
                    else np.inf
        else:
            views = grid_views[i][world.allowed(centres[i], grid_views[i])]
            out[:, i, :] = world.paths.nearest_lengths(views, flat)[:, None]
    stand = world.standable(flat)
    straight = np.linalg.norm(flat[:, None, None, :] - entry_positions[None], axis=-1)
    out[~stand] = straight[~stand]
    return out.reshape(positions.shape[:-1] + (m, n_e)), allowed
