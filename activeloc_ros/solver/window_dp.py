"""
Approximate global planning for any number of targets: a receding window of the exact DP.

The exact global DP (:mod:`activeloc_ros.solver.global_dp`) grows as 2^M. Here it is solved
over a window instead: the current target and the W - 1 open targets nearest to where the
robot enters it (by the nearest entry, straight line or the map's path length), with the same
local trajectories, rewards and switch rule, re-solved whenever the robot switches to a
target (the robot is stopped then). The DP planner reads the window's policy exactly as it
reads the exact one, its global state indexing the window's bitmask.

The rest of the mission, the open targets outside the window, enters the window's DP as one
more target, the tail: entered at the entries of the outside target nearest to the window's
centre, it pays once, at its first step, the value T_j of a base policy over the outside
targets from that entry j (nearest first: each target entered at its nearest entry and
followed along its local trajectory for the number of steps that maximises its own
discounted return, a target whose switch and return do not pay being skipped), and nothing
after. Without it a window ignores everything beyond itself (zero value for leaving it).

A window as large as the mission holds every target in index order and has no tail: its DP
is the exact global DP itself, input for input.
"""

from dataclasses import dataclass, replace
import time
from typing import Optional, Sequence

from activeloc_ros.solver.global_dp import GlobalInputs, solve_global, start_decision
from activeloc_ros.solver.switch_costs import switch_lengths
import numpy as np

#: The window size `auto` and `approx` use unless told otherwise (README, "Performance").
DEFAULT_WINDOW = 8

#: Whether a window's DP has the tail (the measured choice, README "Performance").
USE_TAIL = True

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
    rho, gamma = tables.rho, tables.gamma
    n_e = tables.entry_positions.shape[1]
    rest = np.asarray([t for t in outside if t != tail], dtype=np.int64)
    steps = tables.gain_steps[tail]
    value = tables.gain[tail].copy()
    t = steps.astype(float)  # steps taken since entering `tail`, per chain (E,)
    pos = tables.positions[tail, np.arange(n_e), steps]  # (E, 2)
    if rest.size == 0:
        return value
    entries = tables.entry_positions[rest]  # (R, E, 2)
    left = np.ones((n_e, rest.size), dtype=bool)
    chains = np.arange(n_e)
    for _ in range(rest.size):
        # Nearest entry of every target left, from each chain's position (straight line).
        d_all = np.linalg.norm(entries[None] - pos[:, None, None, :], axis=-1)  # (E, R, E)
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


@dataclass
class WindowSolution:
    """
    One window's exact global DP.

    targets (W,) the window's targets in index order; tail the tail's target (-1: none; it
    is then not in the DP); value, policy (2^W', W', E, K + 1) with W' = W (+ 1 with a
    tail, its index W); actions 0 = null, b + 1 = u of window index b; states, seconds.
    value_at_start, start_index (window index), start_entry: the start rule from `start`.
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

    @property
    def size(self) -> int:
        """Return W' (window targets, + 1 for the tail)."""
        return self.value.shape[1]

    def target_of(self, index: int) -> int:
        """Return the mission target of window index `index` (the tail's target for W)."""
        return int(self.targets[index]) if index < len(self.targets) else int(self.tail)


def tail_trajectory(tables: MissionTables, tail: int, outside: Sequence[int]):
    """
    Return the tail's positions (E, K + 1, 2) and traces (E, K + 1) in the window's DP.

    From entry j its first step pays T_j (tail_values) and ends the mission: it leads to a
    point so far away (FAR) that no switch from there pays, and the step's trace drop pays
    that distance back, (1 - rho) sqrt(tr_0 - tr_1) - rho FAR = T_j with tr_1 = 0 (eq. 17).
    A T_j <= 0 is a step that never pays (tr_0 = 0).
    """
    n_k = tables.traces.shape[-1]
    entries = tables.entry_positions[tail]
    far = tail_distance(tables)
    positions = np.repeat(entries[:, None, :], n_k, axis=1)
    positions[:, 1:, 0] += far
    t_j = tail_values(tables, tail, outside)
    traces = np.zeros((entries.shape[0], n_k))
    traces[:, 0] = np.where(t_j > 0.0, np.square((t_j + tables.rho * far) / (1.0 - tables.rho)),
                            0.0)
    return positions, traces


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
    if tail >= 0 and tables.rho > 0.0:
        positions[-1], traces[-1] = tail_trajectory(tables, tail, outside)
    inputs = GlobalInputs(positions=positions, traces=traces,
                          entry_positions=tables.entry_positions[idx], rho=tables.rho,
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
