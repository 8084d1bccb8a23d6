"""
Approximate global planning for any number of targets: a receding window of the exact DP.

The exact global DP (:mod:`activeloc_ros.solver.global_dp`) grows as 2^M. Here it is solved
over a window instead: the current target and the W - 1 open targets nearest to where the
robot enters it (by the nearest entry, straight line or the map's path length), with the same
local trajectories, rewards and switch rule, re-solved whenever the robot switches to a
target (the robot is stopped then). The DP planner reads the window's policy exactly as it
reads the exact one, its global state indexing the window's bitmask; when the window's DP
stops while open targets remain outside it, the window around the robot is solved and the
start rule decides whether to go on.

Optionally (USE_TAIL) the open targets outside the window enter its DP as one more target,
the tail: entered at the entries of the outside target nearest to the window's centre, it
pays once, at its first step, the value T_j of a base policy over the outside targets from
that entry j (nearest first: each target entered at its nearest entry and followed along
its local trajectory for the number of steps that maximises its own discounted return, a
target whose switch and return do not pay being skipped), and ends the mission. Without it
a window ignores everything beyond itself (zero value for leaving it).

The choice, by measurement (:func:`rollout`: each plan followed in the DP's own model, so
without the closed loop's noise; hex lattices M = 5..14 and random layouts M = 6..12 seeds
0-4, 45 missions, each window smaller than M): the plan's H against the exact plan's, mean
(worst) over the missions, without the tail: W = 4 +1.7 % (+9.8 %), W = 6 +1.1 % (+13.1 %),
W = 8 -0.0 % (+4.9 %), W = 10 -0.1 % (+3.5 %, 71 % of the plans the exact one); with the
tail: W = 4 +2.4 % (+21.6 %), 6 +0.8 % (+17.7 %), 8 +0.6 % (+10.0 %), 10 +0.6 % (+7.4 %).
A tail at one point bends the window's tour towards it (a variant with an exit at each of
the E outside targets nearest the window was worse still, W = 4: +3.5 % (+30 %)), and the
closed loop agreed (hex M = 5..14, seeds 0-4, both noise modes: the tail's mean H gap was
larger at every W). W = 8 rather than 10: on 100 random targets (seed 0, pixel noise, the
direct loop, a 2-core machine busy with other jobs) a re-solve took p99 0.12 s at W = 8
(0.09 s CPU) against 0.40 s at W = 10 (0.27 s CPU, the slowest 0.49 s), too near the 0.5 s
a switch may take, for plans within 0.1 % of each other: W = 8, no tail.

Tried for the worst mission, by ``activeloc bench gap --model-only`` (hex M = 4..14 and 10
random layouts per M = 6..12, 81 layouts, W = min(8, M - 1); the nearest window above: mean
-0.17 %, worst +4.88 % (hex11: the first window's plan starts at another target and leaves
two near the start for the end), 72 % of the plans the exact one), mean (worst): windows of
the next W - 1 targets along a nearest-neighbour + 2-opt tour +1.28 % (+21.4 %), of a
nearest-first chain from the entry +2.25 % (+20.2 %), of the targets nearest the current
grid's centre -0.06 % (+8.1 %), nearest with a pull towards the open targets' centroid
-0.14 % (+6.1 %), with the open targets near the closed ones counted as near -0.21 %
(+4.6 %); a rollout at each switch (every candidate valued by the window's plan from it,
followed to its end, plus the nearest-first base policy over the 1, 3 or 16 outside targets
nearest the window) +1.4 to +2.2 % (+14.5 to +37.6 %: it bends the tour as the tail does);
the tail's value scaled by 0.25 or 0.5 +0.75 % (+14.8 %). A first window of 10 targets
(then 8) gave -0.18 % (+4.60 %), but a policy file and the planner's state hold at most W
targets in a window. None was taken: the nearest window stays.

A window as large as the mission holds every target in index order and has no tail: its DP
is the exact global DP itself, input for input.
"""

from dataclasses import dataclass, field, replace
import time
from typing import Optional, Sequence

from activeloc_ros.solver.global_dp import GlobalInputs, solve_global, start_decision
from activeloc_ros.solver.switch_costs import switch_lengths
import numpy as np

