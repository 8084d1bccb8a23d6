"""
The interface every planner implements, and the per-target bookkeeping they share.

A planner is asked for the next action (where to go, which target to observe) given the
robot position, the live estimates and the sample beliefs of the targets not yet tight, and
is told whether that observation produced a measurement. It never touches ROS: the planner
node converts messages and publishes.
"""

import dataclasses
from dataclasses import dataclass
import math
from typing import Callable, List, Optional, Sequence, Tuple

from activeloc_ros.persistence import StateReader, to_json
import numpy as np

Estimate = Tuple[np.ndarray, np.ndarray]  # (x (2,), P (2, 2))

OPEN, CLOSED, FAILED = 'open', 'closed', 'failed'
UNREACHABLE_RADIUS_M = 1.0
"""A view this close to one whose goal was not reached is not asked again (m)."""


@dataclass
class Action:
    """
    Drive to `position` (2,) facing `heading`, then observe target `target`.

    search: the view comes from the search phase (the target's belief is still wide).
    """

    target: int
    position: np.ndarray
    heading: float
    view: int = -1
    radius: float = math.nan
    note: str = ''
    search: bool = False


@dataclass
class TargetLog:
    """Per-target counters kept by every planner; `reason` says why a target failed."""

    status: str = OPEN
    measurements: int = 0
    misses: int = 0
    consecutive_misses: int = 0
    reason: str = ''
    tight: bool = False
    """The target's belief was tight (a filter) at the last decision."""


Belief = Optional[Tuple[np.ndarray, np.ndarray]]  # (samples (N, 2), weights (N,)) or None


