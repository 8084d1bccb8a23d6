"""
Tests of the grid paths against a plain Dijkstra written here and against known geometry.

The reference walks the 8 neighbours of a cell with heapq (a diagonal only between two free
side cells); the waypoints are checked with the exact segment test of test_occupancy (every
segment against every inflated cell's closed square), not with the library's own.
"""

import heapq
import math

from activeloc_ros.world import paths as paths_module
from activeloc_ros.world.occupancy import OccupancyMap
from activeloc_ros.world.paths import GridPaths
import numpy as np
import pytest
from test_occupancy import expected_blocked
from test_occupancy import ORIGIN
from test_occupancy import random_grid
from test_occupancy import RESOLUTION
from test_occupancy import to_world

SQRT2 = math.sqrt(2.0)


def reference_lengths(free, source):
    """Return the 8-connected path lengths in cells (H, W) from a source cell; inf: none."""
    height, width = free.shape
    dist = np.full(free.shape, np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr, dc) == (0, 0) or not (0 <= rr < height and 0 <= cc < width):
                    continue
                if not free[rr, cc] or (dr and dc and not (free[rr, c] and free[r, cc])):
                    continue
                nd = d + (SQRT2 if dr and dc else 1.0)
                if nd < dist[rr, cc]:
                    dist[rr, cc] = nd
                    heapq.heappush(heap, (nd, (rr, cc)))
    return dist


def random_free_points(rng, occupancy, n):
    """Return n world points where the robot may stand, drawn uniformly over the map."""
    height, width = occupancy.shape
    out = []
    while len(out) < n:
        g = rng.uniform(0.0, [width, height], (4 * n, 2))
        points = to_world(g)
        out.extend(points[occupancy.free(points)])
    return np.array(out[:n])


def polyline_length(points):
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=-1)))


# --- lengths ----------------------------------------------------------------------------
@pytest.mark.parametrize('seed, radius', [(0, 0.0), (1, 0.0), (2, 0.5), (3, 0.3)])
def test_lengths_are_a_plain_dijkstra_over_the_cells(seed, radius):
    rng = np.random.default_rng(seed)
    obstacles = random_grid(rng, (9, 12), 0.2)
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN, robot_radius_m=radius)
    paths = GridPaths(occupancy)
    free = ~occupancy.inflated
    cells = np.argwhere(free)
    centres = to_world(cells[:, ::-1] + 0.5)
    for source in cells[rng.choice(len(cells), 4, replace=False)]:
        expected = reference_lengths(free, tuple(source))[tuple(cells.T)] * RESOLUTION
        got = paths.lengths(to_world(source[::-1] + 0.5), centres)
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0.0)
    # Points off their cells' centres add the way to and from the centres.
    points = random_free_points(rng, occupancy, 12)
    for a, b in zip(points[:6], points[6:]):
        ga, gb = (np.floor((p - np.array(ORIGIN[:2])) / RESOLUTION) for p in (a, b))
        cell_a, cell_b = (int(ga[1]), int(ga[0])), (int(gb[1]), int(gb[0]))
        if cell_a == cell_b:
            expected = np.linalg.norm(a - b)
        else:
            expected = (np.linalg.norm(a - to_world(ga + 0.5))
                        + reference_lengths(free, cell_a)[cell_b] * RESOLUTION
                        + np.linalg.norm(b - to_world(gb + 0.5)))
        assert paths.length(a, b) == pytest.approx(expected, rel=1e-12)