#: The window size `auto` and `approx` use unless told otherwise (module docstring).
DEFAULT_WINDOW = 8

#: Whether a window's DP has the tail (measured worse: module docstring).
USE_TAIL = False

#: Largest window accepted: the DP of a window of W targets has 2^W W E (K + 1) states.
MAX_WINDOW = 16


def check_window(window) -> int:
    """Return `window` if it is a window size (int in 1..MAX_WINDOW); ValueError naming it."""
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or \
            not 1 <= int(window) <= MAX_WINDOW:
        raise ValueError(f'window must be an int in 1..{MAX_WINDOW} (targets in one exact '
                         f'global DP), got {window!r}')
    return int(window)


@dataclass
class MissionTables:
    """
    The global DP's per-target inputs for the whole mission, sliced per window.

    positions (M, E, K + 1, 2) along each local trajectory; traces (M, E, K + 1);
    entry_positions (M, E, 2); centres (M, 2) the grids' centres; grid_views (M, V, 2) every
    view of each grid in the world; rho, gamma (global); world: a World or None (free space).
    gain (M, E): the best discounted return of a target alone from each entry, over the
    number of steps gain_steps (M, E).
    """

    positions: np.ndarray
    traces: np.ndarray
    entry_positions: np.ndarray
    centres: np.ndarray
    grid_views: np.ndarray
    rho: float
    gamma: float
    world: object = None
    gain: Optional[np.ndarray] = None
    gain_steps: Optional[np.ndarray] = None

    def __post_init__(self):
        if self.gain is None:
            r_open = open_rewards(self.positions, self.traces, self.rho)
            n_k = self.traces.shape[-1]
            disc = self.gamma ** np.arange(n_k - 1)
            # returns[..., k]: k steps taken, sum_t<k gamma^t r(t) (eq. 17, target open)
            returns = np.zeros(self.traces.shape)
            returns[..., 1:] = np.cumsum(r_open[..., :-1] * disc, axis=-1)
            self.gain_steps = np.argmax(returns, axis=-1)  # first index on ties
            self.gain = np.take_along_axis(returns, self.gain_steps[..., None], -1)[..., 0]

    @property
    def n_targets(self) -> int:
        """Return M."""
        return self.traces.shape[0]

    def entry_lengths(self, point, targets) -> np.ndarray:
        """Return the travel (len(targets), E) from point (2,) to the targets' entries."""
        entries = self.entry_positions[np.asarray(targets, dtype=np.int64)]
        if self.world is None:
            return np.linalg.norm(entries - np.asarray(point, dtype=float), axis=-1)
        return self.world.travel(np.asarray(point, dtype=float), entries)


def open_rewards(positions, traces, rho: float) -> np.ndarray:
    """Return the rewards (M, E, K + 1) of continuing at an open target (eq. 17)."""
    step = np.zeros(traces.shape)
    step[..., :-1] = np.linalg.norm(positions[..., 1:, :] - positions[..., :-1, :], axis=-1)
    gain = np.zeros(traces.shape)
    gain[..., :-1] = np.sqrt(np.maximum(0.0, traces[..., :-1] - traces[..., 1:]))
    return (1.0 - rho) * gain - rho * step  # as global_dp.transition_tables


def tables_from_arrays(arrays: dict, rho: float, gamma: float, world=None) -> MissionTables:
    """Build the MissionTables of a policy's arrays (README, "Policy file")."""
    tl = arrays['target_local']
    centres = arrays['target_centers']
    views = arrays['views']
    traces = np.trace(arrays['covariances'], axis1=-2, axis2=-1)
    return MissionTables(
        positions=centres[:, None, None, :] + views[tl[:, None, None], arrays['trajectory_view']],
        traces=traces[tl[:, None, None], arrays['trajectory_cov']],
        entry_positions=centres[:, None, :] + views[tl][:, arrays['entry_views']],
        centres=centres, grid_views=centres[:, None, :] + views[tl], rho=rho, gamma=gamma,
        world=world)


def nearest_targets(tables: MissionTables, candidates: Sequence[int], point,
                    count: int) -> list:
    """Return up to `count` of `candidates` nearest to point by their nearest entry."""
    cand = np.asarray(sorted(int(c) for c in candidates), dtype=np.int64)
    if cand.size <= count:
        return cand.tolist()
    d = np.min(tables.entry_lengths(point, cand), axis=-1)
    order = np.lexsort((cand, d))  # nearest first, lowest index on ties
    return cand[order[:count]].tolist()


