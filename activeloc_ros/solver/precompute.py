"""
Offline solve of a mission: local DPs, local trajectories, global DP.

One local problem serves every target that shares its grid (and the single sensor);
targets with their own grid get their own local solve, run in parallel processes when
there are several.
"""

from concurrent.futures import ProcessPoolExecutor
import dataclasses
import os
import time
from typing import Callable, List, Optional

from activeloc_ros.mission.model import GridConfig, Mission
from activeloc_ros.solver.global_dp import GlobalInputs, solve_global, start_decision
from activeloc_ros.solver.local_dp import LocalProblem, LocalSolution, solve_local
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.switch_costs import switch_lengths
from activeloc_ros.solver.trajectories import entry_trajectories
from activeloc_ros.world.world import World
import numpy as np


def local_problem(mission: Mission, grid: GridConfig) -> LocalProblem:
    """Build the local problem of one grid with the mission's sensor and parameters."""
    return LocalProblem(mission.sensor, grid, mission.cov_space, mission.planner.rho,
                        mission.planner.gamma_local)


def _solve_one(args):
    mission, grid = args
    t0 = time.perf_counter()
    problem = local_problem(mission, grid)
    solution = solve_local(problem)
    return problem, solution, time.perf_counter() - t0


def solve_locals(mission: Mission, grids: List[GridConfig], workers: Optional[int] = None):
    """Solve each distinct local problem; several run in parallel processes."""
    jobs = [(mission, g) for g in grids]
    if len(jobs) == 1:
        return [_solve_one(jobs[0])]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_solve_one, jobs))


def precompute(mission: Mission, progress: Optional[Callable[[str, float], None]] = None,
               workers: Optional[int] = None) -> Policy:
    """
    Solve a mission into a Policy.

    :param progress: optional callback(stage, fraction in [0, 1]).
    """
    t_start = time.perf_counter()
    report = progress or (lambda stage, frac: None)
    m = mission.n_targets
    grids: List[GridConfig] = []
    target_local = np.zeros(m, dtype=np.int64)
    for i in range(m):
        g = mission.target_grid(i)
        if g not in grids:
            grids.append(g)
        target_local[i] = grids.index(g)
    report('local', 0.0)
    solved = solve_locals(mission, grids, workers)
    report('local', 1.0)
    t_local = time.perf_counter() - t_start
    problems = [s[0] for s in solved]
    solutions: List[LocalSolution] = [s[1] for s in solved]
    entry_views = problems[0].grid.entry
    n_e = entry_views.size
    centres = np.array([t.prior_mean for t in mission.targets], dtype=float)
    runs, steps, entry_cov = [], [], np.zeros(m, dtype=np.int64)
    for i, t in enumerate(mission.targets):
        g = target_local[i]
        entry_cov[i] = int(problems[g].covset.project(t.prior_cov))
        tr = entry_trajectories(solutions[g].policy, problems[g].next_cov, entry_views,
                                entry_cov[i])
        runs.append(tr)
        steps.append(tr.steps)
    horizon = max(int(s.max()) for s in steps)
    traj_view = np.empty((m, n_e, horizon + 1), dtype=np.int64)
    traj_cov = np.empty((m, n_e, horizon + 1), dtype=np.int64)
    for i, tr in enumerate(runs):
        # Each target's runs already end in their fixed point: extend it to the common K.
        extra = ((0, 0), (0, horizon + 1 - tr.view.shape[1]))
        traj_view[i] = np.pad(tr.view, extra, mode='edge')
        traj_cov[i] = np.pad(tr.cov, extra, mode='edge')
    views = np.stack([p.grid.offsets for p in problems])
    covs = np.stack([p.covset.matrices for p in problems])
    traces = np.stack([p.covset.traces for p in problems])
    positions = centres[:, None, None, :] + views[target_local[:, None, None], traj_view]
    inputs = GlobalInputs(
        positions=positions,
        traces=traces[target_local[:, None, None], traj_cov],
        entry_positions=centres[:, None, :] + views[target_local][:, entry_views],
        rho=mission.planner.rho, gamma=mission.planner.gamma_global)
    inputs = _among_obstacles(inputs, mission, centres, views[target_local])
    t1 = time.perf_counter()
    n_global = (1 << m) * m * n_e * (horizon + 1)
    report('global', 0.0)
    glob = solve_global(inputs, progress=lambda done: report('global', done / n_global))
    t_global = time.perf_counter() - t1
    v_start, first, first_entry = start_decision(inputs, glob.value, mission.robot.start)
    arrays = {
        'views': views,
        'covariances': covs,
        'local_beta': np.array([p.covset.beta for p in problems]),
        'local_value': np.stack([s.value for s in solutions]),
        'local_policy': np.stack([s.policy for s in solutions]).astype(np.int32),
        'local_next_cov': np.stack([p.next_cov for p in problems]).astype(np.int32),
        'entry_views': entry_views.astype(np.int64),
        'target_local': target_local,
        'target_centers': centres,
        'entry_cov': entry_cov,
        'trajectory_view': traj_view,
        'trajectory_cov': traj_cov,
        'trajectory_steps': np.stack(steps),
        'global_value': glob.value,
        'global_policy': glob.policy,
        'value_at_start': np.array(v_start),
        'start_target': np.array(first, dtype=np.int64),
        'start_entry': np.array(first_entry, dtype=np.int64),
    }
    stats = {
        'targets': m,
        'local': {
            'problems': len(problems),
            'views': problems[0].n_views,
            'covariances': problems[0].n_cov,
            'states': problems[0].n_views * problems[0].n_cov,
            'actions': problems[0].n_views,
            'iterations': max(s.iterations for s in solutions),
            'seconds': t_local,
            'K': [int(s.max()) for s in steps],
        },
        'global': {
            'states': n_global,
            'actions': m + 1,
            'iterations': glob.iterations,
            'seconds': t_global,
        },
        'value_at_start': v_start,
        'total_seconds': time.perf_counter() - t_start,
    }
    return Policy(mission=mission, arrays=arrays, stats=stats)


def _among_obstacles(inputs: GlobalInputs, mission: Mission, centres, grid_views):
    """Return inputs with the switch and start lengths of the mission's map (if any)."""
    world = World.from_mission(mission)
    if world is None:
        return inputs
    sources = np.concatenate([inputs.positions.reshape(-1, 2), mission.robot.start[None]])
    lengths, _ = switch_lengths(world, sources, inputs.entry_positions, centres,
                                centres[:, None, :] + grid_views)
    m, n_e, n_k = inputs.shape
    return dataclasses.replace(inputs, switch_lengths=lengths[:-1].reshape(m, n_e, n_k, m, n_e),
                               start_lengths=lengths[-1])


def global_inputs(policy: Policy) -> GlobalInputs:
    """Rebuild the global DP inputs from a policy's arrays (for checks and the planner)."""
    a = policy.arrays
    tl = a['target_local']
    centres = a['target_centers']
    views = a['views']
    covs = a['covariances']
    traces = np.trace(covs, axis1=-2, axis2=-1)
    inputs = GlobalInputs(
        positions=centres[:, None, None, :] + views[tl[:, None, None], a['trajectory_view']],
        traces=traces[tl[:, None, None], a['trajectory_cov']],
        entry_positions=centres[:, None, :] + views[tl][:, a['entry_views']],
        rho=policy.mission.planner.rho, gamma=policy.mission.planner.gamma_global)
    return _among_obstacles(inputs, policy.mission, centres, views[tl])
