"""
ARVI: anytime reduced value iteration, the closest online peer of the DP planner.

Reduced value iteration (Atanasov, Le Ny, Daniilidis, Pappas, ICRA 2014) searches forward
over the sequences of actions of a robot whose targets' covariances evolve by the Kalman
filter's Riccati map, and at each depth prunes the nodes that another node makes
redundant; ARVI (Schlotfeldt et al., RA-L 2018) makes it anytime. Here, as in the other
planners of this package:

* an action is (a view of any open target, observe): the DP's full set of views, each
  target's view grid (the mission's) centred on its live estimate and facing it, only the
  views :meth:`~activeloc_ros.planners.base.Planner.allowed_views` allows;
* a node is (robot position, every open target's predicted covariance, travel so far g).
  Each observation is predicted with the exact KF covariance update of that view's stereo
  measurement covariance Q (the baselines' ``view_cov``), P+ = (P^-1 + Q^-1)^-1, weighted
  by the probability that the picture measures the target: w, the fraction of the live
  estimate's 2-sigma ellipse in view from there (the baselines' ``visibility``, greedy's
  weight), as the expected covariance over the two outcomes,
  P' = w P+ + (1 - w) P. A view with w = 0 is not an action. w is read once per decision
  from the live estimate and held over the horizon (so the prediction is monotone in the
  Loewner order, which makes the pruning below exact at epsilon = delta = 0); the planner
  replans after every observation and reads it again;
* a node's cost is the objective H of the plan that stops there:
  J = (1 - rho) sum_i c(P_i) + rho g, with c(P) = sqrt(tr P) where tr P is rounded to the
  nearest trace of the DP's discrete covariance set C (first on ties) and c(P) = 0 once
  the target's localization is complete (the largest eigenvalue nearer 0 than C's
  smallest, the DP's zero state). On C, as the DP's reward and greedy's gain are, another
  picture from the same place stops paying once it no longer changes cell; with raw traces
  every picture pays and the search never stops. c is monotone in the Loewner order
  (tr and the largest eigenvalue are). Beyond the first step travel is the straight line
  between views (among obstacles a lower bound); the first step, the one executed, is
  priced by :meth:`~activeloc_ros.planners.base.Planner.travel` (path lengths);
* pruning, at each depth, in order of J (first index on ties): node a is dropped when a
  node b already kept stands within delta of it, drove g_b <= (1 + epsilon) g_a, and
  holds at least a's information on every open target up to a factor 1 + epsilon, in the
  information (Loewner) ordering: P_b <= (1 + epsilon) P_a. With epsilon = delta = 0 b
  reaches a's position with no more travel and a smaller covariance, so every
  continuation of a is matched by b's at no higher cost: the optimum is kept. With
  epsilon = inf (the default, as in ttenv's InfoPlanner) only positions count: the best
  node of each view, then greedy suppression within delta (so at most one node a view
  and depth). Each pruning of a node within delta costs at most rho delta. The children
  of a depth are scored in vectorised blocks of parents, every target's outcomes once per
  distinct covariance (a table per target, shared by the nodes).
* anytime: iterations from coarse to fine, each a full search of the horizon, keep the
  best node found in any of them (lowest J at any depth: stopping earlier is a plan too):
  first delta = epsilon = inf (one node a depth: a greedy rollout on J), then delta x 16,
  x 8, x 4, x 2, delta (at epsilon), then delta / 2, / 4 and 0; an iteration whose delta
  separates no more pairs of views than the one before is the same search and is
  skipped. The search stops at the wall-clock budget (``budget_s``) or at an expansion
  budget (``expansions``: parents expanded, for deterministic runs and replays), checked
  before each block of parents, and when the schedule is done (a decision may take less
  than its budget); the root is always expanded. The first action of the best node is
  taken; the planner replans after every observation.
* stop: no action (mission complete) when no node beats stopping now (J below the
  root's); a target whose live covariance is complete (Pi(P) = 0) is not observed again.

Misses are the base class's: after a miss of a target whose belief is still a sample set
the search planner takes over, and a target searched out fails; failed targets are left.
"""