def choose_window(tables: MissionTables, open_targets: Sequence[int], point, size: int,
                  current: Optional[int] = None):
    """
    Return (window, tail target): the window's targets in index order, and the tail's.

    The window holds `current` (if given) and the open targets nearest to `point`, `size`
    in all; the tail target is the nearest open target outside the window (-1: none).
    """
    size = check_window(size)
    others = [int(t) for t in open_targets if t != current]
    first = [] if current is None else [int(current)]
    inside = nearest_targets(tables, others, point, size - len(first))
    window = sorted(first + inside)
    outside = sorted(set(others) - set(inside))
    tail = nearest_targets(tables, outside, point, 1) if USE_TAIL else []
    return window, (tail[0] if tail else -1)


def tail_values(tables: MissionTables, tail: int, outside: Sequence[int]) -> np.ndarray:
    """
    Return T (E,): the base policy's discounted return from each entry of target `tail`.

    Target `tail` first, for gain_steps from that entry, then the other `outside` targets
    nearest first (module docstring); a switch is one step, as in the global DP.
    """
    n_e = tables.entry_positions.shape[1]
    return chain_values(tables, np.full(n_e, tail), np.arange(n_e), outside)


def chain_values(tables: MissionTables, firsts, entries, outside: Sequence[int]) -> np.ndarray:
    """
    Return the base policy's discounted return (C,) of chains starting at firsts[c] (C,).

    Chain c enters target firsts[c] at entry entries[c] and follows it for gain_steps,
    then the other `outside` targets nearest first, each entered at its nearest entry and
    skipped (without moving) if its switch and return do not pay.
    """
    rho, gamma = tables.rho, tables.gamma
    firsts = np.asarray(firsts, dtype=np.int64)
    entries = np.asarray(entries, dtype=np.int64)
    rest = np.asarray(sorted({int(t) for t in outside}), dtype=np.int64)
    steps = tables.gain_steps[firsts, entries]
    value = tables.gain[firsts, entries].copy()
    t = steps.astype(float)  # steps taken since entering the first target, per chain
    pos = tables.positions[firsts, entries, steps]  # (C, 2)
    if rest.size == 0:
        return value
    points = tables.entry_positions[rest]  # (R, E, 2)
    left = rest[None, :] != firsts[:, None]  # (C, R)
    chains = np.arange(firsts.size)
    for _ in range(rest.size):
        # Nearest entry of every target left, from each chain's position (straight line).
        d_all = np.linalg.norm(points[None] - pos[:, None, None, :], axis=-1)  # (C, R, E)
        j_near = np.argmin(d_all, axis=-1)
        d = np.take_along_axis(d_all, j_near[..., None], -1)[..., 0]
        d = np.where(left, d, np.inf)
        r = np.argmin(d, axis=-1)  # the nearest target left, per chain
        live = left[chains, r]
        if not live.any():
            break
        j = j_near[chains, r]
        target = rest[r]
        worth = -rho * d[chains, r] + gamma * tables.gain[target, j]
        take = live & (worth > 0.0)
        value = np.where(take, value + gamma ** t * worth, value)
        k = tables.gain_steps[target, j]
        t = np.where(take, t + 1 + k, t)
        pos = np.where(take[:, None], tables.positions[target, j, k], pos)
        left[chains, r] = False
    return value


def tail_exits(tables: MissionTables, tail: int):
    """Return the tail's exits: (targets (E,), entries (E,)), every entry of `tail`."""
    n_e = tables.entry_positions.shape[1]
    return np.full(n_e, int(tail), dtype=np.int64), np.arange(n_e, dtype=np.int64)