def test_the_detour_around_an_l_shaped_wall():
    # A 20 m x 20 m map of 1 m cells: a wall up column 10 (rows 0..14) and a foot along row 14
    # (columns 10..14). No corner may be cut at the wall's end cells (14, 10) and (14, 14).
    obstacles = np.zeros((20, 20), dtype=bool)
    obstacles[0:15, 10] = True
    obstacles[14, 10:15] = True
    paths = GridPaths(OccupancyMap(obstacles, 1.0))
    start = [5.5, 5.5]
    # Into the pocket under the foot, cell (5, 12): up to (15, 9) [6 + 4 sqrt 2], along row 15
    # to column 15 [6], down to (13, 15) [2] (the foot's corner cannot be cut), then to
    # (5, 12) [5 + 3 sqrt 2].
    assert paths.length(start, [12.5, 5.5]) == pytest.approx(19.0 + 7.0 * SQRT2, rel=1e-12)
    # Beyond the foot, cell (5, 15): up to (15, 9), along row 15 to column 15, then down 10.
    assert paths.length(start, [15.5, 5.5]) == pytest.approx(22.0 + 4.0 * SQRT2, rel=1e-12)
    # Left of the wall nothing is in the way: the octile distance.
    assert paths.length(start, [1.5, 12.5]) == pytest.approx(3.0 + 4.0 * SQRT2, rel=1e-12)
    free = ~obstacles
    assert reference_lengths(free, (5, 5))[5, 12] == pytest.approx(19.0 + 7.0 * SQRT2)
    route = paths.waypoints(start, [12.5, 5.5])
    assert polyline_length(route) < 19.0 + 7.0 * SQRT2
    for p, q in zip(route[:-1], route[1:]):
        assert not expected_blocked(obstacles, p, q), (p, q)


def test_no_corner_is_cut_between_two_occupied_cells():
    obstacles = np.ones((6, 6), dtype=bool)
    obstacles[2, 2] = obstacles[3, 3] = False  # only a corner joins them
    paths = GridPaths(OccupancyMap(obstacles, 1.0))
    assert paths.length([2.5, 2.5], [3.5, 3.5]) == math.inf
    assert paths.waypoints([2.5, 2.5], [3.5, 3.5]) is None
    obstacles[2, 3] = False  # one side cell free: round the corner, 2 cells, not sqrt 2
    paths = GridPaths(OccupancyMap(obstacles, 1.0))
    assert paths.length([2.5, 2.5], [3.5, 3.5]) == pytest.approx(2.0, rel=1e-12)


def test_unreachable_and_not_free_ends_are_inf():
    obstacles = np.zeros((10, 10), dtype=bool)
    obstacles[2:7, 2] = obstacles[2:7, 6] = obstacles[2, 2:7] = obstacles[6, 2:7] = True
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    paths = GridPaths(occupancy)
    outside, enclosed, wall = to_world([0.5, 0.5]), to_world([4.5, 4.5]), to_world([2.5, 4.5])
    beyond = to_world([-1.0, 4.0])
    got = paths.lengths(outside, [enclosed, wall, beyond, to_world([9.5, 9.5])])
    assert got[:3].tolist() == [math.inf] * 3 and np.isfinite(got[3])
    assert paths.lengths(wall, [outside, enclosed]).tolist() == [math.inf, math.inf]
    assert paths.waypoints(outside, enclosed) is None
    assert paths.waypoints(beyond, outside) is None
    assert paths.length_matrix([outside, enclosed, wall])[0].tolist() == [0.0, math.inf,
                                                                          math.inf]


def test_one_cell_is_the_straight_line():
    paths = GridPaths(OccupancyMap(np.zeros((4, 4), dtype=bool), 1.0))
    a, b = np.array([1.1, 1.2]), np.array([1.9, 1.7])
    assert paths.length(a, b) == pytest.approx(np.linalg.norm(a - b), rel=1e-15)
    np.testing.assert_array_equal(paths.waypoints(a, b), [a, b])


@pytest.mark.parametrize('seed', range(3))
def test_lengths_are_symmetric_and_never_below_the_straight_line(seed):
    rng = np.random.default_rng(20 + seed)
    occupancy = OccupancyMap(random_grid(rng, (14, 16), 0.15), RESOLUTION, ORIGIN,
                             robot_radius_m=0.25)
    paths = GridPaths(occupancy)
    points = random_free_points(rng, occupancy, 25)
    matrix = paths.length_matrix(points)
    straight = np.linalg.norm(points[:, None] - points[None], axis=-1)
    finite = np.isfinite(matrix)
    assert finite.sum() > len(points)  # some pairs are connected
    assert np.all(matrix[finite] >= straight[finite] * (1.0 - 1e-12))
    np.testing.assert_array_equal(matrix, matrix.T)
    np.testing.assert_array_equal(np.diag(matrix), 0.0)
    for i in range(len(points)):
        np.testing.assert_allclose(paths.lengths(points[i], points), matrix[i], rtol=1e-12)


