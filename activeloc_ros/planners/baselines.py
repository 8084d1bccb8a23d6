"""
Baseline planners behind the same interface as the DP planner.

* ``greedy``: next-best-view. Each step, the view of any open target that maximises
  (1 - rho) w sqrt(tr P - tr P+) - rho |p - view|, with P+ the exact KF update from that
  view, traces measured on the DP's discrete set C (so the gain of yet another picture
  from the same place reaches 0), and w the visible fraction of the estimate's 2-sigma
  ellipse from that view (only views that see all of it, when any do); the mission stops
  when no step has a positive value.
* ``nearest``: nearest target first, a fixed number n of views per target on one ring,
  starting at the bearing nearest the robot and stepping max(1, N_phi // n) bearings (so
  adjacent bearings when n > N_phi / 2, as with the default 6 of 10), on the ring that
  minimises that target's predicted (1 - rho) sqrt(tr P_n) + rho (distance to the ring +
  distance around it), among the rings from which the estimate's 2-sigma ellipse is fully
  in view (the outer ring if none is).
* ``random``: targets in random order, a fixed number of uniformly random views each.

All three use the same view grids as the DP planner (centred on the live estimate, facing
it), the same obstacle rules (only the views that Planner.allowed_views allows, travel
priced by path length) and the same search phase
(:class:`~activeloc_ros.planners.base.Planner`): after a miss of a target whose belief is
still a sample set, the search planner picks the view; a target fails when it is searched
out, or after `max_misses` misses in a row.
"""

import math
from typing import Callable, List, Optional

from activeloc_ros.estimation.kalman import fuse_cov
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.model import Mission
from activeloc_ros.persistence import restore_rng, rng_state, StateReader
from activeloc_ros.planners.base import Action, CLOSED, facing, FAILED, OPEN, Planner
from activeloc_ros.solver.covspace import CovarianceSet
from activeloc_ros.solver.grid import ViewGrid
import numpy as np


class _GridPlanner(Planner):
    """Shared plumbing: per-target grids and view covariances."""

    def __init__(self, mission: Mission, max_misses: Optional[int] = None):
        super().__init__(mission.n_targets, max_misses or mission.planner.max_misses)
        self.mission = mission
        self.rho = mission.planner.rho
        stereo = StereoModel(mission.sensor)
        self.stereo = stereo
        self.covsets = []
        self.grids: List[ViewGrid] = []
        self.view_cov = []
        for i in range(mission.n_targets):
            grid = ViewGrid(mission.target_grid(i))
            self.grids.append(grid)
            # Q of a target at the grid centre, seen from each view (faces the centre).
            self.view_cov.append(stereo.world_cov(np.zeros(2), grid.offsets, grid.headings))
            beta = float(np.max(np.trace(self.view_cov[-1], axis1=1, axis2=2)))
            self.covsets.append(CovarianceSet(mission.cov_space, beta))

    def visibility(self, i: int, x, P) -> np.ndarray:
        """
        Return, per view (V,), the fraction of the estimate's 2-sigma ellipse that is visible.

        Nine points (the mean and eight on the 2-sigma ellipse) stand in for where the
        target may be; a view that sees none of them would most likely miss.
        """
        grid = self.grids[i]
        angles = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
        circle = np.concatenate([[[0.0, 0.0]], 2.0 * np.stack([np.cos(angles),
                                                               np.sin(angles)], 1)])
        pts = np.asarray(x) + circle @ np.linalg.cholesky(np.asarray(P)).T  # (9, 2)
        centres = np.asarray(x) + grid.offsets
        seen = self.stereo.visible(pts[None, :, :], centres[:, None, :],
                                   grid.headings[:, None])
        return seen.mean(axis=1)

    def projected_gain(self, i: int, P, fused) -> np.ndarray:
        """
        Return sqrt(max(0, tr Pi(P) - tr Pi(P+))) per candidate (the DP's reward model).

        Measured on the discrete set C like the DP's reward, so that staying in place
        stops paying once the covariance no longer changes cell (the raw trace decrease
        would stay positive forever).
        """
        cs = self.covsets[i]
        before = cs.traces[cs.project(np.asarray(P))]
        after = cs.traces[cs.project(fused)]
        return np.sqrt(np.maximum(0.0, before - after))

    def grid_positions(self, target: int, centre) -> np.ndarray:
        """Return the world positions (V, 2) of target's views around `centre`."""
        return np.asarray(centre) + self.grids[target].offsets

    def allowed(self, i: int, x) -> np.ndarray:
        """Return which views (V,) of target i's grid around x may be taken (shared rules)."""
        return self.allowed_views(i, x, np.asarray(x) + self.grids[i].offsets)

    def action(self, i: int, view: int, estimates, note: str = '') -> Action:
        """Return the action that observes target i from `view` of its live grid."""
        x = np.asarray(estimates[i][0])
        goal = x + self.grids[i].offsets[view]
        return Action(target=i, position=goal, heading=facing(goal, x), view=int(view),
                      radius=float(self.grids[i].radii[view]), note=note)

    def open_targets(self) -> List[int]:
        """Return the indices of targets neither closed nor failed."""
        return [i for i, t in enumerate(self.targets) if t.status == OPEN]


