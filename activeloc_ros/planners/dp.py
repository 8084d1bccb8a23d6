"""
The DP planner: closed-loop execution of a precomputed local + global policy.

It re-centres the current target's grid on the live estimate, maps the robot to its nearest
view and the live covariance through Pi, and takes the local policy's action from that real
state; the global policy, read at the step of the current trajectory whose predicted
covariance best matches the live one, decides when to switch (README, "Online execution").
While the current target's belief is a sample set the step waits; after a miss of such a
target the search phase of :class:`~activeloc_ros.planners.base.Planner` takes over.

An approximate policy (``global_mode`` approx, :mod:`activeloc_ros.solver.window_dp`) holds
the global DP of one window of targets (and the tail standing for the rest): the global
state indexes the window's bitmask, and on every switch the window of the target switched
to is solved again (:meth:`DPPlanner.resolve_seconds` records how long each took). An exact
policy's window is every target and is never solved again.
"""

from dataclasses import dataclass
import time
from typing import Callable, List, Optional, Sequence, Tuple

from activeloc_ros.persistence import StateError, StateReader
from activeloc_ros.planners.base import (
    Action, CLOSED, Estimate, facing, FAILED, OPEN, Planner,
)
from activeloc_ros.solver.covspace import CovarianceSet
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.window_dp import (
    choose_window, solve_window, tables_from_arrays, window_mask,
)
from activeloc_ros.world.world import LAZY_MARGIN_M, LAZY_REACH
import numpy as np

STUCK_LIMIT = 10  # measurements at one global step before the DP planner moves k on


def nearest_covariance(candidates, P) -> int:
    """
    Return the index of the candidate (K, 2, 2) nearest P (2, 2).

    Nearest in the affine-invariant metric, first index on ties; zero candidates are never
    nearest.
    """
    M = np.linalg.solve(np.asarray(P, dtype=float)[None], candidates)  # P^-1 P_k
    t = M[:, 0, 0] + M[:, 1, 1]
    d = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    root = np.sqrt(np.maximum(t * t - 4.0 * d, 0.0))
    with np.errstate(divide='ignore', invalid='ignore'):
        mu = np.stack([0.5 * (t + root), 0.5 * (t - root)], -1)  # eigenvalues of P^-1 P_k
        dist = np.sum(np.log(mu) ** 2, axis=-1)  # d^2 = sum ln^2 mu
    dist = np.where(np.isfinite(dist) & (d > 0.0), dist, np.inf)
    return int(np.argmin(dist))


@dataclass
class _Local:
    """Read-only per-local-problem tables derived from the policy arrays."""

    views: np.ndarray
    radii: np.ndarray
    covariances: np.ndarray
    policy: np.ndarray
    covset: CovarianceSet
    value: np.ndarray  # (V, C)
    next_cov: np.ndarray  # (C, V)

    def action_values(self, c: int, rho: float, gamma: float) -> np.ndarray:
        """
        Return G(c, a) (V,): an action's value before its travel cost (local_dp, eq. 2-4).

        Q(p, c, a) = G(c, a) - rho D(p, a), G(c, a) = R_cov(c, a) + gamma V(a, next(c, a)).
        """
        nxt = self.next_cov[c]
        tr = self.covset.traces
        reward = (1.0 - rho) * np.sqrt(np.maximum(0.0, tr[c] - tr[nxt]))  # eq. 3
        return reward + gamma * self.value[np.arange(len(nxt)), nxt]


