"""
The search decision: where to look for a target whose belief is still a wide sample set.

While a target's belief is not tight and its last picture missed, every planner asks this
module for the next view (README, "Misses are information"). A candidate view is a rig pose
(c, h); its value is the belief's detection mass there against the travel to it, in the
units of the mission's objective H = (1 - rho) sum sqrt(tr P) + rho * distance:

    m(c, h) = sum_i w_i p_d(x_i | c, h),   value = (1 - rho) m G - rho |c - p|

with p the robot position and G = DETECTION_VALUE_M what a detection is worth, in metres of
sqrt(tr P). G was chosen on tuning seeds (paper_single seeds 1000-1019, hex10 1000-1002,
truths from the whole prior): G = 0.1, 0.25, 0.5, 1, 2 m gave mean H 0.227, 0.244, 0.247,
0.249, 0.261 on paper_single (gaussian) with 1.45, 1.05, 1.00, 0.85, 0.85 misses per target,
and in pixel mode 6.2, 4.9, 3.6, 3.6, 4.0 misses; 0.5 is the smallest value that keeps the
misses low in both modes. Scoring G by the belief's own spread sqrt(tr C) (10 m and more
while searching) made travel almost free: 64 m of driving on average against 34 m.

Candidates: the positions of the target's view grid centred on the belief's mean, plus the
middle ring of the same grid centred on a few samples spread through the belief (so that
mass far from the mean, as after a run of misses, stays within reach), each with
`n_headings` headings evenly spread and the heading that faces the mean. The target is
searched out (given up) when no candidate's detection mass reaches `give_up_mass`: little
detectable mass is left within reach.

For speed the mass is computed on a systematic subsample of at most `max_samples` samples
(weights preserved in expectation); the decision is deterministic for a given belief.

Obstacles (``world``, a :class:`~activeloc_ros.world.world.World`, or None for free space):
only standable candidates are kept (World.standable), travel is the grid path length
(World.travel; an unreachable view is never chosen), and p_d includes the line of sight
(:func:`~activeloc_ros.estimation.detection.fan_detection_probability`: one line of sight
per position and subsample point that some heading could detect). The target is searched
out also when every view that would detect it is unreachable. The path lengths come from
the tree Planner.prepare grew while the robot drove to where it decides (World.travel
caches it; a cell not prepared grows a tree of about the lazy limit in the decision), so a
decision is mostly its lines of sight: README, "Obstacles", for the measured times.
"""

from dataclasses import dataclass
import math
from typing import Optional

from activeloc_ros.estimation.detection import fan_detection_probability, line_of_sight
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.model import Mission
from activeloc_ros.solver.grid import ViewGrid
from activeloc_ros.world.world import LAZY_MARGIN_M, LAZY_REACH
import numpy as np

#: Detection mass below which no candidate is worth a picture: the target is searched out.
GIVE_UP_MASS = 0.02

#: What a detection is worth in the search score, in metres of sqrt(tr P) (module docstring).
DETECTION_VALUE_M = 0.5


SEARCH_BATCH = 64
"""Candidate positions whose lines of sight are tested at a time among obstacles."""


@dataclass
class SearchView:
    """A search decision: observe from `position` (2,) facing `heading`; `mass` in [0, 1]."""

    position: np.ndarray
    heading: float
    mass: float


def systematic_subsample(samples, weights, n: int):
    """
    Return at most n (samples (n, 2), weights (n,)) that represent the weighted set.

    Deterministic systematic resampling at offsets (k + 1/2) / n of the cumulative weight;
    a set of at most n samples is returned as it is (weights normalised).
    """
    samples = np.asarray(samples, dtype=float)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    if samples.shape[0] <= n:
        return samples, w
    idx = np.searchsorted(np.cumsum(w), (np.arange(n) + 0.5) / n)
    idx = np.minimum(idx, samples.shape[0] - 1)
    return samples[idx], np.full(n, 1.0 / n)