from dataclasses import dataclass
import math
import numbers
import time
from typing import Callable, List, Optional, Sequence, Tuple, Union

from activeloc_ros.mission.model import Mission
from activeloc_ros.persistence import StateReader
from activeloc_ros.planners.base import Action
from activeloc_ros.planners.baselines import _GridPlanner
import numpy as np
from scipy.spatial.distance import cdist

DEFAULT_HORIZON = 12
DEFAULT_DELTA_M = 3.0
DEFAULT_EPSILON = math.inf
DEFAULT_BUDGET_S = 1.0
COARSE_STEPS = 4  # delta x 2^4 .. x 2 before delta itself
FINE_STEPS = (0.5, 0.25, 0.0)  # after delta, while budget is left
CHILDREN_PER_BLOCK = 1 << 18  # children evaluated in one vectorised block


@dataclass(frozen=True)
class Plan:
    """
    The best sequence an ARVI search found.

    value: J(stop now) - J(sequence), > 0 when observing pays; steps: (target, view) in
    order; positions: the views' world positions; expansions: parents expanded;
    iterations: search iterations completed; finest: (delta, epsilon) of the last one.
    """

    value: float
    cost_now: float
    cost: float
    steps: Tuple[Tuple[int, int], ...]
    positions: Tuple[Tuple[float, float], ...]
    expansions: int
    iterations: int
    finest: Tuple[float, float]


def predict(a, b, c, qa, qb, qc, w):
    """
    Return the expected covariance after one picture, by components (xx, xy, yy).

    P+ = P (P + Q)^-1 Q = (P^-1 + Q^-1)^-1 (the KF update, symmetrised as
    :func:`~activeloc_ros.estimation.kalman.fuse_cov` computes it), then
    P' = w P+ + (1 - w) P with w the probability that the picture measures the target.
    Arrays broadcast.
    """
    s00, s01, s11 = a + qa, b + qb, c + qc  # S = P + Q
    det = s00 * s11 - s01 * s01
    a00 = (a * s11 - b * s01) / det  # A = P S^-1
    a01 = (b * s00 - a * s01) / det
    a10 = (b * s11 - c * s01) / det
    a11 = (c * s00 - b * s01) / det
    f00 = a00 * qa + a01 * qb  # P+ = A Q
    f11 = a10 * qb + a11 * qc
    f01 = 0.5 * ((a00 * qb + a01 * qc) + (a10 * qa + a11 * qb))
    v = 1.0 - w
    return w * f00 + v * a, w * f01 + v * b, w * f11 + v * c


class TraceCost:
    """
    c(P) of one target: sqrt of tr P rounded to the nearest trace of C; 0 once complete.

    Complete: the largest eigenvalue nearer 0 than C's smallest lambda (Pi(P) = 0).
    """

    def __init__(self, covset):
        traces = np.unique(np.asarray(covset.traces, dtype=float))  # sorted, with 0
        self.values = traces
        self.roots = np.sqrt(traces)
        self.mids = 0.5 * (traces[1:] + traces[:-1])
        self.done = 0.5 * float(covset.lambdas[0])

    def __call__(self, a, b, c):
        """Return c(P) for covariances given by components (xx, xy, yy), any shape."""
        mean = 0.5 * (a + c)
        lam1 = mean + np.hypot(0.5 * (a - c), b)
        # nearest trace, the lower one on an exact tie (searchsorted counts mids < tr)
        root = self.roots[np.searchsorted(self.mids, a + c, side='left')]
        return np.where(lam1 < self.done, 0.0, root)