class GreedyPlanner(_GridPlanner):
    """Myopic next-best-view over every open target."""

    name = 'greedy'

    def _decide(self, position, estimates) -> Optional[Action]:
        best = (0.0, None, None)
        pooled = []  # among obstacles: (target, goals, value before travel) of every target
        for i in self.open_targets():
            x, P = estimates[i]
            fused = fuse_cov(np.asarray(P)[None], self.view_cov[i])  # (P^-1 + Q^-1)^-1
            seen = self.visibility(i, x, P)
            ok = self.allowed(i, x)
            if not ok.any():
                continue
            # Views that see the whole 2-sigma ellipse, when there are any: a myopic step
            # towards a partly visible target mostly buys a miss.
            whole = ok & (seen >= 1.0)
            allowed = whole if np.any(whole) else ok
            gain = (1.0 - self.rho) * (seen * self.projected_gain(i, P, fused))
            goals = np.asarray(x) + self.grids[i].offsets
            if self.world is not None:
                pooled.append((i, goals, np.where(allowed, gain, -np.inf)))
                continue
            value = gain - self.rho * np.linalg.norm(goals - position, axis=1)
            value = np.where(allowed, value, -np.inf)
            a = int(np.argmax(value))
            if np.isfinite(value[a]) and value[a] > best[0]:
                best = (float(value[a]), i, a)
        if pooled:
            # One lazy path search over every target's views (World.best_by_travel).
            k, value = self.world.best_by_travel(
                position, np.concatenate([g for _, g, _ in pooled]),
                np.concatenate([v for _, _, v in pooled]), self.rho)
            if k is not None and value[k] > 0.0:
                sizes = np.cumsum([len(g) for _, g, _ in pooled])
                j = int(np.searchsorted(sizes, k, side='right'))
                best = (float(value[k]), pooled[j][0], k - (sizes[j - 1] if j else 0))
        if best[1] is None:
            self.done_reason = 'no view has a positive greedy value'
            return None
        return self.action(best[1], best[2], estimates, 'greedy')


