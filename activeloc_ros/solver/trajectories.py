"""
Local optimal trajectories from every entry view (paper eq. 12, Prop. 4.1).

From entry j with the projected prior, follow the local policy until the state repeats;
K_ij is the number of steps to that fixed point. Trajectories are padded with their fixed
point to K = max K_ij so they stack into arrays (M, E, K + 1).
"""

from dataclasses import dataclass

import numpy as np


class TrajectoryCycleError(RuntimeError):
    """The local policy enters a cycle of length > 1 instead of a fixed point."""


@dataclass
class LocalTrajectories:
    """view and cov (E, K + 1) state indices, steps (E,) = K_ij."""

    view: np.ndarray
    cov: np.ndarray
    steps: np.ndarray


def follow_policy(policy: np.ndarray, next_cov: np.ndarray, view: int, cov: int,
                  max_steps: int = 100000):
    """
    Follow the local policy from (view, cov) to its fixed point.

    :param policy: (V, C) action view per state.
    :param next_cov: (C, V) covariance transition.
    :return: list of (view, cov) states, the last one being the fixed point.
    """
    states = [(int(view), int(cov))]
    seen = {states[0]: 0}
    for _ in range(max_steps):
        p, c = states[-1]
        a = int(policy[p, c])
        nxt = (a, int(next_cov[c, a]))
        if nxt == (p, c):
            return states
        if nxt in seen:
            loop = states[seen[nxt]:]
            raise TrajectoryCycleError(
                f'local policy cycles through {len(loop)} states from entry view {view}: '
                f'(view, cov) = {loop[:6]}{"..." if len(loop) > 6 else ""}')
        seen[nxt] = len(states)
        states.append(nxt)
    raise TrajectoryCycleError(f'no fixed point within {max_steps} steps from view {view}')


def entry_trajectories(policy, next_cov, entry_views, entry_cov: int) -> LocalTrajectories:
    """Trajectories from every entry view (E,) with covariance index `entry_cov`."""
    runs = [follow_policy(policy, next_cov, v, entry_cov) for v in entry_views]
    steps = np.array([len(r) - 1 for r in runs], dtype=np.int64)
    return pad_trajectories(runs, int(steps.max()), steps)


def pad_trajectories(runs, horizon: int, steps) -> LocalTrajectories:
    """Pad runs (lists of (view, cov)) with their last state to horizon + 1 entries."""
    n = len(runs)
    view = np.empty((n, horizon + 1), dtype=np.int64)
    cov = np.empty((n, horizon + 1), dtype=np.int64)
    for j, run in enumerate(runs):
        arr = np.array(run + [run[-1]] * (horizon + 1 - len(run)), dtype=np.int64)
        view[j], cov[j] = arr[:, 0], arr[:, 1]
    return LocalTrajectories(view=view, cov=cov, steps=np.asarray(steps, dtype=np.int64))