class DPPlanner(Planner):
    """Closed-loop execution of a precomputed local + global policy."""

    name = 'dp'

    def __init__(self, policy: Policy, max_misses: Optional[int] = None):
        mission = policy.mission
        super().__init__(mission.n_targets, max_misses or mission.planner.max_misses)
        self.rho = mission.planner.rho
        self.gamma_global = mission.planner.gamma_global
        a = policy.arrays
        self.locals: List[_Local] = []
        for g in range(a['views'].shape[0]):
            views = a['views'][g]
            self.locals.append(_Local(
                views=views, radii=np.linalg.norm(views, axis=1),
                covariances=a['covariances'][g], policy=a['local_policy'][g],
                covset=CovarianceSet(mission.cov_space, float(a['local_beta'][g])),
                value=a['local_value'][g], next_cov=a['local_next_cov'][g]))
        self.gamma_local = mission.planner.gamma_local
        self.target_local = a['target_local']
        self.entry_views = a['entry_views']
        self.traj_view = a['trajectory_view']
        self.traj_cov = a['trajectory_cov']
        self.global_value = a['global_value']
        self.global_policy = a['global_policy']
        m = mission.n_targets
        self.v = (1 << m) - 1
        # The global DP's window: every target (exact), or the one solved last (approx).
        self.approx = str(a.get('global_mode', 'exact')) == 'approx'
        self.window_size = int(a.get('window_size', m))
        self.window = [int(t) for t in a.get('window_targets', range(m))]
        self.tail = int(a.get('tail_target', -1))
        self._index = {t: b for b, t in enumerate(self.window)}
        self.tables = tables_from_arrays(a, self.rho, self.gamma_global) if self.approx \
            else None
        self.resolve_seconds: List[float] = []  # each window solved online, in seconds
        # solve_window(tables, targets, tail, outside), or one of the same call elsewhere
        # (window_dp.ProcessWindowSolver: the planner node's, out of its GIL)
        self.window_solver = solve_window
        self.current: Optional[Tuple[int, int]] = None  # (target i, entry j)
        self.step = 0
        self.horizon = policy.horizon
        self.stuck = 0

    # --- helpers -----------------------------------------------------------------
    def _entry_choice(self, target: int, centre, position) -> Tuple[int, float]:
        loc = self.locals[self.target_local[target]]
        pts = np.asarray(centre) + loc.views[self.entry_views]
        if self.world is None and not self.unreachable[target]:
            d = np.linalg.norm(pts - position, axis=1)
            j = int(np.argmin(d))  # eq. 15, first index on ties
            return j, float(d[j])
        # Among obstacles: the nearest allowed entry by path length. When no entry is
        # allowed, the entry nearest in a straight line names the global state, and the
        # travel is to the nearest allowed view of the grid (the local action goes there).
        ok = self.allowed_views(target, centre, pts)
        if ok.any():
            # L >= the straight line: a search grown a little beyond the farthest allowed
            # entry finds the nearest one exactly when that one lies within the limit.
            straight = np.linalg.norm(pts[ok] - position, axis=1)
            limit = LAZY_REACH * float(np.max(straight)) + LAZY_MARGIN_M
            d = np.where(ok, self.travel(position, pts, limit), np.inf)
            if not np.min(d) <= limit:
                d = np.where(ok, self.travel(position, pts), np.inf)
            if np.isfinite(d).any():
                j = int(np.argmin(d))
                return j, float(d[j])
        j = int(np.argmin(np.linalg.norm(pts - position, axis=1)))
        views = np.asarray(centre) + loc.views
        ok = self.allowed_views(target, centre, views)
        d = np.where(ok, self.travel(position, views), np.inf)
        return j, float(np.min(d))

    def _best_switch(self, v_after: int, position, estimates, exclude: int):
        """
        Best target to go to next: argmax_i' -rho d + gamma V(v', i', j*, 0).

        Among obstacles the targets are read in the order of an upper bound, -rho times the
        straight line to the nearest entry plus gamma max_j V(v', i', j, 0), until none left
        can beat the best one read (d is at least the straight line): the far targets'
        path lengths are seldom needed. An approximate policy reads its window's targets
        and its tail (whose target is the one gone to).
        """
        vw = self._mask(v_after)
        others = [(i2, self._slot(i2)) for i2 in self._candidates() if i2 != exclude]
        order, bound = others, None
        if self.world is not None:
            bound = {}
            for i2, b in others:
                loc = self.locals[self.target_local[i2]]
                pts = np.asarray(estimates[i2][0]) + loc.views[self.entry_views]
                near = float(np.min(np.linalg.norm(pts - position, axis=1)))
                bound[i2] = -self.rho * near + self.gamma_global * float(
                    np.max(self.global_value[vw, b, :, 0]))
            order = sorted(others, key=lambda c: -bound[c[0]])
        best = (-np.inf, None, None)
        for i2, b in order:
            if bound is not None and bound[i2] <= best[0]:
                break
            j2, d = self._entry_choice(i2, estimates[i2][0], position)
            if not np.isfinite(d):
                continue  # no allowed view of i2 can be reached from here
            q = -self.rho * d + self.gamma_global * self.global_value[vw, b, j2, 0]
            if q > best[0] or (q == best[0] and best[1] is not None and i2 < best[1]):
                best = (q, i2, j2)
        return best

    # --- the global DP's window ------------------------------------------------------
    def _candidates(self) -> List[int]:
        """Return the targets a switch may go to: the window's (and the tail's target)."""
        if not self.approx:
            return list(range(len(self.targets)))
        return self.window + ([self.tail] if self.tail >= 0 else [])

    def _slot(self, target: int) -> int:
        """Return target's index in the global DP (the tail's is the window's size)."""
        if not self.approx:
            return target
        return self._index[target] if target in self._index else len(self.window)

    def _mask(self, v: int) -> int:
        """Return the global DP's visitation vector of the open targets v."""
        return window_mask(v, self.window, self.tail >= 0) if self.approx else v

    def _reopen(self, target: int) -> None:
        self.v |= 1 << target

    def _open(self) -> List[int]:
        return [t for t in range(len(self.targets)) if (self.v >> t) & 1]

    def _resolve(self, target: int, entry: int) -> None:
        """
        Solve the window of `target` entered at `entry` (approx), unless it is the same.

        The window: target and the open targets nearest to that entry (prior-centred, as
        the policy's tables), and the tail for the open ones outside it.
        """
        tables = self.tables
        tables.world = self.world
        window, tail = choose_window(tables, self._open(), tables.entry_positions[target, entry],
                                     self.window_size, current=target)
        if set(window) <= set(self.window) and tail == self.tail:
            return  # its DP already holds every state of these targets, with the same tail
        self._set_window(window, tail)

    def _set_window(self, window: List[int], tail: int) -> None:
        """Solve the global DP of `window` with `tail` and read it from now on."""
        outside = sorted(set(self._open()) - set(window))
        tic = time.perf_counter()
        sol = self.window_solver(self.tables, window, tail, outside)
        self.resolve_seconds.append(time.perf_counter() - tic)
        self.window, self.tail = [int(t) for t in sol.targets], int(tail)
        self._index = {t: b for b, t in enumerate(self.window)}
        self.global_value, self.global_policy = sol.value, sol.policy

    def matched_step(self, target: int, entry: int, cov) -> int:
        """
        Return the step k whose predicted covariance is nearest the live one.

        Nearest in the affine-invariant metric of covariances, d(P, P_k)^2 = sum ln^2 mu
        over the eigenvalues mu of P^-1 P_k: it compares shapes and scales relatively, as
        the log-spaced set C does, where a Frobenius distance lets a 0.3 m^2 covariance
        match a 0.005 m^2 one before a 0.9 m^2 one. The zero member (localization
        complete) is nearest exactly when Pi maps the live covariance to it.
        """
        loc = self.locals[self.target_local[target]]
        members = self.traj_cov[target, entry]
        if int(loc.covset.project(np.asarray(cov, dtype=float))) == 0 and np.any(members == 0):
            return int(np.argmax(members == 0))
        return nearest_covariance(loc.covariances[members], cov)

    def _local_action(self, target: int, view: int, estimates,
                      position=None) -> Optional[Action]:
        """
        Return the local policy's action at (view, Pi(P)); None if no view is allowed.

        In free space with no view found unreachable, the policy table's action. Otherwise
        the best allowed action by its Q-value, travel priced by the path length from the
        robot: argmax over allowed a of G(c, a) - rho L(position, a).
        """
        loc = self.locals[self.target_local[target]]
        x, cov = estimates[target]
        c = int(loc.covset.project(np.asarray(cov, dtype=float)))
        if self.world is None and not self.unreachable[target]:
            a = int(loc.policy[view, c])
            note = 'policy'
        else:
            a = self._allowed_action(target, loc, c, np.asarray(x, dtype=float), position)
            if a is None:
                return None
            note = 'policy (allowed views)'
        goal = np.asarray(x) + loc.views[a]
        return Action(target=target, position=goal, heading=facing(goal, x), view=a,
                      radius=float(loc.radii[a]), note=note)

    def _allowed_action(self, target: int, loc: _Local, c: int, x, position) -> Optional[int]:
        goals = x + loc.views
        ok = self.allowed_views(target, x, goals)
        if not ok.any():
            return None
        g = np.where(ok, loc.action_values(c, self.rho, self.gamma_local), -np.inf)
        if self.world is None:  # free space, some views found unreachable
            q = g - self.rho * np.linalg.norm(goals - position, axis=1)
            return int(np.argmax(q))
        best, _ = self.world.best_by_travel(position, goals, g, self.rho)  # Q = G - rho L
        return best

    def grid_positions(self, target: int, centre) -> np.ndarray:
        """Return the world positions (V, 2) of target's views around `centre`."""
        return np.asarray(centre) + self.locals[self.target_local[target]].views

    def nearest_view(self, target: int, centre, position) -> int:
        """Return the view of target's grid (centred on `centre`) nearest to `position`."""
        loc = self.locals[self.target_local[target]]
        d = np.sum((np.asarray(centre) + loc.views - position) ** 2, axis=1)
        return int(np.argmin(d))

    def _switch_to(self, target: int, position, estimates,
                   clear: Optional[int]) -> Optional[Action]:
        if clear is not None:
            self.v &= ~(1 << clear)
            if self.targets[clear].status == OPEN:
                self.targets[clear].status = CLOSED
        j, _ = self._entry_choice(target, estimates[target][0], position)
        self.current = (target, j)
        self.step = 0
        self.stuck = 0
        if self.approx:
            self._resolve(target, j)  # the robot is stopped: it switches now
        # From the entry state, go straight to the local policy's first view: the entry
        # is only a waypoint, and skipping it never lengthens the path.
        return self._local_action(target, int(self.entry_views[j]), estimates, position)

    # --- decision ----------------------------------------------------------------
    def _decide(self, position, estimates) -> Optional[Action]:
        # Among obstacles a chosen target may have no allowed, reachable view: it fails
        # and the decision is taken again (at most once per target).
        for _ in range(len(self.targets) + 1):
            action = self._decide_once(position, estimates)
            if action is not self._BLOCKED:
                return action
        raise RuntimeError('DP planner: no decision after failing every target '
                           '(internal error)')

    _BLOCKED = object()

    def _decide_once(self, position, estimates):
        action = self._decide_unchecked(position, estimates)
        if action is None and self.current is not None and not self.done_reason:
            i = self.current[0]
            if self.targets[i].status == OPEN:
                self.fail(i, 'no allowed view: every view is blocked, out of sight of the '
                             'estimate or unreachable')
                return self._BLOCKED
        return action

    def _decide_unchecked(self, position, estimates) -> Optional[Action]:
        if self.current is None:
            q, i2, _ = self._best_switch(self.v, position, estimates, exclude=-1)
            if i2 is None or q <= 0.0:
                self.done_reason = 'nothing is worth a measurement from the start'
                return None
            return self._switch_to(i2, position, estimates, clear=None)
        i, j = self.current
        if self.targets[i].status == FAILED:
            v_after = self.v & ~(1 << i)
            q, i2, _ = self._best_switch(v_after, position, estimates, exclude=i)
            if i2 is None or q <= 0.0:
                self.v = v_after
                self.done_reason = f'target {i} failed and nothing else is worth a visit'
                return None
            return self._switch_to(i2, position, estimates, clear=i)
        if self.searching(i):
            # Pictures of a sample belief are not the fused pictures the trajectory
            # predicts: the step waits until the belief is tight.
            self.stuck = 0
        else:
            self._match_step(i, j, estimates[i][1])
        slot = self._slot(i)
        u = int(self.global_policy[self._mask(self.v), slot, j, self.step])
        if u == 0:
            if self.approx and set(self._open()) - set(self.window):
                return self._stop_window(i, position, estimates)
            self.done_reason = 'global policy: null action (mission complete)'
            return None
        if u == slot + 1:
            view = self.nearest_view(i, estimates[i][0], position)
            return self._local_action(i, view, estimates, position)
        target = u - 1 if not self.approx else \
            (self.window[u - 1] if u - 1 < len(self.window) else self.tail)
        return self._switch_to(target, position, estimates, clear=i)

    def _stop_window(self, i: int, position, estimates) -> Optional[Action]:
        """
        Approx: the window's DP stops at target i while targets outside it are open.

        Target i is closed (going on there is worth nothing), the window of the open
        targets nearest to the robot is solved, and the start rule picks the next target
        (the mission ends if that is worth nothing).
        """
        self.v &= ~(1 << i)
        if self.targets[i].status == OPEN:
            self.targets[i].status = CLOSED
        tables = self.tables
        tables.world = self.world
        window, tail = choose_window(tables, self._open(), position, self.window_size)
        self._set_window(window, tail)
        q, i2, _ = self._best_switch(self.v, position, estimates, exclude=i)
        if i2 is None or q <= 0.0:
            self.done_reason = 'global policy: null action (mission complete)'
            return None
        return self._switch_to(i2, position, estimates, clear=None)

    def _match_step(self, i: int, j: int, cov) -> None:
        # The step whose predicted covariance matches the live one, never backwards. The
        # live covariance can sit between two predicted cells with the policy saying
        # continue there (seen once in 30 hex10 pixel-noise runs: ~1000 pictures of one
        # target), so after STUCK_LIMIT measurements at one step k moves on by one.
        k = max(self.matched_step(i, j, cov), self.step)
        measured = self.last is not None and self.last.target == i and self.last_measured
        if measured and k == self.step:
            self.stuck += 1
            if self.stuck >= STUCK_LIMIT:
                k, self.stuck = min(k + 1, self.horizon), 0
        elif k != self.step:
            self.stuck = 0
        self.step = k

    def planned_path(self, estimates: Sequence[Estimate]) -> List[np.ndarray]:
        """Predicted remaining views of the current target, on its live centre."""
        if self.current is None:
            return []
        i, j = self.current
        loc = self.locals[self.target_local[i]]
        views = self.traj_view[i, j, self.step:]
        keep = np.r_[True, views[1:] != views[:-1]]
        centre = np.asarray(estimates[i][0])
        return [centre + loc.views[v] for v in views[keep]]

    # --- crash-safe state -----------------------------------------------------------
    def _own_state(self) -> dict:
        """
        Return v (the open targets' bits), the current (target, entry), step and stuck.

        Approx: also the window's targets and the tail's target (its DP is solved again on
        restore: the same window, tail and open targets give the same solution).
        """
        own = {'v': self.v, 'current': None if self.current is None else list(self.current),
               'step': self.step, 'stuck': self.stuck}
        if self.approx:
            own.update(window=list(self.window), tail=self.tail)
        return own

    def _restore_own(self, reader: StateReader) -> Callable[[], None]:
        m = len(self.targets)
        v = reader.integer('v', 0, (1 << m) - 1)
        current = None
        if not reader.is_null('current'):
            pair = reader.items('current', 2)
            current = (StateReader.check_int(pair[0], reader.path('current[0]'), 0, m - 1),
                       StateReader.check_int(pair[1], reader.path('current[1]'), 0,
                                             len(self.entry_views) - 1))
        step = reader.integer('step', 0, self.horizon)
        stuck = reader.integer('stuck', 0, STUCK_LIMIT - 1)
        window = None
        if self.approx:
            items = reader.items('window', max_length=self.window_size)
            window = [StateReader.check_int(t, reader.path(f'window[{n}]'), 0, m - 1)
                      for n, t in enumerate(items)]
            if not window or window != sorted(set(window)):
                raise StateError(f'{reader.path("window")}: must be 1..{self.window_size} '
                                 'distinct targets in increasing order')
            tail = reader.integer('tail', -1, m - 1)
            if tail in window:
                raise StateError(f'{reader.path("tail")}: {tail} must be -1 or a target '
                                 'outside the window')

        def apply() -> None:
            self.v, self.current, self.step, self.stuck = v, current, step, stuck
            if window is not None and (window != self.window or tail != self.tail):
                self._set_window(window, tail)
        return apply
