"""
Tests of the visibility rasters against an exact segment test written out here.

The reference tests the closed segment between two cell centres against the closed square of
every obstacle cell other than the target's own, with the Fractions Liang-Barsky test of
test_occupancy; the maps use a dyadic resolution and origin (test_occupancy's), so world and
grid coordinates convert exactly and OccupancyMap.line_of_sight can be compared directly.
"""

import math

from activeloc_ros.world.occupancy import OccupancyMap
from activeloc_ros.world.visibility import VisibilityCache
import numpy as np
import pytest
from test_occupancy import expected_blocked
from test_occupancy import ORIGIN
from test_occupancy import random_grid
from test_occupancy import RESOLUTION
from test_occupancy import segment_meets_box
from test_occupancy import to_world


# --- the independent rule -------------------------------------------------------------------
def reference_raster(obstacles, camera, max_range_cells=None):
    """
    Return the (H, W) cells seen from the centre of the camera's cell, by the module's rule.

    Seen: the camera's cell is free, the target's centre is within range, and the segment
    between the centres meets no obstacle square except the target's own (Fractions).
    """
    height, width = obstacles.shape
    out = np.zeros((height, width), dtype=bool)
    if obstacles[tuple(camera)]:
        return out
    p = (camera[1] + 0.5, camera[0] + 0.5)
    squares = [(int(r), int(c)) for r, c in np.argwhere(obstacles)]
    for row in range(height):
        for col in range(width):
            if max_range_cells is not None and math.hypot(row - camera[0],
                                                          col - camera[1]) > max_range_cells:
                continue
            q = (col + 0.5, row + 0.5)
            low, high = np.minimum(p, q), np.maximum(p, q)
            out[row, col] = not any(
                segment_meets_box(p, q, (c, r, c + 1, r + 1)) for r, c in squares
                if (r, c) != (row, col) and c <= high[0] and c + 1 >= low[0]
                and r <= high[1] and r + 1 >= low[1])
    return out


def centre_of(cell):
    """Return the world centre of a cell (row, column) of a map at RESOLUTION and ORIGIN."""
    return to_world([cell[1] + 0.5, cell[0] + 0.5])


def assert_every_view_is_the_reference(obstacles, cameras=None, max_range_m=None):
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    cache = VisibilityCache(occupancy, max_range_m)
    reach = None if max_range_m is None else max_range_m / RESOLUTION
    if cameras is None:
        cameras = np.argwhere(np.ones(obstacles.shape, dtype=bool))
    for camera in cameras:
        np.testing.assert_array_equal(cache.raster(centre_of(camera)),
                                      reference_raster(obstacles, camera, reach),
                                      err_msg=f'camera {tuple(camera)}')
    return cache


# --- hand-made maps ---------------------------------------------------------------------------
def test_a_wall_with_a_gap():
    obstacles = np.zeros((9, 13), dtype=bool)
    obstacles[:, 6] = True
    obstacles[4, 6] = False  # the gap
    cache = assert_every_view_is_the_reference(obstacles)
    seen = cache.raster(centre_of((4, 2)))
    assert seen[4, 10] and seen[4, 6]  # straight through the gap
    assert not seen[0, 10] and not seen[8, 12] and not seen[5, 8]  # behind the wall
    assert seen[3, 6] and seen[2, 6]  # the wall's face: its cells are targets too
    assert not seen[3, 7] and not seen[0, 6]  # (0, 6) is behind the corner of (1, 6)


def test_an_l_seen_from_inside_its_corner_and_from_outside():
    obstacles = np.zeros((10, 10), dtype=bool)
    obstacles[2, 2:8] = True  # the foot
    obstacles[2:8, 2] = True  # the leg
    cache = assert_every_view_is_the_reference(obstacles)
    inside = cache.raster(centre_of((4, 4)))
    assert inside[7, 7] and inside[3, 9]
    assert not inside[0, 0] and not inside[0, 5] and not inside[5, 0]
    outside = cache.raster(centre_of((0, 0)))
    assert outside[0, 9] and outside[9, 0]  # along the map's edges, outside the L
    assert not outside[5, 5] and not outside[3, 3]


def test_a_target_behind_a_pillar_is_seen_from_one_side_only():
    obstacles = np.zeros((7, 11), dtype=bool)
    obstacles[3, 5] = True  # the pillar
    obstacles[3, 8] = True  # a shelf holding the target
    cache = assert_every_view_is_the_reference(obstacles)
    target = to_world([8.5, 3.5])
    assert not cache.visible(centre_of((3, 1)), target)  # the pillar in between
    assert cache.visible(centre_of((6, 5)), target)  # from the side: the shelf's own cell
    assert cache.visible(centre_of((3, 10)), target)  # from behind
    assert cache.visible(centre_of((0, 8)), target)


