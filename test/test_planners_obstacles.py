"""
Planners among obstacles, against brute force written out here.

A small mission with a wall: the DP's action is checked against every view scored by hand
(allowed by the exact segment reference of segment_reference.py, travel by a plain heapq
Dijkstra over the cells, Q = G - rho L from the policy's tables in a plain loop); the global
DP's switch lengths against the same Dijkstra; the baselines never choose a view the
reference forbids.
"""

import math

from activeloc_ros.mission.config import load_mission_text
from activeloc_ros.planners.baselines import GreedyPlanner, NearestFirstPlanner, RandomPlanner
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver.grid import ViewGrid
from activeloc_ros.solver.precompute import precompute
from activeloc_ros.solver.switch_costs import switch_lengths
from activeloc_ros.world.world import World
import numpy as np
from PIL import Image
import pytest
from segment_reference import cell_of, inflate, read_trinary_map, segment_touches
from test_grid_paths import reference_lengths

RESOLUTION = 0.5
ORIGIN = (-10.0, -10.0)
SHAPE = (40, 40)  # rows, columns: the square [-10, 10] x [-10, 10]


def wall_grid():
    """Return the obstacles (rows, columns): a wall west of the target, a pillar north."""
    grid = np.zeros(SHAPE, dtype=bool)
    grid[8:32, 14:16] = True  # x in [-3, -2], y in [-6, 6]
    grid[26:29, 22:25] = True  # x in [1, 2.5], y in [3, 4.5]
    return grid


def write_mission(folder, grid=None, targets=((0.0, 0.0),), start=(-8.0, 0.0)):
    """Write a map and a mission using it; return the mission."""
    grid = wall_grid() if grid is None else grid
    pixels = np.where(grid, 0, 254).astype(np.uint8)[::-1]
    Image.fromarray(pixels, mode='L').save(folder / 'wall.pgm')
    (folder / 'wall.yaml').write_text(
        f'image: wall.pgm\nresolution: {RESOLUTION}\norigin: [{ORIGIN[0]}, {ORIGIN[1]}, 0.0]\n'
        'negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.25\n', encoding='utf-8')
    lines = [f'  - name: t{i}\n    prior_mean: [{x}, {y}]\n'
             '    prior_cov: [[0.25, 0.0], [0.0, 0.25]]\n' for i, (x, y) in enumerate(targets)]
    text = (
        'name: wall\n'
        'grid: {radius_m: 6.0, rings: 3, bearings: 8}\n'
        'covariance_space: {n_lambda: 4, n_alpha: 3, n_theta: 4}\n'
        'planner: {rho: 0.01}\n'
        f'robot: {{start: [{start[0]}, {start[1]}]}}\n'
        'map: {file: wall.yaml, robot_radius_m: 0.5}\n'
        'targets:\n' + ''.join(lines))
    path = folder / 'wall_mission.yaml'
    path.write_text(text, encoding='utf-8')
    return load_mission_text(text, str(path))


def reference(mission):
    """Return the map as the reference reads it: obstacles, inflated cells, free grid."""
    ref = read_trinary_map(mission.map.path)
    inflated = inflate(ref['cells'], ref['shape'], mission.map.robot_radius_m,
                       ref['resolution'])
    free = np.ones(ref['shape'], dtype=bool)
    for r, c in inflated:
        free[r, c] = False
    return ref, inflated, free


def reference_allowed(ref, inflated, estimate, views):
    """Return, per view, standable and in sight of the estimate, by the exact reference."""
    out = []
    for v in views:
        stand = not segment_touches(inflated, v, v, ref['resolution'], ref['origin'],
                                    shape=ref['shape'])
        sight = not segment_touches(ref['cells'], v, estimate, ref['resolution'],
                                    ref['origin'], shape=ref['shape'],
                                    spared=cell_of(estimate, ref['resolution'],
                                                   ref['origin']))
        out.append(stand and sight)
    return np.array(out)


def reference_travel(free, start, goals):
    """Return path lengths (m) by the heapq Dijkstra, through the cells' centres."""
    start_cell = cell_of(start, RESOLUTION, ORIGIN)
    dist = reference_lengths(free, start_cell) * RESOLUTION
    out = []
    for g in goals:
        cell = cell_of(g, RESOLUTION, ORIGIN)
        if not free[cell]:
            out.append(math.inf)
            continue
        if cell == start_cell:
            out.append(float(np.linalg.norm(np.subtract(g, start))))
            continue
        centre_s = np.array(ORIGIN) + (np.array(start_cell[::-1]) + 0.5) * RESOLUTION
        centre_g = np.array(ORIGIN) + (np.array(cell[::-1]) + 0.5) * RESOLUTION
        out.append(float(np.linalg.norm(start - centre_s) + dist[cell]
                         + np.linalg.norm(g - centre_g)))
    return np.array(out)


@pytest.fixture(scope='module')
def wall_mission(tmp_path_factory):
    folder = tmp_path_factory.mktemp('wall')
    mission = write_mission(folder)
    return mission, precompute(mission, workers=1)