@dataclass
class WindowSolution:
    """
    One window's exact global DP.

    targets (W,) the window's targets in index order; tail the tail's target (-1: none; it
    is then not in the DP); value, policy (2^W', W', E, K + 1) with W' = W (+ 1 with a
    tail, its index W); actions 0 = null, b + 1 = u of window index b; states, seconds.
    value_at_start, start_index (window index), start_entry: the start rule from `start`.
    exits (E,) and exit_points (E, 2): the tail's targets and points by entry (with a tail).
    """

    targets: np.ndarray
    tail: int
    value: np.ndarray
    policy: np.ndarray
    states: int
    seconds: float
    iterations: int
    value_at_start: float = float('nan')
    start_index: int = -1
    start_entry: int = -1
    exits: Optional[np.ndarray] = None
    exit_points: Optional[np.ndarray] = None

    @property
    def size(self) -> int:
        """Return W' (window targets, + 1 for the tail)."""
        return self.value.shape[1]

    def target_of(self, index: int, entry: Optional[int] = None) -> int:
        """Return the target of window index `index` (the tail's: its exit `entry`'s)."""
        if index < len(self.targets):
            return int(self.targets[index])
        return int(self.tail if entry is None or self.exits is None else self.exits[entry])

    def exit_from(self, position) -> int:
        """Return the tail's exit nearest to position (first on ties), as a switch takes."""
        d = np.linalg.norm(self.exit_points - np.asarray(position, dtype=float), axis=-1)
        return int(np.argmin(d))


def tail_trajectory(tables: MissionTables, tail: int, outside: Sequence[int]):
    """
    Return the tail's entries (E, 2), positions (E, K + 1, 2) and traces (E, K + 1).

    Its entries are its exits (tail_exits). From exit j its first step pays T_j (the base
    policy from that exit, chain_values) and ends the mission: it leads to a point so far
    away (FAR) that no switch from there pays, and the step's trace drop pays that distance
    back, (1 - rho) sqrt(tr_0 - tr_1) - rho FAR = T_j with tr_1 = 0 (eq. 17). A T_j <= 0 is
    a step that never pays (tr_0 = 0).
    """
    n_k = tables.traces.shape[-1]
    targets, entries = tail_exits(tables, tail)
    points = tables.entry_positions[targets, entries]
    far = tail_distance(tables)
    positions = np.repeat(points[:, None, :], n_k, axis=1)
    positions[:, 1:, 0] += far
    t_j = chain_values(tables, targets, entries, outside)
    traces = np.zeros((points.shape[0], n_k))
    traces[:, 0] = np.where(t_j > 0.0, np.square((t_j + tables.rho * far) / (1.0 - tables.rho)),
                            0.0)
    return points, positions, traces


def tail_distance(tables: MissionTables) -> float:
    """Return FAR (m): rho FAR is ten times more than every target's return together."""
    total = float(np.sum(np.maximum(tables.gain, 0.0).max(axis=-1)))
    return max(1e6, 10.0 * (total + 1.0) / tables.rho)


def window_inputs(tables: MissionTables, targets: Sequence[int], tail: int,
                  outside: Sequence[int], start=None) -> GlobalInputs:
    """
    Return the GlobalInputs of a window (with the tail as its last target if tail >= 0).

    :param start: (2,) the robot's start, for start lengths among obstacles.
    """
    idx = np.asarray(list(targets) + ([tail] if tail >= 0 else []), dtype=np.int64)
    positions = tables.positions[idx].copy()
    traces = tables.traces[idx].copy()
    entry_positions = tables.entry_positions[idx].copy()
    if tail >= 0 and tables.rho > 0.0:
        entry_positions[-1], positions[-1], traces[-1] = tail_trajectory(tables, tail,
                                                                         outside)
    inputs = GlobalInputs(positions=positions, traces=traces,
                          entry_positions=entry_positions, rho=tables.rho,
                          gamma=tables.gamma)
    if tables.world is None:
        return inputs
    sources = positions.reshape(-1, 2)
    if start is not None:
        sources = np.concatenate([sources, np.asarray(start, dtype=float)[None]])
    lengths, _ = switch_lengths(tables.world, sources, inputs.entry_positions,
                                tables.centres[idx], tables.grid_views[idx])
    w, n_e, n_k = inputs.shape
    n = w * n_e * n_k
    return replace(inputs, switch_lengths=lengths[:n].reshape(w, n_e, n_k, w, n_e),
                   start_lengths=None if start is None else lengths[n])


