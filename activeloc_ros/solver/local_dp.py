"""
Local dynamic program of one target (paper eqs. 2-4, README 'How it works').

State (view p, covariance index c); action: move to view a and observe. Layouts used
throughout: values and policies (V, C) indexed [view, covariance]; the covariance
transition `next_cov` (C, A) and its reward `cov_reward` (C, A) indexed [covariance,
action view], because the covariance update does not depend on the current view:

    Q(p, c, a) = G(c, a) - rho D(p, a),   G(c, a) = R_cov(c, a) + gamma V(a, next(c, a)).

The solver orders covariances by the condensation of their transition graph (traces never
increase along an exact KF update, so the graph is almost a DAG), and solves each level
of that order exactly: one pass plus a few sweeps inside levels that hold self-loops or
cycles of equal-trace members.
"""

from dataclasses import dataclass
from typing import List

from activeloc_ros.estimation.kalman import fuse_cov
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.model import CovSpaceConfig, GridConfig, SensorConfig
from activeloc_ros.solver.covspace import CovarianceSet
from activeloc_ros.solver.grid import ViewGrid
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components


class LocalProblem:
    """
    Everything the local DP of one target needs, built from the mission's parameters.

    Attributes: grid (ViewGrid), covset (CovarianceSet), view_cov (V, 2, 2) measurement
    covariance of a target at the grid centre, view_visible (V,), next_cov (C, V),
    cov_reward (C, V) = (1 - rho) sqrt(max(0, tr Sigma - tr Sigma')), rho, gamma.
    """

    def __init__(self, sensor: SensorConfig, grid: GridConfig, cov_space: CovSpaceConfig,
                 rho: float, gamma: float):
        if not 0.0 <= rho <= 1.0:
            raise ValueError(f'rho must be in [0, 1], got {rho}')
        if not 0.0 < gamma < 1.0:
            raise ValueError(f'gamma must be in (0, 1), got {gamma}')
        self.rho = float(rho)
        self.gamma = float(gamma)
        self.stereo = StereoModel(sensor)
        self.grid = ViewGrid(grid)
        centre = np.zeros(2)
        self.view_cov = self.stereo.world_cov(centre, self.grid.offsets, self.grid.headings)
        self.view_visible = self.stereo.visible(centre, self.grid.offsets, self.grid.headings)
        if not np.any(self.view_visible):
            raise ValueError('no view of the grid can see its centre: check the sensor '
                             'range (min_disparity_px) against grid.radius_m')
        traces = np.trace(self.view_cov, axis1=1, axis2=2)
        beta = float(np.max(traces[self.view_visible]))  # eq. 6
        self.covset = CovarianceSet(cov_space, beta)
        self.next_cov = self._transitions()
        tr = self.covset.traces
        gain = np.sqrt(np.maximum(0.0, tr[:, None] - tr[self.next_cov]))
        self.cov_reward = (1.0 - self.rho) * gain  # eq. 3, uncertainty part

    def _transitions(self) -> np.ndarray:
        cs, n_v = self.covset, self.grid.n_views
        nxt = np.zeros((cs.size, n_v), dtype=np.int64)
        fused = fuse_cov(cs.matrices[1:, None], self.view_cov[None])
        nxt[1:] = cs.project(fused)  # eq. 2b
        # A view that cannot see the target yields no measurement: covariance unchanged.
        nxt[:, ~self.view_visible] = np.arange(cs.size)[:, None]
        nxt[0] = 0  # the zero matrix is absorbing
        return nxt

    @property
    def n_views(self) -> int:
        """Return the number of views V."""
        return self.grid.n_views

    @property
    def n_cov(self) -> int:
        """Return the number of covariance members C."""
        return self.covset.size

    def q_values(self, value: np.ndarray, cov_idx) -> np.ndarray:
        """
        Compute Q(p, c, a) for covariances `cov_idx` (n,), as (n, V_p, V_a).

        :param value: (V, C) state values.
        """
        cov_idx = np.atleast_1d(cov_idx)
        nxt = self.next_cov[cov_idx]
        g = self.cov_reward[cov_idx] + self.gamma * value[np.arange(self.n_views), nxt]
        return g[:, None, :] - self.rho * self.grid.dist[None]


@dataclass
class LocalSolution:
    """Values and policy (V, C); iterations = Bellman sweeps summed over levels."""

    value: np.ndarray
    policy: np.ndarray
    iterations: int
    levels: int