class Planner:
    """
    Interface of every planner (the DP planner and the baselines).

    Call `next_action(robot_position, estimates, beliefs)`; execute the action; call
    `report(measured)`; repeat until `next_action` returns None (mission complete).

    The search phase is the same for every planner: while a target's belief is a sample set
    (``beliefs[i]`` not None) and its last picture missed, the next view is the search
    planner's (``search``: detection mass against travel), and a target whose belief is
    searched out fails. Otherwise `_decide` acts on the estimates (the belief's moments).

    Obstacles (``world``, an :class:`~activeloc_ros.world.world.World` or None for free
    space) are the same for every planner too: a planner takes only the views
    :meth:`allowed_views` allows (standable, in sight of the estimate, not found unreachable
    for that target) and prices travel with :meth:`travel` (grid path lengths). When a goal
    is not reached (the robot gave up, or no path), call :meth:`report_unreachable` instead
    of `report`: that view is never asked again for that target.
    """

    name = 'planner'

    def __init__(self, n_targets: int, max_misses: int = 60):
        if max_misses < 1:
            raise ValueError(f'max_misses must be >= 1, got {max_misses}')
        self.max_misses = int(max_misses)
        self.targets: List[TargetLog] = [TargetLog() for _ in range(n_targets)]
        self.last: Optional[Action] = None
        self.last_measured = False
        self.done = False
        self.done_reason = ''
        self.search = None  # a planners.search.SearchPlanner, set by whoever runs the mission
        self.world = None  # a world.world.World, set by whoever runs the mission; None: free
        self.beliefs: List[Belief] = [None] * n_targets
        # Per target, the views (world positions) a goal did not reach.
        self.unreachable: List[List[np.ndarray]] = [[] for _ in range(n_targets)]

    def next_action(self, robot_position, estimates: Sequence[Estimate],
                    beliefs: Optional[Sequence[Belief]] = None) -> Optional[Action]:
        """
        Return the next action, or None when the mission is complete.

        :param estimates: per target (x (2,), P (2, 2)).
        :param beliefs: per target the sample belief (samples (N, 2), weights (N,)) while it
            is not tight, or None once a filter holds it; None: no target is searched.
        """
        if self.done:
            return None
        position = np.asarray(robot_position, dtype=float)
        self.beliefs = list(beliefs) if beliefs is not None else [None] * len(self.targets)
        self._reopen_lost_targets()
        action = self._search_step(position, estimates)
        if action is None:
            action = self._decide(position, estimates)
        if action is None:
            self.done = True
            self.done_reason = self.done_reason or 'policy stops'
        self.last = action
        return action

    def _reopen_lost_targets(self) -> None:
        """
        Open again every closed target whose tight belief has become a search since.

        The front end updates every target in view, so a belief can re-open after the
        planner has left it (rule 6, two estimates on one object; rule 7, misses that
        refute the filter): closed, it would never be looked at again and its object never
        found (seen on a close layout at one false detection per picture: a target left
        with a 10 m belief at the mission's end). A target closed while still searching is
        not opened again by this (the policy left it wide on purpose).
        """
        for i, log in enumerate(self.targets):
            tight = not self.searching(i)
            if log.status == CLOSED and log.tight and not tight:
                log.status = OPEN
                log.consecutive_misses = 0
                self._reopen(i)
            log.tight = tight

    def _reopen(self, target: int) -> None:
        """Put a target closed before back among the open ones (a subclass's own records)."""

    def searching(self, target: int) -> bool:
        """Return True while target's belief is a sample set (not yet tight)."""
        return self.beliefs[target] is not None

    def _search_step(self, position, estimates) -> Optional[Action]:
        """Return the search view after a miss of a target still searched, or None."""
        last = self.last
        if last is None or self.last_measured or self.search is None:
            return None
        i = last.target
        if self.targets[i].status != OPEN or not self.searching(i):
            return None
        samples, weights = self.beliefs[i]
        view = self.search.decide(i, samples, weights, position, self.unreachable[i],
                                  UNREACHABLE_RADIUS_M)
        if view is None:
            self.fail(i, 'searched out: no view within reach would detect it')
            return None
        return Action(target=i, position=view.position, heading=view.heading,
                      note=f'search (detection mass {view.mass:.2f})', search=True)

    # --- obstacles ------------------------------------------------------------------------
    def allowed_views(self, target: int, centre, positions) -> np.ndarray:
        """
        Return which of target's views (V, 2) around `centre` (2,) may be taken: (V,) bool.

        Free space: every view. With a world: standable and seeing `centre`; and never a
        view within UNREACHABLE_RADIUS_M of one whose goal was not reached for this target.
        """
        p = np.asarray(positions, dtype=float)
        ok = np.ones(len(p), dtype=bool) if self.world is None else \
            self.world.allowed(centre, p)
        for bad in self.unreachable[target]:
            ok &= np.sum((p - bad) ** 2, axis=1) > UNREACHABLE_RADIUS_M ** 2
        return ok

    def travel(self, position, goals, limit=None) -> np.ndarray:
        """
        Return the travel lengths (...,) from position (2,) to goals (..., 2), in m.

        :param limit: with a world, search only this far: a goal farther away may
            be inf.
        """
        goals = np.asarray(goals, dtype=float)
        if self.world is None:
            return np.linalg.norm(goals - np.asarray(position, dtype=float), axis=-1)
        return self.world.travel(position, goals, limit)

    def prepare(self, goal) -> None:
        """
        Get ready for the decision at `goal` (2,), the last action's: call it while driving.

        Among obstacles it grows the path tree from the goal (World.prepare), so that the
        decision taken there, whatever its phase, reads its path lengths from the cache. The
        direct loop and the planner node call it once the goal is out; the decisions are the
        same without it, only slower. Free space: nothing to do.
        """
        if self.world is not None:
            self.world.prepare(np.asarray(goal, dtype=float))

    def report_unreachable(self) -> None:
        """Record that the last action's goal was not reached; no picture was taken."""
        if self.last is None:
            raise RuntimeError('report_unreachable() called before any action')
        self.unreachable[self.last.target].append(
            np.array(self.last.position, dtype=float))
        # Not a miss: nothing was observed. The next decision starts from the same state.
        self.last_measured = False

    def fail(self, target: int, reason: str) -> None:
        """Give target up, saying why."""
        log = self.targets[target]
        if log.status == OPEN:
            log.status = FAILED
            log.reason = reason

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
            return
        log.misses += 1
        log.consecutive_misses += 1
        if log.consecutive_misses >= self.max_misses:
            self.fail(self.last.target, f'{self.max_misses} misses in a row')

    def planned_path(self, estimates: Sequence[Estimate]) -> List[np.ndarray]:
        """Return the positions the planner expects to visit next (for display)."""
        return [] if self.last is None else [self.last.position]

    def grid_positions(self, target: int, centre) -> np.ndarray:
        """
        Return the world positions (V, 2) of target's views around `centre` (for display).

        A planner without a view grid (one from another package, say) shows none: (0, 2).
        """
        return np.zeros((0, 2))

    # --- crash-safe state (activeloc_ros.persistence) -------------------------------------
    def state(self) -> dict:
        """
        Return the planner's mission progress as a JSON tree (restore() continues it).

        ``{"type": name, "n_targets", "max_misses", "targets": [TargetLog fields], "last":
        Action fields | null, "last_measured", "done", "done_reason", "unreachable":
        [{"views": [[x, y], ...]} per target], "own": {...}}``;
        `own` holds what a subclass keeps (:meth:`_own_state`). The search planner keeps
        nothing between decisions, and the beliefs are the kf's.
        """
        last = self.last
        return to_json({
            'type': self.name, 'n_targets': len(self.targets), 'max_misses': self.max_misses,
            'targets': [dataclasses.asdict(t) for t in self.targets],
            'last': None if last is None else {
                'target': last.target, 'position': np.asarray(last.position).tolist(),
                'heading': last.heading, 'view': last.view,
                'radius': None if math.isnan(last.radius) else last.radius,
                'note': last.note, 'search': last.search},
            'last_measured': self.last_measured, 'done': self.done,
            'done_reason': self.done_reason,
            'unreachable': [{'views': [p.tolist() for p in views]}
                            for views in self.unreachable],
            'own': self._own_state(),
        }, 'planner')

    def restore(self, state, where: str = 'planner') -> None:
        """
        Continue the mission from `state` (of :meth:`state`): the same remaining actions.

        Validated whole before anything changes: raises StateError (a ValueError) naming
        the field for a malformed state, or one of another planner or mission size.
        """
        r = StateReader(state, where)
        m = len(self.targets)
        r.same('type', self.name, f'this planner ({self.name!r})')
        r.same('n_targets', m, 'this mission')
        r.same('max_misses', self.max_misses, 'this planner')
        targets = []
        for t in r.readers('targets', m):
            misses = t.integer('misses', 0)
            targets.append(TargetLog(
                status=t.text('status', (OPEN, CLOSED, FAILED)),
                measurements=t.integer('measurements', 0), misses=misses,
                consecutive_misses=t.integer('consecutive_misses', 0, misses),
                reason=t.text('reason'), tight=t.flag('tight')))
        last = None
        if not r.is_null('last'):
            a = r.sub('last')
            radius = a.number('radius', optional=True)
            last = Action(target=a.integer('target', 0, m - 1),
                          position=a.numbers('position', (2,)),
                          heading=a.number('heading'), view=a.integer('view', -1),
                          radius=math.nan if radius is None else radius, note=a.text('note'),
                          search=a.flag('search'))
        last_measured, done, done_reason = r.flag('last_measured'), r.flag('done'), \
            r.text('done_reason')
        unreachable = [list(u.numbers('views', (len(u.items('views')), 2)))
                       for u in r.readers('unreachable', m)]
        apply_own = self._restore_own(r.sub('own'))
        self.targets, self.last, self.last_measured = targets, last, last_measured
        self.done, self.done_reason = done, done_reason
        self.unreachable = unreachable
        apply_own()

    def _own_state(self) -> dict:
        """Return what this planner keeps beyond the base's fields (JSON-able)."""
        return {}

    def _restore_own(self, reader: StateReader) -> Callable[[], None]:
        """Validate `reader`'s fields (of _own_state); return the function that sets them."""
        return lambda: None


def facing(position, target) -> float:
    """Return the heading (rad) from position towards target."""
    d = np.asarray(target, dtype=float) - np.asarray(position, dtype=float)
    return math.atan2(d[1], d[0])