def solve_window(tables: MissionTables, targets: Sequence[int], tail: int,
                 outside: Sequence[int], start=None, workers: Optional[int] = 1
                 ) -> WindowSolution:
    """
    Solve the exact global DP of one window (and the start rule from `start` if given).

    :param outside: the open targets outside the window (the tail's base policy visits
        them).
    :param workers: threads of solve_global (1: a window is small).
    """
    t0 = time.perf_counter()
    targets = np.asarray(sorted(int(t) for t in targets), dtype=np.int64)
    inputs = window_inputs(tables, targets.tolist(), tail, outside, start)
    glob = solve_global(inputs, workers=workers)
    sol = WindowSolution(targets=targets, tail=int(tail), value=glob.value, policy=glob.policy,
                         states=int(glob.value.size), seconds=0.0, iterations=glob.iterations)
    if tail >= 0:
        sol.exits = tail_exits(tables, tail)[0]
        sol.exit_points = inputs.entry_positions[-1]
    if start is not None:
        sol.value_at_start, sol.start_index, sol.start_entry = start_decision(
            inputs, glob.value, start)
    sol.seconds = time.perf_counter() - t0
    return sol


def window_mask(v: int, targets: Sequence[int], tail: bool) -> int:
    """Return the window's bitmask of the mission's open-target bits v (tail bit set)."""
    w = 0
    for b, t in enumerate(targets):
        w |= ((v >> int(t)) & 1) << b
    if tail:
        w |= 1 << len(targets)
    return w


@dataclass
class Rollout:
    """
    A plan followed in the global DP's own model (no noise): what it is worth.

    value: its discounted return from the start (the exact DP's value at start is the most
    any plan gets); objective: H = (1 - rho) sum_i sqrt(tr Sigma_i) + rho distance, with
    each target's trace where its trajectory stopped (the prior's if never visited);
    distance (m); order: the targets in the order visited; solves: windows solved; legs:
    per visit (target, entry, steps taken, switch distance), in order; traces (M,): each
    target's trace at the end.
    """

    value: float
    objective: float
    distance: float
    order: list
    solves: int
    legs: list = field(default_factory=list)
    traces: list = field(default_factory=list)


