"""
Global dynamic program over (v, i, j, k) (paper eqs. 13-18, README 'How it works').

Layout: values and policies (2^M, M, E, K + 1) indexed [v, i, j, k], where bit i of v is 1
while target i is open. Actions: 0 = null (stay), i + 1 = u_i (continue when i is the
current target, switch to i otherwise).

Solution order: switching away from an open target clears its bit, so values at v depend
only on v itself and on visitation vectors with fewer open targets. Levels are processed
by popcount; inside a level, states at open targets depend on the lower levels and on k + 1
(one backward pass in k), and states at closed targets, which may switch among each other
without changing v, are swept from the lower bound 0 until nothing changes.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from itertools import combinations
import os
from typing import Callable, Optional

import numpy as np


@dataclass
class GlobalInputs:
    """
    What the global DP needs from the local solutions.

    positions (M, E, K + 1, 2): world position of the robot along each local trajectory;
    traces (M, E, K + 1): tr Sigma along it; entry_positions (M, E, 2); rho, gamma;
    switch_lengths (M, E, K + 1, M, E): the travel from each position to each entry, or None
    for the straight line (free space; solver.switch_costs among obstacles); start_lengths
    (M, E): the same from the robot's start, or None.
    """

    positions: np.ndarray
    traces: np.ndarray
    entry_positions: np.ndarray
    rho: float
    gamma: float
    switch_lengths: Optional[np.ndarray] = None
    start_lengths: Optional[np.ndarray] = None

    @property
    def shape(self):
        """Return (M, E, K + 1)."""
        return self.traces.shape


@dataclass
class GlobalSolution:
    """value (2^M, M, E, K + 1) float64, policy same shape int8, iterations, tables."""

    value: np.ndarray
    policy: np.ndarray
    iterations: int
    switch_entry: np.ndarray
    switch_dist: np.ndarray
    reward_open: np.ndarray
    reward_closed: np.ndarray


def transition_tables(inp: GlobalInputs):
    """
    Rewards and switch tables shared by the solver, its checks and the planner.

    :return: reward_open (M, E, K+1), reward_closed (M, E, K+1), switch_entry
        (M, E, K+1, M) entry j* of target i' nearest to the current position, and
        switch_dist (M, E, K+1, M) that distance.
    """
    rho = inp.rho
    pos, tr = inp.positions, inp.traces
    step = np.zeros(tr.shape)
    step[..., :-1] = np.linalg.norm(pos[..., 1:, :] - pos[..., :-1, :], axis=-1)
    gain = np.zeros(tr.shape)
    gain[..., :-1] = np.sqrt(np.maximum(0.0, tr[..., :-1] - tr[..., 1:]))
    reward_open = (1.0 - rho) * gain - rho * step  # eq. 17, target still open
    reward_closed = -rho * step  # eq. 17, target already closed
    if inp.switch_lengths is None:
        # d[i, j, k, i', j'] = |p_ijk - entry_i'j'|
        diff = pos[:, :, :, None, None, :] - inp.entry_positions[None, None, None]
        d = np.sqrt(np.sum(diff ** 2, -1))
    else:
        d = inp.switch_lengths  # path lengths, inf for an entry that is not allowed
    switch_entry = np.argmin(d, axis=-1)  # eq. 15, first index on ties
    switch_dist = np.take_along_axis(d, switch_entry[..., None], -1)[..., 0]
    return reward_open, reward_closed, switch_entry, switch_dist


def _levels(m: int):
    """Visitation vectors grouped by popcount, ascending."""
    for n in range(m + 1):
        yield n, np.array([sum(1 << b for b in c) for c in combinations(range(m), n)],
                          dtype=np.int64)


def solve_global(inp: GlobalInputs, progress: Optional[Callable[[int], None]] = None,
                 max_sweeps: int = 10000, workers: Optional[int] = None) -> GlobalSolution:
    """
    Solve the global DP exactly and return values and policy.

    :param progress: optional callback receiving the number of states finished.
    :param workers: threads sharing the targets of a level (default: up to 4, by cores);
        1 runs them in this thread, in the same order (no pool: a small DP, such as a
        window of solver.window_dp, is solved without handing each target to a thread).
    """
    m, n_e, n_k = inp.shape
    gamma = inp.gamma
    r_open, r_closed, j_star, d_sw = transition_tables(inp)
    # Flat index i' E + j* into a (M E) slice of k = 0 values, and the switch rewards,
    # with switching to oneself made impossible.
    flat = np.arange(m)[None, None, None, :] * n_e + j_star  # (M, E, K+1, M)
    sw_reward = -inp.rho * d_sw
    eye = np.eye(m, dtype=bool)[:, None, None, :]
    sw_reward = np.where(eye, -np.inf, sw_reward)
    value = np.zeros((1 << m, m, n_e, n_k))
    policy = np.zeros((1 << m, m, n_e, n_k), dtype=np.int8)
    sweeps = 0

    def switch_best(v_src, i):
        """Best switch value (nb, E, K+1) and its action index for target i."""
        base = value[v_src, :, :, 0].reshape(len(v_src), m * n_e)
        q = base[:, flat[i]]  # V(v', i', j*, 0), (nb, E, K+1, M)
        q *= gamma
        q += sw_reward[i]  # -rho d(p, entry*) + gamma V(v', i', j*, 0), eq. 16 and 18
        best = q.argmax(axis=-1)
        return np.take_along_axis(q, best[..., None], -1)[..., 0], best + 1

    def backward(v, i, s_val, s_act, reward):
        """Backward pass in k for target i at vectors v, given the switch options."""
        out = np.empty(s_val.shape)
        act = np.zeros(s_val.shape, dtype=np.int8)
        # k = K: continuing is a zero-reward self-loop, equivalent to the null action.
        nxt = np.maximum(0.0, s_val[..., -1])
        out[..., -1] = nxt
        act[..., -1] = np.where(s_val[..., -1] > 0.0, s_act[..., -1], 0)
        for k in range(n_k - 2, -1, -1):
            q_cont = reward[i, :, k] + gamma * nxt  # Q(s, u_i), eq. 14 and 17
            q_sw = s_val[..., k]
            best = np.maximum(q_cont, q_sw)
            a = np.where(q_cont > q_sw, i + 1,
                         np.where(q_sw > q_cont, s_act[..., k],
                                  np.minimum(i + 1, s_act[..., k])))
            act[..., k] = np.where(best > 0.0, a, 0)  # null wins ties at 0
            nxt = np.maximum(0.0, best)
            out[..., k] = nxt
        value[v, i] = out
        policy[v, i] = act

    done = 0
    n_threads = workers or min(4, os.cpu_count() or 1)
    pool = ThreadPoolExecutor(max_workers=n_threads) if n_threads > 1 else None
    mapper = map if pool is None else pool.map

    def open_target(i, vs):
        v = vs[(vs >> i) & 1 == 1]
        if v.size:
            s_val, s_act = switch_best(v ^ (1 << i), i)
            backward(v, i, s_val, s_act, r_open)

    def closed_target(item):
        i, v = item
        before = value[v, i].copy()
        s_val, s_act = switch_best(v, i)
        backward(v, i, s_val, s_act, r_closed)
        return float(np.max(value[v, i] - before))

    try:
        for n, vs in _levels(m):
            # Open targets: their switches clear bit i and land one level down (solved).
            # They write disjoint slices and read only lower levels, so they run in threads
            # (numpy releases the GIL in the gathers and reductions that dominate).
            list(mapper(open_target, range(m), [vs] * m))
            sweeps += 1
            # Closed targets: switching keeps v; sweep from the lower bound 0 to the fixed
            # point. Concurrent reads of other closed targets' k = 0 values see lower bounds
            # of their final values (values only rise), so a sweep that changes nothing was
            # computed from final values throughout and certifies the fixed point.
            closed = [(i, vs[(vs >> i) & 1 == 0]) for i in range(m)]
            closed = [(i, v) for i, v in closed if v.size]
            for _ in range(max_sweeps):
                sweeps += 1
                if max(mapper(closed_target, closed), default=0.0) <= 0.0:
                    break
            else:
                raise RuntimeError(f'global DP level {n} did not converge in {max_sweeps} '
                                   'sweeps')
            done += vs.size * m * n_e * n_k
            if progress is not None:
                progress(done)
    finally:
        if pool is not None:
            pool.shutdown()
    return GlobalSolution(value=value, policy=policy, iterations=sweeps,
                          switch_entry=j_star, switch_dist=d_sw,
                          reward_open=r_open, reward_closed=r_closed)


def start_decision(inp: GlobalInputs, value: np.ndarray, start) -> tuple:
    """
    Pick the first target from a start position outside every grid.

    max_i' [-rho d(p_start, entry*_i') + gamma V(all ones, i', j*, 0)].

    :return: (value_at_start, target i', entry j*).
    """
    m = inp.shape[0]
    d = np.linalg.norm(inp.entry_positions - np.asarray(start, dtype=float), axis=-1) \
        if inp.start_lengths is None else inp.start_lengths
    j = np.argmin(d, axis=-1)  # (M,)
    dist = d[np.arange(m), j]
    q = -inp.rho * dist + inp.gamma * value[(1 << m) - 1, np.arange(m), j, 0]
    best = int(np.argmax(q))
    return float(q[best]), best, int(j[best])


def bellman_residual(inp: GlobalInputs, value: np.ndarray) -> float:
    """
    Sup-norm of T V - V, computed by a plain full sweep over every state and action.

    Independent of the level ordering used by `solve_global`.
    """
    m, n_e, n_k = inp.shape
    r_open, r_closed, j_star, d_sw = transition_tables(inp)
    worst = 0.0
    kk = np.minimum(np.arange(n_k) + 1, n_k - 1)
    for v in range(1 << m):
        for i in range(m):
            is_open = (v >> i) & 1
            reward = r_open[i] if is_open else r_closed[i]
            q = [inp.gamma * value[v, i]]  # null
            q.append(reward + inp.gamma * value[v, i][:, kk])  # continue
            v2 = v & ~(1 << i)
            for i2 in range(m):
                if i2 != i:
                    q.append(-inp.rho * d_sw[i, :, :, i2]
                             + inp.gamma * value[v2, i2, j_star[i, :, :, i2], 0])
            new = np.max(np.stack(q), axis=0)
            worst = max(worst, float(np.max(np.abs(new - value[v, i]))))
    return worst