class NearestFirstPlanner(_GridPlanner):
    """Nearest target first, `views_per_target` views on its best ring."""

    name = 'nearest'

    def __init__(self, mission: Mission, views_per_target: int = 6,
                 max_misses: Optional[int] = None):
        super().__init__(mission, max_misses)
        if views_per_target < 1:
            raise ValueError(f'views_per_target must be >= 1, got {views_per_target}')
        self.n_views = int(views_per_target)
        self.current: Optional[int] = None
        self.queue: List[int] = []
        self.taken = 0

    def _ring_plan(self, i: int, x, P, entry_bearing: int) -> List[int]:
        """Return the views of the ring minimising predicted cost, starting near entry."""
        grid = self.grids[i]
        n_phi, n_r = grid.config.bearings, grid.config.rings
        step = max(1, n_phi // self.n_views)
        best = (math.inf, [])
        fallback = (math.inf, [])  # among obstacles: the best ring whatever it fits
        seen = self.visibility(i, x, P)
        ok = self.allowed(i, x)
        for k in range(n_r):
            planned = [k * n_phi + (entry_bearing + s * step) % n_phi
                       for s in range(self.n_views)]
            views = []
            for v in planned:  # among obstacles, a blocked view by its nearest allowed one
                v = v if ok[v] and v not in views else self._substitute(i, v, ok, views)
                if v is not None:
                    views.append(v)
            if not views:
                continue
            cov = np.asarray(P, dtype=float)
            for v in views:
                cov = fuse_cov(cov, self.view_cov[i][v])
            pts = grid.offsets[views]
            travel = (grid.config.radius_m - grid.radii[views[0]]
                      + float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
            cost = (1.0 - self.rho) * math.sqrt(np.trace(cov)) + self.rho * travel
            if cost < fallback[0]:
                fallback = (cost, views)
            if seen[views[0]] < 1.0 and k < n_r - 1:
                continue  # the 2-sigma ellipse does not fit in view: expect misses
            if cost < best[0]:
                best = (cost, views)
        # In free space the outer ring always qualifies; among obstacles it may be blocked
        # where an inner ring is not.
        return best[1] or fallback[1]

    def _start_target(self, position, estimates) -> Optional[Action]:
        candidates = self.open_targets()
        if not candidates:
            self.done_reason = 'every target visited'
            return None
        if self.world is None:
            dist = [np.linalg.norm(np.asarray(estimates[i][0]) - position) for i in candidates]
        else:  # the path to the target's nearest allowed view; inf: none reachable
            dist = []
            for i in candidates:
                x = np.asarray(estimates[i][0])
                ok = self.allowed(i, x)
                dist.append(float(np.min(self.travel(position, x + self.grids[i].offsets[ok])))
                            if ok.any() else math.inf)
            if not np.isfinite(dist).any():
                for i in candidates:
                    self.fail(i, 'no allowed view is reachable')
                self.done_reason = 'no open target has a reachable allowed view'
                return None
        i = candidates[int(np.argmin(dist))]
        x = np.asarray(estimates[i][0])
        bearing = math.atan2(position[1] - x[1], position[0] - x[0])
        n_phi = self.grids[i].config.bearings
        entry = int(round(bearing / (2 * math.pi) * n_phi)) % n_phi
        self.current = i
        self.queue = self._ring_plan(i, x, estimates[i][1], entry)
        self.taken = 0
        return self._next_view(position, estimates)

    def _next_view(self, position, estimates) -> Optional[Action]:
        # Among obstacles the live grid moves with the estimate: a planned view that is no
        # longer allowed is replaced by the allowed view of its ring nearest in bearing not
        # already planned, else dropped (None once none is left: the target is done).
        i = self.current
        ok = self.allowed(i, estimates[i][0])
        while self.queue and not ok[self.queue[0]]:
            substitute = self._substitute(i, self.queue[0], ok, self.queue)
            if substitute is None:
                self.queue.pop(0)
            else:
                self.queue[0] = substitute
        if not self.queue:
            return None
        return self.action(i, self.queue[0], estimates, 'nearest-first ring view')

    def _substitute(self, i: int, view: int, ok, taken) -> Optional[int]:
        """Return the allowed view of view's ring nearest it in bearing, not taken; or None."""
        n_phi = self.grids[i].config.bearings
        ring, bearing = divmod(view, n_phi)
        for step in range(1, n_phi // 2 + 1):
            for b in (bearing + step, bearing - step):
                v = ring * n_phi + b % n_phi
                if ok[v] and v not in taken:
                    return v
        return None

    def report(self, measured: bool) -> None:
        """Advance along the ring plan after a measurement."""
        super().report(measured)
        if measured and self.queue:
            self.queue.pop(0)
            self.taken += 1

    def _decide(self, position, estimates) -> Optional[Action]:
        # Among obstacles a target's planned views can all be blocked: it is closed and the
        # next one started, at most once per target.
        for _ in range(len(self.targets) + 1):
            i = self.current
            if i is not None and (self.targets[i].status == FAILED or not self.queue):
                self._close_current()
            if self.current is None:
                action = self._start_target(position, estimates)
                if self.current is None:
                    return action  # no target left
            else:
                action = self._next_view(position, estimates)
            if action is not None:
                return action
            self._close_current()
        return None

    def _close_current(self) -> None:
        i = self.current
        if i is not None and self.targets[i].status == OPEN:
            self.targets[i].status = CLOSED
        self.current = None

    def _own_state(self) -> dict:
        """Return the current target, its remaining ring views and the views taken."""
        return {'current': self.current, 'queue': list(self.queue), 'taken': self.taken}

    def _restore_own(self, reader: StateReader) -> Callable[[], None]:
        m = len(self.targets)
        current = reader.integer('current', 0, m - 1, optional=True)
        # a failed target's leftover views stay queued until the next target is chosen
        n_views = max(g.n_views for g in self.grids) if current is None else \
            self.grids[current].n_views
        queue = [StateReader.check_int(v, reader.path(f'queue[{k}]'), 0, n_views - 1)
                 for k, v in enumerate(reader.items('queue', max_length=self.n_views))]
        taken = reader.integer('taken', 0)

        def apply() -> None:
            self.current, self.queue, self.taken = current, queue, taken
        return apply


class RandomPlanner(NearestFirstPlanner):
    """Targets in random order, `views_per_target` uniformly random views each."""

    name = 'random'

    def __init__(self, mission: Mission, views_per_target: int = 6, seed: int = 0,
                 max_misses: Optional[int] = None):
        super().__init__(mission, views_per_target, max_misses)
        self.rng = np.random.default_rng(seed)

    def _start_target(self, position, estimates) -> Optional[Action]:
        candidates = self.open_targets()
        if not candidates:
            self.done_reason = 'every target visited'
            return None
        i = int(self.rng.choice(candidates))
        self.current = i
        if self.world is None and not self.unreachable[i]:
            self.queue = [int(v) for v in self.rng.integers(0, self.grids[i].n_views,
                                                            self.n_views)]
        else:  # uniformly among the allowed views
            ok = np.flatnonzero(self.allowed(i, estimates[i][0]))
            self.queue = [int(v) for v in ok[self.rng.integers(0, len(ok), self.n_views)]] \
                if ok.size else []
        return self._next_view(position, estimates)

    def _own_state(self) -> dict:
        """Return the nearest-first fields and the state of the planner's Generator."""
        return {**super()._own_state(), 'rng': rng_state(self.rng)}

    def _restore_own(self, reader: StateReader) -> Callable[[], None]:
        apply_rng = restore_rng(reader, 'rng', self.rng)
        apply_rest = super()._restore_own(reader)

        def apply() -> None:
            apply_rng()
            apply_rest()
        return apply