# --- the target's own cell, the camera's cell, range ------------------------------------------
def test_the_targets_own_cell_does_not_block_but_its_neighbours_do():
    obstacles = np.zeros((8, 8), dtype=bool)
    obstacles[4, 4] = obstacles[4, 5] = True  # two shelves in a row
    obstacles[6, 5] = obstacles[1, 1] = True
    cache = assert_every_view_is_the_reference(obstacles)
    occupancy = cache.map
    camera = centre_of((4, 1))
    assert cache.visible(camera, centre_of((4, 4)))  # the near shelf
    assert not cache.visible(camera, centre_of((4, 5)))  # the far one, behind the near one
    # A diagonal enters the target's cell (5, 5) at its corner (6, 6), which (6, 5) shares:
    # that neighbour blocks. From (0, 0) to (1, 3) the segment grazes the corner (2, 1) of
    # (1, 1): blocked; to (1, 4) it passes below that corner.
    assert not cache.visible(centre_of((7, 7)), centre_of((5, 5)))
    assert not cache.visible(centre_of((0, 0)), centre_of((1, 3)))
    assert cache.visible(centre_of((0, 0)), centre_of((1, 4)))
    # Equal to line_of_sight on the map with the target's cell made free.
    cleared = obstacles.copy()
    cleared[4, 4] = False
    assert OccupancyMap(cleared, RESOLUTION, ORIGIN).line_of_sight(camera, centre_of((4, 4)))
    assert not occupancy.line_of_sight(camera, centre_of((4, 4)))


def test_a_camera_in_an_obstacle_cell_or_off_the_map_sees_nothing():
    obstacles = np.zeros((5, 5), dtype=bool)
    obstacles[2, 2] = True
    cache = VisibilityCache(OccupancyMap(obstacles, RESOLUTION, ORIGIN))
    assert not cache.raster(centre_of((2, 2))).any()
    assert not cache.visible(centre_of((2, 2)), centre_of((2, 2)))
    assert cache.visible(centre_of((0, 0)), centre_of((0, 0)))  # its own free cell
    off = to_world([-0.5, 2.5])
    counts = (cache.hits, cache.misses)
    assert not cache.raster(off).any()
    assert (cache.hits, cache.misses) == counts  # off the map: nothing computed or kept
    assert not cache.visible(off, centre_of((2, 0)))


def test_the_range_holds_cell_centres_up_to_it_inclusive():
    obstacles = np.zeros((9, 9), dtype=bool)
    # 5 cells (2.5 m) is the distance of offsets (3, 4): a tie, kept.
    cache = assert_every_view_is_the_reference(obstacles, [(0, 0), (4, 4), (8, 3)], 2.5)
    seen = cache.raster(centre_of((0, 0)))
    assert seen[3, 4] and seen[4, 3] and seen[0, 5] and seen[5, 0]
    assert not seen[4, 4] and not seen[0, 6] and not seen[8, 8]
    assert VisibilityCache(OccupancyMap(obstacles, RESOLUTION, ORIGIN), 0.4).raster(
        centre_of((4, 4))).sum() == 1  # only its own cell


# --- random maps -------------------------------------------------------------------------------
@pytest.mark.parametrize('seed, fraction, max_range_m', [
    (0, 0.1, None), (1, 0.25, None), (2, 0.4, None), (3, 0.15, 2.25), (4, 0.05, 3.1)])
def test_random_maps_are_the_reference_from_every_camera_drawn(seed, fraction, max_range_m):
    rng = np.random.default_rng(seed)
    shape = (int(rng.integers(6, 13)), int(rng.integers(6, 13)))
    obstacles = random_grid(rng, shape, fraction)
    cells = np.argwhere(np.ones(shape, dtype=bool))
    cameras = cells[rng.choice(len(cells), 8, replace=False)]
    assert_every_view_is_the_reference(obstacles, cameras, max_range_m)


@pytest.mark.parametrize('seed', range(3))
def test_from_a_cell_centre_it_is_line_of_sight_between_centres(seed):
    # Larger maps against the library's exact test (dyadic frames: world points are exact).
    rng = np.random.default_rng(10 + seed)
    obstacles = random_grid(rng, (40, 50), 0.08)
    obstacles[20, 5:45] = True
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    cache = VisibilityCache(occupancy)
    cells = np.argwhere(np.ones(obstacles.shape, dtype=bool))
    centres = to_world(cells[:, ::-1] + 0.5)
    occupied = obstacles[tuple(cells.T)]
    for camera in np.argwhere(~obstacles)[rng.choice(int((~obstacles).sum()), 3)]:
        got = cache.visible(centre_of(camera), centres)
        exact = occupancy.line_of_sight(centre_of(camera), centres)
        np.testing.assert_array_equal(got[~occupied], exact[~occupied])
        assert 0 < got.sum() < len(got)
        # An occupied target: the same test with its cell made free.
        for i in rng.choice(np.flatnonzero(occupied), 10, replace=False):
            cleared = obstacles.copy()
            cleared[tuple(cells[i])] = False
            assert got[i] == (not expected_blocked(cleared, camera[::-1] + 0.5,
                                                   cells[i][::-1] + 0.5)), cells[i]