def _check_budget(budget_s, expansions):
    if budget_s is not None:
        if isinstance(budget_s, bool) or not isinstance(budget_s, numbers.Real) or \
                not (math.isfinite(budget_s) and budget_s > 0.0):
            raise ValueError(f'budget_s must be a finite number of seconds > 0, got '
                             f'{budget_s!r}')
    if expansions is None:
        return None
    seq = [expansions] if isinstance(expansions, numbers.Integral) else expansions
    try:
        seq = list(seq)
    except TypeError:
        raise ValueError(f'expansions must be an integer >= 1 or a list of integers >= 0 '
                         f'(one per decision), got {expansions!r}') from None
    for n in seq:
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0 or \
                (isinstance(expansions, numbers.Integral) and n < 1):
            raise ValueError(f'expansions must be an integer >= 1 or a list of integers '
                             f'>= 0 (one per decision), got {expansions!r}')
    return int(expansions) if isinstance(expansions, numbers.Integral) else \
        tuple(int(n) for n in seq)


class _Tree:
    """One decision's candidate views, distances and costs (compact target index k)."""

    def __init__(self, planner, position, estimates):
        self.rho = planner.rho
        self.tid, cost, rows = [], [], []
        pos, cov_q, w, views, blocks = [], [], [], [], []
        for i in planner.open_targets():
            x, P = estimates[i]
            x, P = np.asarray(x, dtype=float), np.asarray(P, dtype=float)
            if int(planner.covsets[i].project(P)) == 0:
                continue  # localization complete: never observed again
            seen = planner.visibility(i, x, P)  # w, read at the live estimate and held
            use = np.flatnonzero(planner.allowed(i, x) & (seen > 0.0))
            if use.size == 0:
                continue
            q = planner.view_cov[i][use]
            blocks.append((len(self.tid), sum(len(v) for v in views),
                           sum(len(v) for v in views) + use.size))
            self.tid.append(i)
            cost.append(planner.trace_costs[i])
            rows.append((P[0, 0], 0.5 * (P[0, 1] + P[1, 0]), P[1, 1]))
            pos.append(x + planner.grids[i].offsets[use])
            cov_q.append(np.stack([q[:, 0, 0], 0.5 * (q[:, 0, 1] + q[:, 1, 0]), q[:, 1, 1]]))
            w.append(seen[use])
            views.append(use)
        self.m = len(self.tid)
        if not self.m:
            return
        self.cost = cost
        self.pos = np.concatenate(pos)
        self.q = np.concatenate(cov_q, axis=1)  # (3, Q)
        self.w = np.concatenate(w)
        self.view = np.concatenate(views)
        self.k = np.concatenate([np.full(e - s, k) for k, s, e in blocks])
        self.blocks = blocks
        n = len(self.pos)
        root = planner.travel(position, self.pos)
        keep = np.isfinite(root)
        if not keep.all():  # unreachable from here: not a candidate at all
            self._drop(~keep)
            root = root[keep]
            n = len(self.pos)
            if not n:
                self.m = 0
                return
        # Rows 0..n-1: straight lines between views; row n: travel from the robot.
        self.dist = np.concatenate([cdist(self.pos, self.pos), root[None]], axis=0)
        self.rho_dist = self.rho * self.dist
        self.n = n
        self.cov0 = np.array(rows, dtype=float)  # (m, 3)
        self.f0 = np.array([float(self.cost[k](*self.cov0[k])) for k in range(self.m)])
        self.j0 = (1.0 - self.rho) * float(np.sum(self.f0))
        self._pairs = {}
        self._near = None
        self.memo = [{} for _ in range(self.m)]

    def _drop(self, drop):
        keep = ~drop
        self.pos, self.q, self.w = self.pos[keep], self.q[:, keep], self.w[keep]
        self.view, self.k = self.view[keep], self.k[keep]
        blocks, start = [], 0
        for k, s, e in self.blocks:
            size = int(np.sum(keep[s:e]))
            blocks.append((k, start, start + size))
            start += size
        self.blocks = blocks

    def outcomes(self, k: int, P, f):
        """
        Return what observing target k from each of its views does to covariances P.

        P: (n, 3) distinct covariances, f: (n,) their costs. Returns P' (n, V, 3) (the
        expected covariance, :func:`predict`), c(P') (n, V) and the step in J,
        -(1 - rho) (c(P) - c(P')) (n, V): exactly 0 when the cell is unchanged, inf when
        the target is complete (nothing to gain). Small tables are remembered for the
        decision (a target not observed along a path keeps its covariance at every depth
        and in every iteration).
        """
        if len(P) <= 8:
            keys = [row.tobytes() for row in P]
            memo = self.memo[k]
            if all(key in memo for key in keys):
                got = [memo[key] for key in keys]
                return tuple(np.stack([g[j] for g in got]) for j in range(3))
        _, s, e = self.blocks[k]
        a, b, c = predict(P[:, 0, None], P[:, 1, None], P[:, 2, None],
                          self.q[0, s:e], self.q[1, s:e], self.q[2, s:e], self.w[s:e])
        table = np.stack([a, b, c], -1)
        cost = self.cost[k](a, b, c)
        step = -(1.0 - self.rho) * (f[:, None] - cost)
        step[f == 0.0] = np.inf
        if len(P) <= 8:
            for j, key in enumerate(keys):
                memo.setdefault(key, (table[j], cost[j], step[j]))
        return table, cost, step

    def pairs(self, delta, widest):
        """
        Return the views within delta of each other (owner, other, segment starts).

        Sorted by owner; read off the pairs within `widest` (>= delta), found once.
        """
        if delta not in self._pairs:
            if self._near is None:
                owner, other = np.nonzero(self.dist[:self.n] <= widest)
                off = owner != other
                owner, other = owner[off], other[off]
                self._near = (owner, other, self.dist[owner, other])
            owner, other, d = self._near
            keep = d <= delta
            owner, other = owner[keep], other[keep]
            starts = np.flatnonzero(np.r_[True, owner[1:] != owner[:-1]]) if owner.size \
                else np.zeros(0, dtype=np.int64)
            self._pairs[delta] = (owner, other, starts)
        return self._pairs[delta]