def test_the_dp_takes_the_best_allowed_action_by_its_q_value(wall_mission):
    mission, policy = wall_mission
    ref, inflated, free = reference(mission)
    a = policy.arrays
    rho, gamma = mission.planner.rho, mission.planner.gamma_local
    traces = np.trace(a['covariances'][0], axis1=1, axis2=2)
    for estimate, start in (((0.0, 0.0), (-8.0, 0.0)), ((0.4, -0.3), (-7.0, 5.0)),
                            ((0.1, 0.3), (7.0, 7.0))):
        planner = DPPlanner(policy)
        planner.world = World.from_mission(mission)
        x = np.array(estimate)
        P = np.array(mission.targets[0].prior_cov)
        action = planner.next_action(np.array(start), [(x, P)])
        views = x + a['views'][0]
        allowed = reference_allowed(ref, inflated, tuple(x), [tuple(v) for v in views])
        assert 0 < allowed.sum() < len(views)  # the wall really forbids some views
        travel = reference_travel(free, np.array(start), views)
        c = int(planner.locals[0].covset.project(P))
        q = []
        for k in range(len(views)):
            nxt = a['local_next_cov'][0][c, k]
            g = (1 - rho) * math.sqrt(max(0.0, traces[c] - traces[nxt])) \
                + gamma * a['local_value'][0][k, nxt]
            q.append(g - rho * travel[k] if allowed[k] else -math.inf)
        best = int(np.argmax(q))
        assert action.view == best, (estimate, start, action.view, best, q)
        np.testing.assert_allclose(action.position, views[best])


def test_a_view_found_unreachable_is_not_asked_again(wall_mission):
    mission, policy = wall_mission
    planner = DPPlanner(policy)
    planner.world = World.from_mission(mission)
    x, P = np.zeros(2), np.array(mission.targets[0].prior_cov)
    first = planner.next_action(np.array([-8.0, 0.0]), [(x, P)])
    planner.report_unreachable()
    second = planner.next_action(np.array([-8.0, 0.0]), [(x, P)])
    assert second is not None and second.view != first.view
    assert planner.targets[0].misses == 0  # nothing was observed


def test_switch_lengths_are_the_plain_dijkstra(wall_mission):
    mission, _ = wall_mission
    ref, inflated, free = reference(mission)
    world = World.from_mission(mission)
    grid = ViewGrid(mission.grid)
    centre = np.array(mission.targets[0].prior_mean)
    entries = (centre + grid.offsets[grid.entry])[None]
    sources = np.array([[-8.0, 0.0], [-8.0, 8.0], [6.0, -6.0]])
    lengths, allowed = switch_lengths(world, sources, entries, centre[None],
                                      (centre + grid.offsets)[None])
    want = reference_allowed(ref, inflated, tuple(centre), [tuple(e) for e in entries[0]])
    np.testing.assert_array_equal(allowed[0], want)
    for s, row in zip(sources, lengths[:, 0]):
        expected = np.where(want, reference_travel(free, s, entries[0]), np.inf)
        np.testing.assert_allclose(row, expected, rtol=1e-12)


def test_a_target_with_no_allowed_entry_is_entered_at_its_nearest_allowed_view(tmp_path):
    grid = np.zeros(SHAPE, dtype=bool)
    # A box around the target, 4.5 m across, open to the east: the outer ring (6 m) is
    # outside, and only its east side could see in, through the opening.
    grid[15:25, 15:16] = grid[15:16, 15:25] = grid[24:25, 15:25] = True
    grid[15:25, 28:30] = True  # and a wall beyond the opening
    mission = write_mission(tmp_path, grid, start=(-8.0, -8.0))
    ref, inflated, free = reference(mission)
    world = World.from_mission(mission)
    mg = ViewGrid(mission.grid)
    centre = np.zeros(2)
    entries = (centre + mg.offsets[mg.entry])[None]
    views = centre + mg.offsets
    want = reference_allowed(ref, inflated, (0.0, 0.0), [tuple(v) for v in views])
    assert not want[mg.entry].any() and want.any()
    start = np.array([-8.0, -8.0])
    lengths, allowed = switch_lengths(world, start[None], entries, centre[None], views[None])
    assert not allowed.any()
    nearest = np.min(reference_travel(free, start, views[want]))
    # from the nearest allowed view's cell centre: within half a cell's diagonal
    assert np.all(np.abs(lengths[0, 0] - nearest) <= RESOLUTION * math.sqrt(0.5) + 1e-9)


@pytest.mark.parametrize('make', [
    lambda m: GreedyPlanner(m), lambda m: NearestFirstPlanner(m),
    lambda m: RandomPlanner(m, seed=3)], ids=['greedy', 'nearest', 'random'])
def test_the_baselines_take_only_allowed_views(wall_mission, make):
    mission, _ = wall_mission
    ref, inflated, _ = reference(mission)
    planner = make(mission)
    planner.world = World.from_mission(mission)
    x, P = np.array([0.2, 0.1]), np.array(mission.targets[0].prior_cov)
    position = np.array([-8.0, 0.0])
    for _ in range(6):
        action = planner.next_action(position, [(x, P)])
        if action is None:
            break
        assert reference_allowed(ref, inflated, tuple(x), [tuple(action.position)])[0]
        planner.report(True)
        position = action.position
        P = P * 0.7