def rollout(tables: MissionTables, start, size: int, max_steps: int = 100000,
            score_rho: Optional[float] = None) -> Rollout:
    """
    Follow the receding-window policy of `size` targets in the DP's model (no noise).

    With `size` >= M the window is every target: the exact DP's plan. The DP planner's
    rules, on prior-centred grids: the start rule, the window's policy read at (open
    targets, current target, entry, step), one picture a step along the trajectory, a
    switch entering the target switched to at its nearest entry and solving its window, the
    window's stop with targets open outside it solving the robot's window and applying the
    start rule again.

    :param score_rho: the rho the value and objective are scored with (default: the
        tables' own, which the decisions use): a plan decided with another driving weight
        (bench gap's control) scored in the mission's objective.
    """
    rho, gamma = tables.rho, tables.gamma
    rho_s = rho if score_rho is None else float(score_rho)
    m = tables.n_targets
    n_k = tables.traces.shape[-1]
    r_open = open_rewards(tables.positions, tables.traces, rho_s)
    start = np.asarray(start, dtype=float)
    v = (1 << m) - 1
    final = tables.traces[:, 0, 0].copy()  # traces where each target stands
    state = {'sol': None, 'solves': 0}

    def open_set():
        return [t for t in range(m) if (v >> t) & 1]

    def solve(window, tail):
        outside = sorted(set(open_set()) - set(window))
        state['sol'] = solve_window(tables, window, tail, outside)
        state['solves'] += 1

    def best_switch(pos, exclude):
        sol = state['sol']
        vw = window_mask(v, sol.targets, sol.tail >= 0)
        best = (-np.inf, None, None, None)
        cands = [(int(t), b) for b, t in enumerate(sol.targets)]
        if sol.tail >= 0:
            cands.append((sol.tail, len(sol.targets)))
        for t, b in cands:
            if t == exclude:
                continue
            points = tables.entry_positions[t] if b < len(sol.targets) else sol.exit_points
            d = np.linalg.norm(points - pos, axis=-1)
            j = int(np.argmin(d))
            if b == len(sol.targets):
                t = int(sol.exits[j])
            q = -rho * d[j] + gamma * sol.value[vw, b, j, 0]
            if q > best[0] or (q == best[0] and best[1] is not None and t < best[1]):
                best = (q, t, j, float(d[j]))
        return best

    def enter(target, pos):
        d = np.linalg.norm(tables.entry_positions[target] - pos, axis=-1)
        j = int(np.argmin(d))
        sol = state['sol']
        window, tail = choose_window(tables, open_set(), tables.entry_positions[target, j],
                                     size, current=target)
        if not (set(window) <= set(sol.targets.tolist()) and tail == sol.tail):
            solve(window, tail)
        return j, float(d[j])

    window, tail = choose_window(tables, range(m), start, size)
    solve(window, tail)
    q, i, _, _ = best_switch(start, -1)
    value, distance, t, order, legs = 0.0, 0.0, 0, [], []
    if i is None or q <= 0.0:
        return Rollout(0.0, float((1 - rho_s) * np.sum(np.sqrt(final))), 0.0, [], 1, [],
                       final.tolist())
    j, d = enter(i, start)
    value += -rho_s * d
    distance += d
    t, k = 1, 0
    order.append(i)
    legs.append([i, j, 0, d])
    for _ in range(max_steps):
        sol = state['sol']
        slot = int(np.searchsorted(sol.targets, i)) if i in sol.targets else len(sol.targets)
        u = int(sol.policy[window_mask(v, sol.targets, sol.tail >= 0), slot, j, k])
        pos = tables.positions[i, j, k]
        if u == slot + 1:  # continue: one more picture along the trajectory
            value += gamma ** t * r_open[i, j, k]
            distance += float(np.linalg.norm(tables.positions[i, j, min(k + 1, n_k - 1)] - pos))
            k = min(k + 1, n_k - 1)
            final[i] = tables.traces[i, j, k]
            legs[-1][2] += 1
            t += 1
            continue
        if u == 0:
            if not set(open_set()) - set(sol.targets.tolist()):
                break
            v &= ~(1 << i)
            window, tail = choose_window(tables, open_set(), pos, size)
            solve(window, tail)
            q, dest, _, _ = best_switch(pos, i)
            if dest is None or q <= 0.0:
                break
        else:
            dest = sol.target_of(u - 1, sol.exit_from(pos) if u - 1 == len(sol.targets)
                                 else None)
            v &= ~(1 << i)
        jd, d = enter(dest, pos)
        value += gamma ** t * (-rho_s * d)
        distance += d
        t += 1
        i, j, k = dest, jd, 0
        order.append(i)
        legs.append([i, j, 0, d])
    objective = (1.0 - rho_s) * float(np.sum(np.sqrt(np.maximum(final, 0.0)))) \
        + rho_s * distance
    return Rollout(float(value), objective, distance, order, state['solves'],
                   [tuple(leg) for leg in legs], final.tolist())


class ProcessWindowSolver:
    """
    Solve windows in a process of their own: :func:`solve_window` without this one's GIL.

    In a process whose other threads keep the interpreter busy (the planner node's
    executor), a window solved in a thread waits for the GIL after every numpy call that
    released it: measured 5-8 times slower beside one busy Python thread, and up to 40 times
    in ``activeloc sim`` with 100 targets. Call it like solve_window(tables, targets, tail,
    outside); tables with a world are solved here (the map is not sent to the process).
    The process is spawned (not forked: the caller may run DDS threads) when this is built
    and warmed up by importing the solver; close() ends it.
    """

    def __init__(self):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        self.pool = ProcessPoolExecutor(max_workers=1,
                                        mp_context=multiprocessing.get_context('spawn'))
        self._warm = self.pool.submit(_warm_up)

    def __call__(self, tables: MissionTables, targets, tail: int, outside) -> WindowSolution:
        """Return solve_window(tables, targets, tail, outside), solved in the process."""
        if tables.world is not None:
            return solve_window(tables, targets, tail, outside)
        return self.pool.submit(solve_window, tables, list(targets), int(tail),
                                list(outside)).result()

    def close(self) -> None:
        """End the process (after a solve under way)."""
        self.pool.shutdown(wait=True, cancel_futures=True)


def _warm_up() -> bool:
    """Import the solver in the solving process (ProcessWindowSolver)."""
    return solve_window is not None