class SearchPlanner:
    """
    Search views of every target of a mission (one grid per target).

    `world`: the World whose obstacles the views obey (module docstring), or None for free
    space; a plain attribute, so that it can be set when a map arrives.
    """

    def __init__(self, mission: Mission, mode: str, dropout: float = 0.0,
                 n_headings: int = 12, spread_centres: int = 4, max_samples: int = 256,
                 give_up_mass: float = GIVE_UP_MASS,
                 detection_value_m: float = DETECTION_VALUE_M, world=None):
        if n_headings < 1:
            raise ValueError(f'n_headings must be >= 1, got {n_headings}')
        if max_samples < 1:
            raise ValueError(f'max_samples must be >= 1, got {max_samples}')
        if not (math.isfinite(detection_value_m) and detection_value_m > 0.0):
            raise ValueError(f'detection_value_m must be positive and finite, got '
                             f'{detection_value_m}')
        if not 0.0 < give_up_mass <= 1.0:
            raise ValueError(f'give_up_mass must be in (0, 1], got {give_up_mass}')
        self.stereo = StereoModel(mission.sensor)
        self.mode = mode
        self.dropout = float(dropout)
        self.grids = [ViewGrid(mission.target_grid(i)) for i in range(mission.n_targets)]
        self.headings = 2.0 * math.pi * np.arange(n_headings) / n_headings
        self.spread_centres = int(spread_centres)
        self.max_samples = int(max_samples)
        self.rho = mission.planner.rho
        self.detection_value_m = float(detection_value_m)
        self.give_up_mass = float(give_up_mass)
        self.world = world
        # Among obstacles each (position, sample) pair costs a line of sight: half the
        # subsample keeps a search decision within about 50 ms on hex10_warehouse.
        self.obstacle_samples = max(1, self.max_samples // 2)

    def candidates(self, target: int, samples, weights):
        """
        Return the candidate poses: positions (P, 2) and each one's headings (P, H).

        With a world only the standable positions are returned (P may be 0).

        :param samples: (N, 2) belief samples; weights (N,) their weights.
        """
        grid = self.grids[target]
        w = np.asarray(weights, dtype=float) / np.sum(weights)
        mean = w @ samples
        centres = [mean + grid.offsets]
        if self.spread_centres:
            # Samples at evenly spaced quantiles of the weight, ordered by bearing about
            # the mean: they spread the extra candidates over where the mass is.
            d = samples - mean
            order = np.argsort(np.arctan2(d[:, 1], d[:, 0]), kind='stable')
            cum = np.cumsum(w[order])
            q = (np.arange(self.spread_centres) + 0.5) / self.spread_centres
            picks = order[np.minimum(np.searchsorted(cum, q), order.size - 1)]
            n_r, n_phi = grid.config.rings, grid.config.bearings
            ring = (n_r - 1) // 2
            middle = grid.offsets[ring * n_phi:(ring + 1) * n_phi]
            centres += [samples[p] + middle for p in picks]
            if self.world is not None:
                # Among obstacles the mass left hides in places seen only from close by
                # (a shelf's face from its aisle): the inner ring round the same samples.
                inner = grid.offsets[:n_phi]
                centres += [samples[p] + inner for p in picks]
        pos = np.concatenate(centres)  # (P, 2)
        face = np.arctan2(mean[1] - pos[:, 1], mean[0] - pos[:, 0])
        heads = np.concatenate([np.broadcast_to(self.headings, (pos.shape[0],
                                                                self.headings.size)),
                                face[:, None]], axis=1)  # (P, H + 1)
        if self.world is not None:
            standable = self.world.standable(pos)
            pos, heads = pos[standable], heads[standable]
        return pos, heads

    def _decide_among_obstacles(self, samples, weights, pos, heads, position):
        """
        Return the best search view among obstacles, evaluated lazily (exact).

        The free-space mass m_free(c, h) bounds the occluded one from above (p_d times
        1[line of sight]), and the path length L the straight line from below, so
        (1 - rho) m_free G - rho |c - p| bounds a position's value. Positions are read in
        that order, a batch at a time (the lines of sight of its samples, then its path
        lengths), until no position left can beat the best one read. The target is
        searched out when no position's occluded mass reaches give_up_mass.
        """
        sub, w = systematic_subsample(samples, weights, self.obstacle_samples)
        free = fan_detection_probability(self.stereo, sub, pos, heads, self.mode,
                                         self.dropout)  # (P, H, n), free space
        scale = (1.0 - self.rho) * self.detection_value_m
        bound = np.where(free @ w >= self.give_up_mass, scale * (free @ w), -np.inf).max(1)
        straight = np.linalg.norm(pos - position, axis=1)
        upper = bound - self.rho * straight  # value <= upper
        order = np.argsort(-upper, kind='stable')
        order = order[np.isfinite(upper[order])]
        limit = LAZY_REACH * float(np.max(straight)) + LAZY_MARGIN_M
        best = (-np.inf, None, None)  # (value, position index, heading index)
        travel_all = self.world.travel(position, pos, limit)  # one (cached) tree for all
        for start in range(0, order.size, SEARCH_BATCH):
            batch = order[start:start + SEARCH_BATCH]
            if upper[batch[0]] <= best[0]:
                break
            shape = (batch.size, sub.shape[0], 2)
            seen = np.zeros(shape[:2])
            reach = np.any(free[batch] > 0.0, axis=1)  # (B, n): some heading may detect
            pairs = np.nonzero(reach)
            seen[pairs] = line_of_sight(self.world, pos[batch][pairs[0]], sub[pairs[1]])
            mass = (free[batch] * seen[:, None, :]) @ w  # (B, H), occluded
            gain = np.where(mass >= self.give_up_mass, scale * mass, -np.inf)
            h = np.argmax(gain, axis=1)
            g = gain[np.arange(batch.size), h]
            if not np.isfinite(g).any():
                continue
            travel = travel_all[batch]
            with np.errstate(invalid='ignore'):  # rho = 0 times an unreachable view's inf
                value = np.where(np.isfinite(travel), g - self.rho * travel, -np.inf)
            # A position beyond the limit has L > limit: it is read (the whole map searched)
            # only when it could still beat the best value so far, and is reachable at all.
            far = np.isfinite(g) & ~np.isfinite(travel) & \
                (g - self.rho * limit > max(best[0], float(np.max(value))))
            if far.any():
                far[far] = self.world.paths.connected(position, pos[batch][far])
                if far.any():
                    travel[far] = self.world.travel(position, pos[batch][far])
                    value[far] = g[far] - self.rho * travel[far]
            j = int(np.argmax(value))
            if value[j] > best[0]:
                best = (float(value[j]), int(batch[j]), int(h[j]))
        if best[1] is None:
            return None  # searched out, or every view that would detect it unreachable
        i, k = best[1], best[2]
        seen = line_of_sight(self.world, pos[i], sub)
        m = float((free[i, k] * seen) @ w)
        return SearchView(position=pos[i].copy(), heading=float(heads[i, k]), mass=m)

    def detection_mass(self, target: int, samples, weights, positions, headings):
        """
        Return sum_i w_i p_d(x_i | c, h) (P, H) on the subsample (occluded by the world).

        :param positions: (P, 2); headings: (P, H), each position's fan of headings.
        """
        sub, w = systematic_subsample(samples, weights, self.max_samples)
        p_d = fan_detection_probability(self.stereo, sub, positions, headings, self.mode,
                                        self.dropout, world=self.world)  # (P, H, n)
        return p_d @ w

    def decide(self, target: int, samples, weights, position, avoid=(),
               avoid_radius_m: float = 0.0) -> Optional[SearchView]:
        """
        Return the best search view of `target`, or None if it is searched out.

        :param samples: (N, 2) belief samples; weights (N,) non-negative, not all zero.
        :param position: (2,) robot position.
        :param avoid: world points (2,) of views whose goal was not reached: no candidate
            within avoid_radius_m of one is taken.
        """
        samples = np.asarray(samples, dtype=float)
        weights = np.asarray(weights, dtype=float)
        if samples.ndim != 2 or samples.shape[1] != 2 or samples.shape[0] != weights.size:
            raise ValueError(f'samples must be (N, 2) with N weights, got {samples.shape} '
                             f'and {weights.shape}')
        if not (np.all(np.isfinite(samples)) and np.all(np.isfinite(weights))
                and np.all(weights >= 0.0) and weights.sum() > 0.0):
            raise ValueError('belief samples and weights must be finite, weights >= 0 and '
                             'not all zero')
        pos, heads = self.candidates(target, samples, weights)
        for bad in avoid:
            keep = np.sum((pos - np.asarray(bad, dtype=float)) ** 2, axis=1) \
                > avoid_radius_m ** 2
            pos, heads = pos[keep], heads[keep]
        if pos.shape[0] == 0:
            return None  # no candidate the robot may stand on
        if self.world is not None:
            return self._decide_among_obstacles(samples, weights, pos, heads,
                                                np.asarray(position, dtype=float))
        mass = self.detection_mass(target, samples, weights, pos, heads).reshape(-1)
        if mass.max() < self.give_up_mass:
            return None
        positions = np.repeat(pos, heads.shape[1], axis=0)
        headings = heads.reshape(-1)
        gain = np.where(mass >= self.give_up_mass,
                        (1.0 - self.rho) * mass * self.detection_value_m, -np.inf)
        travel = np.linalg.norm(positions - np.asarray(position, dtype=float), axis=1)
        value = gain - self.rho * travel  # value = (1 - rho) m G - rho |c - p|
        k = int(np.argmax(value))
        return SearchView(position=positions[k].copy(), heading=float(headings[k]),
                          mass=float(mass[k]))