def test_the_length_matrix_batches_its_dijkstras(monkeypatch):
    rng = np.random.default_rng(8)
    occupancy = OccupancyMap(random_grid(rng, (10, 10), 0.1), RESOLUTION, ORIGIN)
    paths = GridPaths(occupancy)
    points = random_free_points(rng, occupancy, 12)
    whole = paths.length_matrix(points)
    monkeypatch.setattr(paths_module, '_MATRIX_BATCH_FLOATS', 1)  # one source per run
    np.testing.assert_array_equal(paths.length_matrix(points), whole)


# --- the cache ----------------------------------------------------------------------------
def test_one_dijkstra_per_source_cell_while_cached(monkeypatch):
    runs = []
    dijkstra = paths_module.csgraph.dijkstra

    def counting(*args, **kwargs):
        runs.append(kwargs.get('indices'))
        return dijkstra(*args, **kwargs)

    monkeypatch.setattr(paths_module.csgraph, 'dijkstra', counting)
    occupancy = OccupancyMap(np.zeros((10, 10), dtype=bool), 1.0)
    paths = GridPaths(occupancy, cache_size=2)
    targets = random_free_points(np.random.default_rng(1), occupancy, 50)
    a1, a2, centre = np.array([3.2, 3.3]), np.array([3.7, 3.9]), np.array([3.5, 3.5])
    first = paths.lengths(a1, targets)
    second = paths.lengths(a2, targets)
    assert len(runs) == 1  # both sources lie in cell (3, 3): one tree
    elsewhere = np.any(np.floor(targets) != 3.0, axis=-1)
    np.testing.assert_allclose(second[elsewhere], first[elsewhere]
                               - np.linalg.norm(a1 - centre) + np.linalg.norm(a2 - centre),
                               rtol=1e-12)
    paths.waypoints([3.5, 3.5], [8.5, 1.5])
    paths.length([6.5, 6.5], [1.5, 1.5])
    assert len(runs) == 2
    paths.length([1.5, 8.5], [1.5, 1.5])  # a third source evicts the least recently used
    paths.length([6.5, 6.5], [2.5, 2.5])
    assert len(runs) == 3
    paths.length([3.5, 3.5], [2.5, 2.5])
    assert len(runs) == 4


def test_a_prepared_source_is_read_from_the_cache(monkeypatch):
    rng = np.random.default_rng(11)
    occupancy = OccupancyMap(random_grid(rng, (12, 12), 0.2), RESOLUTION, ORIGIN)
    free = ~occupancy.inflated
    source, other = random_free_points(rng, occupancy, 2)
    targets = random_free_points(rng, occupancy, 40)
    expected = GridPaths(occupancy).lengths(source, targets)
    paths = GridPaths(occupancy)
    assert paths.prepare(source)
    assert not paths.prepare(to_world(np.argwhere(~free)[0][::-1] + 0.5))  # in an obstacle

    def no_dijkstra(*args, **kwargs):
        raise AssertionError('a prepared source grew another tree')

    monkeypatch.setattr(paths_module.csgraph, 'dijkstra', no_dijkstra)
    # whatever the limit asked, and the waypoints too: all from the prepared tree
    np.testing.assert_array_equal(paths.lengths(source, targets), expected)
    # (a tree grown farther than a limit serves it: the goals beyond are known too)
    np.testing.assert_array_equal(paths.lengths(source, targets, limit=3.0), expected)
    reachable = np.flatnonzero(np.isfinite(expected))
    assert paths.waypoints(source, targets[reachable[0]]) is not None
    with pytest.raises(AssertionError, match='prepared source'):
        paths.lengths(other, targets)  # not prepared: a tree is grown