@dataclass
class _Level:
    """The nodes kept at one depth; per target k a table of distinct covariances."""

    pv: np.ndarray  # (S,) row of tree.dist: the view the node stands on (n: the robot)
    g: np.ndarray  # (S,) travel so far
    J: np.ndarray  # (S,) cost if the plan stopped here
    ids: np.ndarray  # (S, m) row of each target's table
    tables: List[np.ndarray]  # per target (n_k, 3) covariances
    costs: List[np.ndarray]  # per target (n_k,) c(P)
    par: np.ndarray  # (S,) parent node at the depth above (-1 at the root)
    col: np.ndarray  # (S,) candidate view taken to get here (-1 at the root)


class ArviPlanner(_GridPlanner):
    """
    Anytime reduced value iteration over (view of any open target, observe) sequences.

    :param budget_s: wall-clock budget of a decision (s); None: 1 s unless `expansions`
        is given, then none.
    :param horizon: search depth (pictures), >= 1.
    :param delta: pruning width (m), >= 0 (inf: one node a depth).
    :param epsilon: pruning margin in the information ordering, >= 0 (inf: positions only).
    :param expansions: expansion budget of a decision: an integer >= 1, or a list with one
        entry per decision (a replay of a run's recorded expansions, :attr:`expansion_log`).
    :param prune: False: keep every node (full enumeration, for tests).
    """

    name = 'arvi'

    def __init__(self, mission: Mission, budget_s: Optional[float] = None,
                 horizon: int = DEFAULT_HORIZON, delta: float = DEFAULT_DELTA_M,
                 epsilon: float = DEFAULT_EPSILON,
                 expansions: Union[int, Sequence[int], None] = None, prune: bool = True,
                 max_misses: Optional[int] = None):
        if isinstance(horizon, bool) or not isinstance(horizon, numbers.Integral) or \
                horizon < 1:
            raise ValueError(f'horizon must be an integer >= 1, got {horizon!r}')
        for label, value in (('delta', delta), ('epsilon', epsilon)):
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or \
                    math.isnan(value) or value < 0.0:
                raise ValueError(f'{label} must be a number >= 0, got {value!r}')
        self.expansions = _check_budget(budget_s, expansions)
        super().__init__(mission, max_misses)
        self.budget_s = float(budget_s) if budget_s is not None else \
            (DEFAULT_BUDGET_S if expansions is None else None)
        self.horizon = int(horizon)
        self.delta, self.epsilon = float(delta), float(epsilon)
        self.prune = bool(prune)
        self.trace_costs = [TraceCost(cs) for cs in self.covsets]
        # Per decision (next_action call) the parents expanded: what a replay needs.
        self.expansion_log: List[int] = []
        self.plan_positions: List[np.ndarray] = []

    # --- the schedule ---------------------------------------------------------------
    def schedule(self) -> List[Tuple[float, float]]:
        """Return the (delta, epsilon) of the search iterations, coarse to fine."""
        if not self.prune:
            return [(-1.0, -1.0)]  # no pruning at all
        d, e = self.delta, self.epsilon
        steps = [(math.inf, math.inf)]
        if 0.0 < d < math.inf:
            steps += [(d * 2.0 ** k, e) for k in range(COARSE_STEPS, 0, -1)]
        steps.append((d, e))
        if 0.0 < d < math.inf:
            steps += [(d * s, e) for s in FINE_STEPS]
        out = []
        for s in steps:
            if not out or out[-1] != s:
                out.append(s)
        return out

    # --- decisions ------------------------------------------------------------------
    def next_action(self, robot_position, estimates, beliefs=None) -> Optional[Action]:
        """Decide as every planner does; record this decision's expansions."""
        self.expansion_log.append(0)  # _decide adds its search's expansions
        return super().next_action(robot_position, estimates, beliefs)

    def _decision_limit(self) -> Optional[int]:
        if self.expansions is None or isinstance(self.expansions, int):
            return self.expansions
        k = len(self.expansion_log) - 1
        if k >= len(self.expansions):
            raise RuntimeError(f'arvi: the expansion schedule has {len(self.expansions)} '
                               f'decisions, decision {k} asked for (the replay diverged)')
        return self.expansions[k]

    def _decide(self, position, estimates) -> Optional[Action]:
        plan = self.plan(position, estimates, self._decision_limit())
        if plan is not None and self.expansion_log:
            self.expansion_log[-1] += plan.expansions
        if plan is None or not plan.value > 0.0:
            self.plan_positions = []
            self.done_reason = ('no open target has a view worth observing' if plan is None
                                else 'arvi: no sequence of views beats stopping')
            return None
        self.plan_positions = [np.array(p) for p in plan.positions]
        i, v = plan.steps[0]
        return self.action(i, v, estimates,
                           f'arvi (value {plan.value:.4g}, {plan.expansions} expansions)')

    def planned_path(self, estimates) -> List[np.ndarray]:
        """Return the views of the last decision's best sequence."""
        return [p.copy() for p in self.plan_positions]

    def plan(self, position, estimates, limit: Optional[int] = None,
             budget_s: Union[float, None, str] = 'planner') -> Optional[Plan]:
        """
        Search from (position, estimates); return the best sequence found, or None.

        None: no open target has a view to take. The budgets are the planner's unless
        given (`limit` expansions, `budget_s` seconds or None for no wall-clock limit).
        """
        start = time.perf_counter()
        budget = self.budget_s if budget_s == 'planner' else budget_s
        deadline = math.inf if budget is None else start + budget
        tree = _Tree(self, np.asarray(position, dtype=float), estimates)
        if not tree.m:
            return None
        search = _Search(self, tree, deadline, limit)
        best, completed, finest = None, 0, (math.nan, math.nan)
        last = None
        for delta, epsilon in self.schedule():
            if 0.0 <= delta < math.inf:
                # The same pairs of views within delta as the iteration before: the same
                # search (a smaller delta that separates no more views changes nothing).
                key = (len(tree.pairs(delta, search.widest)[0]), epsilon)
                if key == last:
                    completed, finest = completed + 1, (delta, epsilon)
                    continue
                last = key
            found, done = search.run(delta, epsilon)
            if found is not None and (best is None or found[0] < best[0]):
                best = found
            if not done:
                break
            completed, finest = completed + 1, (delta, epsilon)
        if best is None:  # nothing left to gain (complete within rounding)
            return Plan(value=0.0, cost_now=tree.j0, cost=tree.j0, steps=(), positions=(),
                        expansions=search.expanded, iterations=completed, finest=finest)
        cost, cols = best
        steps = tuple((tree.tid[int(tree.k[c])], int(tree.view[c])) for c in cols)
        return Plan(value=tree.j0 - cost, cost_now=tree.j0, cost=cost, steps=steps,
                    positions=tuple((float(tree.pos[c, 0]), float(tree.pos[c, 1]))
                                    for c in cols),
                    expansions=search.expanded, iterations=completed, finest=finest)

    # --- crash-safe state -------------------------------------------------------------
    def _own_state(self) -> dict:
        """Return the expansions of every decision so far and the last plan's views."""
        return {'expansion_log': list(self.expansion_log),
                'plan': [p.tolist() for p in self.plan_positions]}

    def _restore_own(self, reader: StateReader) -> Callable[[], None]:
        log = [StateReader.check_int(n, reader.path(f'expansion_log[{k}]'), 0)
               for k, n in enumerate(reader.items('expansion_log'))]
        plan = reader.numbers('plan', (len(reader.items('plan')), 2))

        def apply() -> None:
            self.expansion_log = log
            self.plan_positions = [np.array(p) for p in plan]
        return apply