def segment_box_distance(p, q, box):
    """Return the distance (floats) of the segment p-q to a closed box; 0 when they meet."""
    if segment_meets_box(p, q, box):
        return 0.0
    x0, y0, x1, y1 = box

    def point_box(point):
        dx = max(x0 - point[0], 0.0, point[0] - x1)
        dy = max(y0 - point[1], 0.0, point[1] - y1)
        return math.hypot(dx, dy)

    def point_segment(point):
        d = q - p
        t = 0.0 if not d.any() else min(1.0, max(0.0, float(np.dot(point - p, d) / d.dot(d))))
        return float(np.linalg.norm(p + t * d - point))

    # Disjoint convex sets: the nearest pair has a vertex of one of them.
    corners = [np.array(c, dtype=float) for c in ((x0, y0), (x0, y1), (x1, y0), (x1, y1))]
    return min([point_box(p), point_box(q)] + [point_segment(c) for c in corners])


def test_off_centre_views_share_their_cells_raster_and_differ_only_near_obstacles():
    rng = np.random.default_rng(21)
    obstacles = random_grid(rng, (14, 16), 0.12)
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    cache = VisibilityCache(occupancy)
    height, width = obstacles.shape
    # The outside counts as obstacles for the bound: a frame of cells around the map.
    framed = np.pad(obstacles, 1, constant_values=True)
    squares = [(int(r) - 1, int(c) - 1) for r, c in np.argwhere(framed)]
    differ = 0
    for camera in np.argwhere(~obstacles)[rng.choice(int((~obstacles).sum()), 6)]:
        centre = centre_of(camera)
        shared = cache.raster(centre)
        views = to_world(camera[::-1] + rng.uniform(0.0, 1.0, (5, 2)))
        for view in views:
            assert cache.raster(view) is shared
        points = rng.uniform(0.0, [width, height], (60, 2))
        free = ~obstacles[tuple(np.floor(points[:, ::-1]).astype(int).T)]
        for view in views:
            got = cache.visible(view, to_world(points))
            exact = occupancy.line_of_sight(view, to_world(points))
            g_view = (view - np.array(ORIGIN[:2])) / RESOLUTION
            for point, a, b, ok in zip(points, got, exact, free):
                if not ok or a == b:
                    continue
                differ += 1
                near = min(segment_box_distance(g_view, point, (c, r, c + 1, r + 1))
                           for r, c in squares if (r, c) != tuple(np.floor(point[::-1])))
                assert near <= math.sqrt(2.0) / 2.0 + 1e-9, (view, point, near)
    assert differ > 0  # the rounding shows at the shadows' edges


# --- look-ups -----------------------------------------------------------------------------------
def test_points_are_looked_up_by_their_cell_and_off_the_map_are_not_seen():
    obstacles = np.zeros((4, 6), dtype=bool)
    cache = VisibilityCache(OccupancyMap(obstacles, RESOLUTION, ORIGIN))
    camera = centre_of((1, 1))
    points = to_world([[0.0, 0.0], [5.99, 3.99], [6.0, 2.0], [2.0, 4.0], [-0.01, 1.0],
                       [3.0, -7.0], [2.2, 1.7]])
    np.testing.assert_array_equal(cache.visible(camera, points),
                                  [True, True, False, False, False, False, True])
    np.testing.assert_array_equal(cache.cell_index(points), [0, 23, -1, -1, -1, -1, 8])


def test_batches_of_points_keep_their_shape():
    rng = np.random.default_rng(4)
    obstacles = random_grid(rng, (10, 12), 0.15)
    cache = VisibilityCache(OccupancyMap(obstacles, RESOLUTION, ORIGIN))
    camera = centre_of(np.argwhere(~obstacles)[0])
    points = to_world(rng.uniform(-1.0, 13.0, (3, 5, 40, 2)))
    got = cache.visible(camera, points)
    assert got.shape == (3, 5, 40) and got.dtype == bool
    flat = cache.visible(camera, points.reshape(-1, 2))
    np.testing.assert_array_equal(got.ravel(), flat)
    np.testing.assert_array_equal(cache.visible_index(camera, cache.cell_index(points)), got)
    cells = cache.cell_index(points.reshape(-1, 2))
    raster = cache.raster(camera).ravel()
    np.testing.assert_array_equal(flat, np.where(cells >= 0, raster[cells], False))


