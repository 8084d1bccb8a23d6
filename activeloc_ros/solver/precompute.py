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
from activeloc_ros.solver.memory import (
    budget_bytes, current_rss_bytes, format_size, global_dp_bytes, MemoryBudgetError,
)
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.switch_costs import switch_lengths
from activeloc_ros.solver.trajectories import entry_trajectories
from activeloc_ros.solver.window_dp import (
    check_window, choose_window, DEFAULT_WINDOW, MissionTables, solve_window,
)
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


GLOBAL_MODES = ('exact', 'approx', 'auto')
"""The global planners of precompute: the exact DP, the receding window, or by memory."""


def check_global_mode(mode) -> str:
    """Return `mode` if it is one of GLOBAL_MODES; ValueError naming it otherwise."""
    if not isinstance(mode, str) or mode not in GLOBAL_MODES:
        raise ValueError(f'global mode must be one of {", ".join(GLOBAL_MODES)}, got {mode!r}')
    return mode


def precompute(mission: Mission, progress: Optional[Callable[[str, float], None]] = None,
               workers: Optional[int] = None, *, global_mode: str = 'auto',
               max_memory=None, window: Optional[int] = None) -> Policy:
    """
    Solve a mission into a Policy.

    The global planner: ``'exact'`` solves the exact global DP over all 2^M visitation
    vectors, and fails at once (MemoryBudgetError, before the global solve) when its
    estimated memory (solver.memory) is over the budget; ``'approx'`` solves the receding
    window of solver.window_dp (its first window here, the others online in the DP planner);
    ``'auto'`` (the default) is exact within the budget, approximate beyond it.

    :param progress: optional callback(stage, fraction in [0, 1]).
    :param global_mode: 'exact', 'approx' or 'auto'.
    :param max_memory: the budget: bytes (int) or a size ('4GB', '512MB'); None: half of
        this machine's memory (or of a cgroup or ulimit limit below it).
    :param window: targets of one window (approx; default DEFAULT_WINDOW).
    :raises ValueError: a bad mode, memory size or window size, naming it.
    :raises MemoryBudgetError: 'exact' over the budget, with the estimate and the budget.
    """
    mode = check_global_mode(global_mode)
    budget = budget_bytes(max_memory)
    window = DEFAULT_WINDOW if window is None else check_window(window)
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
    world = World.from_mission(mission)
    memory = exact_memory(m, n_e, horizon + 1, None, world is not None)  # solve_global's threads
    memory['budget_bytes'] = budget
    memory['exact_fits'] = memory['exact_bytes'] <= budget
    if mode == 'auto':
        mode = 'exact' if memory['exact_fits'] else 'approx'
    elif mode == 'exact' and not memory['exact_fits']:
        raise MemoryBudgetError(over_budget_text(m, memory))
    t1 = time.perf_counter()
    report('global', 0.0)
    if mode == 'exact':
        glob, start, extra = _solve_exact(mission, inputs, centres, views[target_local], report,
                                          memory)
    else:
        tables = MissionTables(
            positions=inputs.positions, traces=inputs.traces,
            entry_positions=inputs.entry_positions, centres=centres,
            grid_views=centres[:, None, :] + views[target_local], rho=inputs.rho,
            gamma=inputs.gamma, world=world)
        glob, start, extra = _solve_first_window(mission, tables, window)
        report('global', 1.0)
    t_global = time.perf_counter() - t1
    v_start, first, first_entry = start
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
    arrays.update(extra)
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
            'mode': mode,
            'states': int(glob.value.size),
            'actions': glob.value.shape[1] + 1,
            'iterations': glob.iterations,
            'seconds': t_global,
            'window': int(extra['window_size']),
            'tail': bool(extra['tail_target'] >= 0),
        },
        'memory': memory,
        'value_at_start': v_start,
        'total_seconds': time.perf_counter() - t_start,
    }
    return Policy(mission=mission, arrays=arrays, stats=stats)


def exact_memory(m: int, n_e: int, n_steps: int, workers: Optional[int],
                 obstacles: bool) -> dict:
    """
    Return the exact global DP's estimated memory (bytes) before it is solved.

    ``global_dp_bytes``: what solve_global allocates; ``switch_lengths_bytes``: among
    obstacles, the path-length table and its straight-line twin; ``process_bytes``: what
    this process holds now (resident); ``exact_bytes``: their sum; ``states``.
    """
    est = global_dp_bytes(m, n_e, n_steps, workers, obstacles)
    sources = m * n_e * n_steps + 1
    lengths = 2 * sources * m * n_e * 8 if obstacles else 0
    process = current_rss_bytes()
    return {'states': est.states, 'global_dp_bytes': est.peak, 'switch_lengths_bytes': lengths,
            'process_bytes': process, 'exact_bytes': est.peak + lengths + process}


def over_budget_text(m: int, memory: dict) -> str:
    """Return why an exact solve is refused: its estimate against the budget."""
    return (f'the exact global DP of {m} targets ({memory["states"]:,} states) needs an '
            f'estimated {format_size(memory["exact_bytes"])} (global DP '
            f'{format_size(memory["global_dp_bytes"] + memory["switch_lengths_bytes"])} + '
            f'this process {format_size(memory["process_bytes"])}), over the memory budget '
            f'of {format_size(memory["budget_bytes"])}; use the approximate planner '
            '(global mode approx or auto) or a larger budget (max memory)')


def _solve_exact(mission, inputs, centres, grid_views, report, memory):
    """Solve the exact global DP: (GlobalSolution, start rule, extra arrays)."""
    m, n_e, n_k = inputs.shape
    try:
        inputs = _among_obstacles(inputs, mission, centres, grid_views)
        n_global = (1 << m) * m * n_e * n_k
        glob = solve_global(inputs, progress=lambda done: report('global', done / n_global))
    except MemoryError:
        raise MemoryBudgetError(
            f'the exact global DP of {m} targets ran out of memory (estimated '
            f'{format_size(memory["exact_bytes"])}, budget {format_size(memory["budget_bytes"])}'
            '); use the approximate planner (global mode approx or auto) or a smaller budget'
            ) from None
    start = start_decision(inputs, glob.value, mission.robot.start)
    return glob, start, {
        'global_mode': np.array('exact'),
        'window_size': np.array(m, dtype=np.int64),
        'window_targets': np.arange(m, dtype=np.int64),
        'tail_target': np.array(-1, dtype=np.int64),
    }


def _solve_first_window(mission, tables: MissionTables, window: int):
    """Solve the window from the robot's start: (WindowSolution, start rule, extra arrays)."""
    m = mission.n_targets
    start = np.asarray(mission.robot.start, dtype=float)
    targets, tail = choose_window(tables, range(m), start, window)
    outside = sorted(set(range(m)) - set(targets))
    sol = solve_window(tables, targets, tail, outside, start=start)
    rule = (sol.value_at_start, sol.target_of(sol.start_index), sol.start_entry)
    return sol, rule, {
        'global_mode': np.array('approx'),
        'window_size': np.array(window, dtype=np.int64),
        'window_targets': sol.targets.astype(np.int64),
        'tail_target': np.array(tail, dtype=np.int64),
    }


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