def _condensation_levels(next_cov: np.ndarray) -> List[np.ndarray]:
    """
    Group covariance indices so that each group depends only on earlier groups and itself.

    Strongly connected components of the transition graph (self-loops removed), layered by
    the longest path to a sink of the condensation.
    """
    n = next_cov.shape[0]
    rows = np.repeat(np.arange(n), next_cov.shape[1])
    cols = next_cov.ravel()
    keep = rows != cols
    graph = csr_matrix((np.ones(int(keep.sum())), (rows[keep], cols[keep])), shape=(n, n))
    n_comp, label = connected_components(graph, directed=True, connection='strong')
    key = np.unique(label[rows[keep]] * n_comp + label[cols[keep]])
    edges = np.stack([key // n_comp, key % n_comp], 1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    # Longest path to a sink of the (acyclic) condensation, by relaxation over its edges:
    # at most (number of levels + 1) vectorised passes.
    level = np.zeros(n_comp, dtype=np.int64)
    for _ in range(n_comp + 1):
        new = np.zeros(n_comp, dtype=np.int64)
        np.maximum.at(new, edges[:, 0], level[edges[:, 1]] + 1)
        if np.array_equal(new, level):
            break
        level = new
    else:
        raise RuntimeError('covariance condensation is not acyclic (internal error)')
    node_level = level[label]
    order = np.argsort(node_level, kind='stable')
    bounds = np.searchsorted(node_level[order], np.arange(node_level.max() + 2))
    return [order[bounds[k]:bounds[k + 1]] for k in range(len(bounds) - 1)
            if bounds[k + 1] > bounds[k]]


def solve_local(problem: LocalProblem, tol: float = 1e-12,
                max_sweeps: int = 100000) -> LocalSolution:
    """
    Solve the local DP to its fixed point and extract the optimal policy.

    Levels are solved in order. Within a level, actions that leave it see final values,
    so their best value b(p, c) is computed once; the few actions that stay in the level
    (self-loops, cycles of equal-trace members) are swept sparsely until no value moves by
    more than `tol`. The policy is the lowest action index among exact ties.
    """
    n_v, n_c = problem.n_views, problem.n_cov
    gamma, rho, dist = problem.gamma, problem.rho, problem.grid.dist
    value = np.zeros((n_v, n_c))
    policy = np.zeros((n_v, n_c), dtype=np.int64)
    levels = _condensation_levels(problem.next_cov)
    sweeps = 0
    views = np.arange(n_v)
    for cols in levels:
        nxt = problem.next_cov[cols]
        inside = np.isin(nxt, cols)
        g = problem.cov_reward[cols] + gamma * value[views, nxt]  # G(c, a)
        q = g[:, None, :] - rho * dist[None]  # Q(p, c, a) = G(c, a) - rho D(p, a)
        if not inside.any():
            best = q.argmax(axis=2)
            policy[:, cols] = best.T
            value[:, cols] = np.take_along_axis(q, best[..., None], 2)[..., 0].T
            sweeps += 1
            continue
        q[np.broadcast_to(inside[:, None, :], q.shape)] = -np.inf
        # b(p, c) from the actions that leave the level; staying forever never loses, so
        # V >= 0 and max(b, 0) is a lower bound from which the sweeps rise monotonically.
        value[:, cols] = np.maximum(q.max(axis=2).T, 0.0)
        sweeps += 1
        # Sparse sweeps over the in-level actions only, grouped by their column.
        pc, pa = np.nonzero(inside)  # sorted by pc
        col_of = cols[pc]
        tgt = nxt[pc, pa]
        seg = np.flatnonzero(np.r_[True, pc[1:] != pc[:-1]])
        seg_cols = col_of[seg]
        reward = problem.cov_reward[col_of, pa]
        move = rho * dist[:, pa]  # (V_p, K)
        for _ in range(max_sweeps):
            sweeps += 1
            contrib = (reward + gamma * value[pa, tgt])[None, :] - move
            cand = np.maximum.reduceat(contrib, seg, axis=1)
            new = np.maximum(value[:, seg_cols], cand)
            change = float(np.max(new - value[:, seg_cols]))
            value[:, seg_cols] = new
            if change <= tol:
                break
        else:
            raise RuntimeError(f'local DP level did not converge in {max_sweeps} sweeps')
        policy[:, cols] = problem.q_values(value, cols).argmax(axis=2).T
    return LocalSolution(value=value, policy=policy, iterations=sweeps, levels=len(levels))


def bellman_residual(problem: LocalProblem, value: np.ndarray) -> float:
    """Return the sup-norm of T V - V over all local states."""
    worst = 0.0
    for start in range(0, problem.n_cov, 256):
        cols = np.arange(start, min(start + 256, problem.n_cov))
        new = problem.q_values(value, cols).max(axis=2).T
        worst = max(worst, float(np.max(np.abs(new - value[:, cols]))))
    return worst
