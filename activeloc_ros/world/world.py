"""
The world a mission runs in: which views the robot may take, what travel costs, what it sees.

Every planner, the simulated sensor, the beliefs' detection probability and the simulated
robot ask one :class:`World`, so that they agree on the rules (README, "Obstacles"):

* a view is allowed when the robot may stand there (its cell free after inflation) and the
  camera there sees the target's estimate (:meth:`allowed`);
* travel costs the path length on the inflated grid (:meth:`travel`), never less than the
  straight line, so a planner may rank candidates by the straight line and ask for the path
  lengths of the few it needs;
* the camera sees a point when the exact segment to it touches no obstacle, the point's own
  cell spared (:meth:`sees`, OccupancyMap.sees);
* the robot drives the waypoints of :meth:`path`, straight segments free on the inflated grid.

A mission without a map has no World: everything is free space, as in the paper.
"""

from typing import Optional, Tuple

from activeloc_ros.mission.model import Mission
from activeloc_ros.world.occupancy import as_points, OccupancyMap, read_map_file
from activeloc_ros.world.paths import GridPaths
import numpy as np

# How far a lazy path search first grows (best_by_travel): LAZY_REACH times the farthest
# candidate's straight line, plus LAZY_MARGIN_M.
LAZY_REACH = 1.5
LAZY_MARGIN_M = 10.0


class World:
    """
    An occupancy map with its grid paths: the obstacles every part of a mission obeys.

    Attributes: map (OccupancyMap), paths (GridPaths).
    """

    def __init__(self, occupancy: OccupancyMap, cache_size: int = 32):
        """
        Build the world of a map.

        :param occupancy: the OccupancyMap (inflated by the robot's radius already).
        :param cache_size: how many path trees (one per source cell) to keep.
        """
        if not isinstance(occupancy, OccupancyMap):
            raise ValueError(f'occupancy must be an OccupancyMap, got {type(occupancy).__name__}')
        self.map = occupancy
        self.paths = GridPaths(occupancy, cache_size)

    @classmethod
    def from_mission(cls, mission: Mission) -> Optional['World']:
        """
        Return the World of the mission's map, or None for a mission without one.

        :raises ValueError: when the map files are not where the mission was loaded from,
            or no longer match the sha256 the mission pinned.
        """
        config = mission.map
        if config is None:
            return None
        if config.path is None:
            raise ValueError(f'mission {mission.name!r}: its map {config.file!r} has no '
                             'folder (a mission read from a policy file): load the mission '
                             'file itself')
        map_file = read_map_file(config.path)
        if map_file.sha256 != config.sha256:
            raise ValueError(f'map file {config.path!r} changed since the mission was loaded '
                             f'(sha256 {map_file.sha256[:12]}..., pinned '
                             f'{str(config.sha256)[:12]}...)')
        return cls(OccupancyMap.from_values(
            map_file.values, map_file.resolution, map_file.origin,
            occupied_thresh=map_file.occupied_thresh, allow_unknown=config.allow_unknown,
            robot_radius_m=config.robot_radius_m))

    def standable(self, points) -> np.ndarray:
        """
        Return whether the robot may stand at each point (its cell free after inflation).

        :param points: (..., 2) world points.
        :return: (...,) bool.
        """
        return self.map.free(points)

    def sees(self, camera, points) -> np.ndarray:
        """
        Return whether a camera at `camera` sees each point (exact; own cell spared).

        :param camera: (..., 2) world points, broadcast against points.
        :param points: (..., 2) world points.
        :return: bool array of the broadcast shape without the last axis.
        """
        return self.map.sees(camera, points)

    def allowed(self, estimate, views) -> np.ndarray:
        """
        Return which views of a target may be taken: standable, and seeing the estimate.

        :param estimate: (2,) the target's estimate (or prior mean).
        :param views: (V, 2) world positions of the views.
        :return: (V,) bool.
        """
        v = as_points('views', views)
        e = as_points('estimate', estimate)
        if e.shape != (2,):
            raise ValueError(f'estimate must have shape (2,), got {e.shape}')
        ok = self.map.free(v)
        if np.any(ok):
            ok[ok] = self.map.sees(v[ok], e)
        return ok

    def travel(self, start, goals, limit=None) -> np.ndarray:
        """
        Return the path lengths in m from start to each goal (inf where unreachable).

        :param start: (2,) world point (its Dijkstra tree is cached).
        :param goals: (..., 2) world points.
        :param limit: search only this far (m): a goal farther away may be inf too (a cached
            tree grown farther knows it: GridPaths).
        :return: (...,) lengths, each at least the straight line.
        """
        return self.paths.lengths(start, goals, limit)

    def prepare(self, point) -> bool:
        """
        Grow the path tree of the whole map from `point`, for the decisions taken there.

        Call it while the robot drives to `point` (Planner.prepare): a decision from there
        then reads every path length from the cache instead of growing a tree (about 25 ms
        on hex10_warehouse's 120,000 cells). Lengths are the same either way.

        :param point: (2,) world point.
        :return: whether the point is standable (else nothing is grown).
        """
        return self.paths.prepare(point)

    def best_by_travel(self, start, goals, gain, rho: float) -> Tuple[Optional[int], np.ndarray]:
        """
        Return argmax_k gain_k - rho L(start, goal_k) and the values, searching lazily.

        The planners' choice among obstacles (README, "Obstacles"). L is at least the
        straight line, so the path search first grows only LAZY_REACH times the farthest
        candidate's straight line plus LAZY_MARGIN_M: a goal it does not reach has value
        <= gain - rho limit, and when the best goal reached beats that for every reachable
        goal not reached, the answer is exact. Otherwise the whole map is searched. First
        index on ties.

        :param goals: (K, 2) world points.
        :param gain: (K,) what each goal is worth before its travel; -inf: not a candidate.
        :param rho: the travel weight, >= 0.
        :return: (index, or None when no candidate is reachable; values (K,), -inf where
            not a candidate or unreachable).
        """
        goals = as_points('goals', goals).reshape(-1, 2)
        gain = np.asarray(gain, dtype=float).reshape(-1)
        candidate = np.isfinite(gain)
        if not candidate.any():
            return None, np.full(len(gain), -np.inf)
        straight = np.linalg.norm(goals - np.asarray(start, dtype=float), axis=1)
        limit = LAZY_REACH * float(np.max(straight[candidate])) + LAZY_MARGIN_M
        for reach in (limit, None):
            travel = self.travel(start, goals, reach)
            with np.errstate(invalid='ignore'):  # rho = 0 times an unreachable goal's inf
                value = np.where(candidate & np.isfinite(travel), gain - rho * travel, -np.inf)
            best = int(np.argmax(value))
            unread = candidate & ~np.isfinite(travel)
            if unread.any():  # beyond the limit, not unreachable
                unread[unread] = self.paths.connected(start, goals[unread])
            if reach is None or not unread.any() or (
                    np.isfinite(value[best])
                    and value[best] > np.max(gain[unread]) - rho * reach):
                break
        return (best if np.isfinite(value[best]) else None), value

    def path(self, start, goal) -> Optional[np.ndarray]:
        """
        Return the waypoints (K, 2) from start to goal, K >= 2, or None if unreachable.

        :param start: (2,) world point.
        :param goal: (2,) world point.
        """
        return self.paths.waypoints(start, goal)


def free_space_travel(start, goals) -> np.ndarray:
    """Return the straight-line distances (...,) from start (2,) to goals (..., 2)."""
    return np.linalg.norm(np.asarray(goals, dtype=float) - np.asarray(start, dtype=float),
                          axis=-1)