@pytest.mark.parametrize('yaw', [math.pi / 2.0, 0.7, -2.5])
def test_a_rotated_map_sees_the_same_cells_turned(yaw):
    rng = np.random.default_rng(8)
    obstacles = random_grid(rng, (9, 11), 0.15)
    flat = VisibilityCache(OccupancyMap(obstacles, RESOLUTION, (0.0, 0.0, 0.0)))
    turned = VisibilityCache(OccupancyMap(obstacles, RESOLUTION, (1.0, -2.0, yaw)))
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])

    def turn(points):
        return np.array([1.0, -2.0]) + points @ rot.T

    # Points away from cell edges, so that rotating them does not move them across one.
    cells = rng.integers(0, [11, 9], (200, 2))
    points = (cells + rng.uniform(0.1, 0.9, (200, 2))) * RESOLUTION
    for camera in points[:5]:
        np.testing.assert_array_equal(turned.visible(turn(camera), turn(points)),
                                      flat.visible(camera, points))


# --- the cache ----------------------------------------------------------------------------------
def test_rasters_are_cached_per_cell_least_recently_used_out():
    obstacles = np.zeros((6, 6), dtype=bool)
    obstacles[1, 4] = True
    cache = VisibilityCache(OccupancyMap(obstacles, RESOLUTION, ORIGIN), cache_size=2)
    a, b, c = centre_of((0, 0)), centre_of((5, 5)), centre_of((0, 5))
    first = cache.raster(a)
    assert (cache.hits, cache.misses) == (0, 1)
    assert cache.raster(a + 0.2) is first  # the same cell
    assert cache.visible(a - 0.2, b)
    assert (cache.hits, cache.misses) == (2, 1)
    cache.raster(b)
    cache.raster(a)  # a is now the most recent: c evicts b
    cache.raster(c)
    assert (cache.hits, cache.misses) == (3, 3)
    cache.raster(a)
    assert (cache.hits, cache.misses) == (4, 3)
    cache.raster(b)
    assert (cache.hits, cache.misses) == (4, 4)
    with pytest.raises(ValueError):
        first[0, 0] = False  # read-only: a caller cannot spoil the cache
    np.testing.assert_array_equal(cache.cell_raster((0, 0)), first)


# --- bad input ----------------------------------------------------------------------------------
def occupancy_3x3():
    return OccupancyMap(np.zeros((3, 3), dtype=bool), RESOLUTION, ORIGIN)


@pytest.mark.parametrize('call, match', [
    (lambda: VisibilityCache(np.zeros((3, 3), dtype=bool)), 'occupancy'),
    (lambda: VisibilityCache(occupancy_3x3(), 0.0), 'max_range_m'),
    (lambda: VisibilityCache(occupancy_3x3(), -1.0), 'max_range_m'),
    (lambda: VisibilityCache(occupancy_3x3(), float('nan')), 'max_range_m'),
    (lambda: VisibilityCache(occupancy_3x3(), float('inf')), 'max_range_m'),
    (lambda: VisibilityCache(occupancy_3x3(), 'far'), 'max_range_m'),
    (lambda: VisibilityCache(occupancy_3x3(), True), 'max_range_m'),
    (lambda: VisibilityCache(occupancy_3x3(), cache_size=0), 'cache_size'),
    (lambda: VisibilityCache(occupancy_3x3(), cache_size=2.0), 'cache_size'),
    (lambda: VisibilityCache(occupancy_3x3(), cache_size=True), 'cache_size'),
    (lambda: VisibilityCache(occupancy_3x3()).raster([0.0, 0.0, 0.0]), 'centre'),
    (lambda: VisibilityCache(occupancy_3x3()).raster([float('nan'), 0.0]), 'centre'),
    (lambda: VisibilityCache(occupancy_3x3()).visible([[0.0, 0.0]], [0.0, 0.0]), 'centre'),
    (lambda: VisibilityCache(occupancy_3x3()).visible([0.0, 0.0], [0.0, 1.0, 2.0]), 'points'),
    (lambda: VisibilityCache(occupancy_3x3()).visible([0.0, 0.0], [[float('inf'), 0.0]]),
     'points'),
    (lambda: VisibilityCache(occupancy_3x3()).cell_raster((3, 0)), 'cell'),
    (lambda: VisibilityCache(occupancy_3x3()).cell_raster('a'), 'cell'),
    (lambda: VisibilityCache(occupancy_3x3()).visible_index([0.0, 0.0], [9]), 'index'),
    (lambda: VisibilityCache(occupancy_3x3()).visible_index([0.0, 0.0], [0.5]), 'index'),
])
def test_bad_arguments_are_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()