# --- waypoints ----------------------------------------------------------------------------
@pytest.mark.parametrize('seed, radius', [(0, 0.0), (1, 0.5), (2, 0.3), (3, 0.75)])
def test_waypoints_never_touch_an_inflated_cell_and_are_no_longer_than_the_length(seed,
                                                                                  radius):
    rng = np.random.default_rng(40 + seed)
    occupancy = OccupancyMap(random_grid(rng, (16, 18), 0.12), RESOLUTION, ORIGIN,
                             robot_radius_m=radius)
    paths = GridPaths(occupancy)
    points = random_free_points(rng, occupancy, 16)
    # Grid coordinates for the exact test: RESOLUTION and ORIGIN convert exactly.
    origin = np.array(ORIGIN[:2])
    found = 0
    for a, b in zip(points[:8], points[8:]):
        route = paths.waypoints(a, b)
        length = paths.length(a, b)
        if route is None:
            assert length == math.inf
            continue
        found += 1
        np.testing.assert_array_equal(route[0], a)
        np.testing.assert_array_equal(route[-1], b)
        assert np.linalg.norm(b - a) * (1.0 - 1e-12) <= polyline_length(route)
        assert polyline_length(route) <= length * (1.0 + 1e-12)
        grid = (route - origin) / RESOLUTION
        for p, q in zip(grid[:-1], grid[1:]):
            assert not expected_blocked(occupancy.inflated, p, q), (p, q)
    assert found >= 4


def test_an_open_map_is_crossed_in_one_segment():
    paths = GridPaths(OccupancyMap(np.zeros((30, 30), dtype=bool), 0.1, (-1.5, -1.5, 0.0),
                                   robot_radius_m=0.2))
    a, b = np.array([-1.0, -0.9]), np.array([1.1, 0.4])
    np.testing.assert_array_equal(paths.waypoints(a, b), [a, b])


# --- a rotated map ----------------------------------------------------------------------------
def test_a_rotated_map_has_the_same_lengths():
    rng = np.random.default_rng(9)
    obstacles = random_grid(rng, (12, 12), 0.15)
    yaw = 0.9
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    flat = GridPaths(OccupancyMap(obstacles, RESOLUTION, (0.0, 0.0, 0.0)))
    turned = GridPaths(OccupancyMap(obstacles, RESOLUTION, (2.0, 1.0, yaw)))
    points = random_free_points(rng, flat.map, 10)
    moved = np.array([2.0, 1.0]) + points @ rot.T
    np.testing.assert_allclose(turned.lengths(moved[0], moved), flat.lengths(points[0], points),
                               rtol=1e-9)
    for k in range(1, 10):
        route, plain = turned.waypoints(moved[0], moved[k]), flat.waypoints(points[0], points[k])
        assert (route is None) == (plain is None)
        if route is not None:
            np.testing.assert_allclose((route - [2.0, 1.0]) @ rot, plain, rtol=0, atol=1e-9)


# --- bad input ----------------------------------------------------------------------------
def test_bad_arguments_are_named():
    occupancy = OccupancyMap(np.zeros((4, 4), dtype=bool), 1.0)
    with pytest.raises(ValueError, match='occupancy'):
        GridPaths(np.zeros((4, 4), dtype=bool))
    with pytest.raises(ValueError, match='cache_size'):
        GridPaths(occupancy, cache_size=0)
    paths = GridPaths(occupancy)
    with pytest.raises(ValueError, match='source'):
        paths.lengths([[1.5, 1.5]], [[2.5, 2.5]])
    with pytest.raises(ValueError, match='targets'):
        paths.lengths([1.5, 1.5], [[2.5, float('nan')]])
    with pytest.raises(ValueError, match='points'):
        paths.length_matrix([1.5, 1.5])
    with pytest.raises(ValueError, match='a and b'):
        paths.waypoints([1.5, 1.5], [[2.5, 2.5]])