def _psd(m) -> np.ndarray:
    """Return whether symmetric 2x2 matrices (..., 3) by components are PSD."""
    return (m[..., 0] >= 0.0) & (m[..., 2] >= 0.0) & (m[..., 0] * m[..., 2] >= m[..., 1] ** 2)


class _Search:
    """The forward search of one decision, run once per (delta, epsilon) iteration."""

    def __init__(self, planner: ArviPlanner, tree: _Tree, deadline: float,
                 limit: Optional[int]):
        self.tree, self.rho = tree, planner.rho
        self.horizon = planner.horizon
        self.deadline, self.limit = deadline, limit
        self.expanded = 0
        finite = [d for d, _ in planner.schedule() if math.isfinite(d) and d >= 0.0]
        self.widest = max(finite, default=0.0)

    def _root(self) -> _Level:
        t = self.tree
        return _Level(pv=np.array([t.n]), g=np.zeros(1), J=np.array([t.j0]),
                      ids=np.zeros((1, t.m), dtype=np.int64),
                      tables=[t.cov0[k][None] for k in range(t.m)],
                      costs=[t.f0[k:k + 1] for k in range(t.m)],
                      par=np.array([-1]), col=np.array([-1]))

    def _stop(self) -> bool:
        if self.limit is not None and self.expanded >= self.limit:
            return True
        return time.perf_counter() >= self.deadline

    def run(self, delta: float, epsilon: float):
        """
        Search the horizon once; return ((J, candidate views), finished).

        (J, views) is the best node generated (lowest J, then parent, then view; None if
        none was); finished is False when a budget ran out first.
        """
        levels = [self._root()]
        best = None
        fast = delta >= 0.0 and epsilon == math.inf  # the best node of each view suffices
        for _ in range(self.horizon):
            level = levels[-1]
            if not len(level.J):
                break
            expanded, tables, costs, cand = self._children(level, len(levels) == 1, fast)
            par, col, J, _ = cand
            if J.size:
                j = int(np.lexsort((col, par, J))[0])
                if best is None or J[j] < best[0]:
                    best = (float(J[j]), self._path(levels, int(par[j]), int(col[j])))
            if expanded < len(level.J):
                return best, False
            if len(levels) == self.horizon:
                break
            keep = self._prune(level, tables, cand, delta, epsilon)
            if keep is None:
                return best, False
            levels.append(self._next(level, tables, costs, cand, keep))
        return best, True

    def _path(self, levels, par: int, col: int) -> List[int]:
        cols = [col]
        for lvl in reversed(levels[1:]):
            cols.append(int(lvl.col[par]))
            par = int(lvl.par[par])
        return cols[::-1]

    def _children(self, level: _Level, force: bool, fast: bool):
        """
        Expand the level's parents in order until a budget runs out (the root always).

        Return (parents expanded, per target the children's covariance tables (n_k, V_k, 3)
        and costs (n_k, V_k), the candidates (parent, view, J, g) with finite J). `fast`:
        only the best candidate of each view (lowest J, then parent).
        """
        t = self.tree
        tables, costs = [], []
        steps = []  # per target, what observing it adds to J, by covariance and view
        for k in range(t.m):  # every distinct covariance of k by every view of k
            table, cost, step = t.outcomes(k, level.tables[k], level.costs[k])
            tables.append(table)
            costs.append(cost)
            steps.append(step)
        S = len(level.J)
        per_block = max(1, CHILDREN_PER_BLOCK // t.n)
        done, found = 0, []
        best_J, best_par = np.full(t.n, np.inf), np.full(t.n, -1)
        while done < S:
            if not (force and done == 0) and self._stop():
                break
            take = min(per_block, S - done)
            if self.limit is not None:
                take = min(take, max(1, self.limit - self.expanded))
            rows = np.arange(done, done + take)
            # J' = J - (1 - rho) w (c(P) - c(P+)) + rho |p - view|
            J = t.rho_dist[level.pv[rows]]
            J += level.J[rows, None]
            for k, s, e in t.blocks:
                J[:, s:e] += steps[k][level.ids[rows, k]]
            if fast:
                r = np.argmin(J, axis=0)  # first (lowest) parent on ties
                low = J[r, np.arange(t.n)]
                better = low < best_J
                best_J[better], best_par[better] = low[better], rows[r[better]]
            else:
                r, c = np.nonzero(np.isfinite(J))
                found.append((rows[r], c, J[r, c]))
            done += take
            self.expanded += take
        if fast:
            col = np.flatnonzero(np.isfinite(best_J))
            par, J = best_par[col], best_J[col]
        elif found:
            par, col, J = (np.concatenate(x) for x in zip(*found))
        else:
            par, col, J = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), \
                np.zeros(0)
        g = level.g[par] + t.dist[level.pv[par], col]
        return done, tables, costs, (par, col, J, g)

    def _prune(self, level: _Level, tables, cand, delta: float, epsilon: float):
        """Return the candidates kept (indices into cand), in order; None: out of time."""
        par, col, J, g = cand
        order = np.lexsort((col, par, J))  # lowest J first, then parent, then view
        if delta < 0.0:  # no pruning
            return order
        if epsilon == math.inf:
            return self._keep_by_position(order, col, delta)
        return self._keep_undominated(level, tables, cand, order, delta, epsilon)

    def _keep_by_position(self, order, col, delta: float):
        # epsilon = inf: the best node at each view, then the best within delta of each
        # other (greedy suppression in order of J, done in rounds: a node is kept once no
        # better node within delta is still undecided, and its neighbours are dropped).
        t = self.tree
        _, first = np.unique(col[order], return_index=True)
        best = order[np.sort(first)]  # the best candidate of each view, in order of J
        if delta == math.inf:
            return best[:1]
        owner, other, starts = t.pairs(delta, self.widest)
        if owner.size > 16 * t.n:  # wide: few are kept, one at a time is quicker
            views = col[best]
            alive = np.ones(best.size, dtype=bool)
            kept, i = [], 0
            while True:
                ahead = np.flatnonzero(alive[i:])
                if not ahead.size:
                    return best[np.asarray(kept, dtype=np.int64)]
                i += int(ahead[0])
                kept.append(i)
                alive &= t.dist[views[i], views] > delta
                alive[i] = False
        rank = np.full(t.n, np.iinfo(np.int64).max)
        rank[col[best]] = np.arange(best.size)
        alive = rank < best.size
        kept = np.zeros(t.n, dtype=bool)
        while alive.any():
            if owner.size:
                near = np.where(alive[other], rank[other], np.iinfo(np.int64).max)
                lowest = np.full(t.n, np.iinfo(np.int64).max)
                lowest[owner[starts]] = np.minimum.reduceat(near, starts)
            else:
                lowest = np.full(t.n, np.iinfo(np.int64).max)
            win = alive & (rank < lowest)
            kept |= win
            alive &= ~win
            if owner.size:
                hit = np.zeros(t.n, dtype=bool)
                hit[owner[starts]] = np.logical_or.reduceat(win[other], starts)
                alive &= ~hit
        keep = best[kept[col[best]]]
        return keep

    def _keep_undominated(self, level: _Level, tables, cand, order, delta, epsilon):
        # Sequential in order of J: a candidate is dropped when a kept one within delta
        # dominates it (module docstring). Interruptible: None when out of time.
        t = self.tree
        par, col, _, g = cand
        kept, kept_cov, kept_col, kept_g = [], [], [], []
        scale = 1.0 + epsilon
        for n, c in enumerate(order):
            if n % 256 == 255 and time.perf_counter() >= self.deadline:
                return None
            cov = self._child_cov(level, tables, int(par[c]), int(col[c]))
            if kept:
                near = t.dist[col[c], kept_col] <= delta
                if near.any():
                    other = np.asarray(kept_cov)[near]  # (K, m, 3)
                    # P_b <= (1 + eps) P_a on every open target, and g_b <= (1 + eps) g_a
                    dominated = _psd(scale * cov[None] - other).all(axis=1) & \
                        (np.asarray(kept_g)[near] <= scale * g[c])
                    if dominated.any():
                        continue
            kept.append(c)
            kept_cov.append(cov)
            kept_col = np.append(kept_col, col[c]).astype(np.int64)
            kept_g.append(g[c])
        return np.asarray(kept, dtype=np.int64)

    def _child_cov(self, level: _Level, tables, p: int, c: int) -> np.ndarray:
        t = self.tree
        k = int(t.k[c])
        cov = np.stack([level.tables[j][level.ids[p, j]] for j in range(t.m)])
        cov[k] = tables[k][level.ids[p, k], c - t.blocks[k][1]]
        return cov

    def _next(self, level: _Level, tables, costs, cand, keep) -> _Level:
        """Build the next level from the kept candidates, tables compacted."""
        t = self.tree
        par, col, J, g = (a[keep] for a in cand)
        ids = np.empty((len(keep), t.m), dtype=np.int64)
        new_tables, new_costs = [], []
        for k, s, e in t.blocks:
            mine = t.k[col] == k
            old = level.ids[par, k]
            # this target's row: its old table's, or the new (parent row, view) entry
            key = np.where(mine, level.tables[k].shape[0] + old * (e - s) + (col - s), old)
            uniq, inverse = np.unique(key, return_inverse=True)
            n_old = level.tables[k].shape[0]
            from_old = uniq < n_old
            rows_new = uniq[~from_old] - n_old
            flat_t = tables[k].reshape(-1, 3)
            flat_c = costs[k].reshape(-1)
            new_tables.append(np.concatenate([level.tables[k][uniq[from_old]],
                                              flat_t[rows_new]]))
            new_costs.append(np.concatenate([level.costs[k][uniq[from_old]],
                                             flat_c[rows_new]]))
            ids[:, k] = inverse.reshape(-1)
        return _Level(pv=col, g=g, J=J, ids=ids, tables=new_tables, costs=new_costs,
                      par=par, col=col)
