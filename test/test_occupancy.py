"""
Tests of the occupancy map against definitions written out here, not against its ray caster.

Lines of sight and free points are checked with an exact (fractions) Liang-Barsky test of the
closed segment against the closed square of every occupied cell; inflation with a loop over
every pair of cells; map files against map_server's rules applied pixel by pixel. The maps use
a dyadic resolution and origin, so world and grid coordinates convert exactly.
"""

import array
from fractions import Fraction
import math

from activeloc_ros.world.occupancy import MapFile
from activeloc_ros.world.occupancy import OccupancyMap
from activeloc_ros.world.occupancy import read_map_file
import numpy as np
from PIL import Image
import pytest

RESOLUTION = 0.5
ORIGIN = (-3.0, 1.25, 0.0)


# --- the independent geometry ---------------------------------------------------------------
def segment_meets_box(p, q, box):
    """
    Return whether the closed segment p-q meets the closed box, in exact arithmetic.

    Liang-Barsky: the parameter interval [0, 1] of p + t (q - p) is cut by each slab.

    :param p: (x, y) of one end.
    :param q: (x, y) of the other end.
    :param box: (x_low, y_low, x_high, y_high).
    """
    t_low, t_high = Fraction(0), Fraction(1)
    for axis in (0, 1):
        start, stop = Fraction(float(p[axis])), Fraction(float(q[axis]))
        delta = stop - start
        low, high = Fraction(box[axis]), Fraction(box[axis + 2])
        if delta == 0:
            if start < low or start > high:
                return False
            continue
        t_a, t_b = (low - start) / delta, (high - start) / delta
        t_low, t_high = max(t_low, min(t_a, t_b)), min(t_high, max(t_a, t_b))
        if t_low > t_high:
            return False
    return True


def expected_blocked(blocked, p, q):
    """Return whether the closed segment p-q (grid coordinates) leaves the map or meets a cell."""
    height, width = blocked.shape
    for x, y in (p, q):
        # Both ends strictly inside the open rectangle: the segment is inside (convexity).
        if not (0 < x < width and 0 < y < height):
            return True
    low, high = np.minimum(p, q), np.maximum(p, q)
    # Only cells whose square overlaps the segment's bounding box can meet it (cheap, exact).
    cells = [(int(r), int(c)) for r, c in np.argwhere(blocked)
             if c <= high[0] and c + 1 >= low[0] and r <= high[1] and r + 1 >= low[1]]
    return any(segment_meets_box(p, q, (c, r, c + 1, r + 1)) for r, c in cells)


def to_world(grid_points):
    """Map grid coordinates to world points of a map at RESOLUTION and ORIGIN (exact)."""
    return np.asarray(grid_points, dtype=float) * RESOLUTION + np.array(ORIGIN[:2])


def random_grid(rng, shape, fraction):
    return rng.random(shape) < fraction


def random_segments(rng, shape, n):
    """Return ends (n, 2) and (n, 2) in grid coordinates, with many exact ties."""
    height, width = shape
    low, high = np.array([-1.0, -1.0]), np.array([width + 1.0, height + 1.0])
    a, b = rng.uniform(low, high, (n, 2)), rng.uniform(low, high, (n, 2))
    kind = rng.integers(0, 6, n)
    snapped = kind >= 1  # quarter cells: ends on edges, corners and centres
    a[snapped] = np.round(a[snapped] * 4.0) / 4.0
    b[snapped] = np.round(b[snapped] * 4.0) / 4.0
    b[kind == 2] = a[kind == 2]  # points
    b[kind == 3, 1] = a[kind == 3, 1]  # horizontal, often along a grid line
    b[kind == 4, 0] = a[kind == 4, 0]  # vertical
    # 45 degrees, often through cell corners: three cells meet the segment in one column.
    diagonal = kind == 5
    step = np.round(rng.uniform(-6.0, 6.0, diagonal.sum()) * 4.0) / 4.0
    sign = rng.choice([-1.0, 1.0], diagonal.sum())
    b[diagonal] = a[diagonal] + np.stack([step, sign * step], -1)
    return a, b


# --- lines of sight and free points ---------------------------------------------------------
@pytest.mark.parametrize('seed', range(4))
def test_line_of_sight_is_the_exact_segment_test_over_every_occupied_cell(seed):
    rng = np.random.default_rng(seed)
    shape = (7 + seed, 11 - seed)
    obstacles = random_grid(rng, shape, 0.2)
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    a, b = random_segments(rng, shape, 300)
    got = occupancy.line_of_sight(to_world(a), to_world(b))
    for i in range(len(a)):
        assert got[i] == (not expected_blocked(obstacles, a[i], b[i])), (a[i], b[i])


def test_line_of_sight_from_one_point_broadcasts():
    rng = np.random.default_rng(7)
    obstacles = random_grid(rng, (9, 9), 0.15)
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    source = np.array([4.5, 4.25])
    targets = rng.uniform(0.0, 9.0, (5, 40, 2))
    got = occupancy.line_of_sight(to_world(source), to_world(targets))
    assert got.shape == (5, 40)
    expected = [[not expected_blocked(obstacles, source, t) for t in row] for row in targets]
    np.testing.assert_array_equal(got, expected)
    # The same segments one by one, and reversed.
    flat = to_world(targets.reshape(-1, 2))
    np.testing.assert_array_equal(occupancy.line_of_sight(flat, to_world(source)),
                                  got.ravel())


def test_long_segments_are_cut_into_batches(monkeypatch):
    # More strips than one batch holds: the batches together give the same answer.
    import activeloc_ros.world.occupancy as occupancy_module
    rng = np.random.default_rng(3)
    obstacles = random_grid(rng, (30, 40), 0.01)
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    a, b = rng.uniform(0.5, 29.5, (200, 2)), rng.uniform(0.5, 29.5, (200, 2))
    whole = occupancy.line_of_sight(to_world(a), to_world(b))
    monkeypatch.setattr(occupancy_module, '_STRIPS_PER_BATCH', 37)
    np.testing.assert_array_equal(occupancy.line_of_sight(to_world(a), to_world(b)), whole)
    assert 0 < whole.sum() < len(whole)


@pytest.mark.parametrize('radius', [0.0, 0.5, 0.9])
def test_free_is_the_exact_point_test_on_the_inflated_grid(radius):
    rng = np.random.default_rng(11)
    obstacles = random_grid(rng, (8, 10), 0.1)
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN, robot_radius_m=radius)
    points = np.concatenate([rng.uniform(-0.5, 10.5, (200, 2)),
                             np.round(rng.uniform(-0.5, 10.5, (200, 2)) * 2.0) / 2.0])
    got = occupancy.free(to_world(points))
    for point, free in zip(points, got):
        assert free == (not expected_blocked(occupancy.inflated, point, point)), point


def test_line_of_sight_ignores_the_inflation_and_free_does_not():
    # A wall along row 4; the robot keeps 1 m (2 cells) from it, the camera looks along it.
    obstacles = np.zeros((10, 12), dtype=bool)
    obstacles[4, 2:10] = True
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN, robot_radius_m=1.0)
    beside = to_world([[1.5, 5.5], [11.0, 5.5]])
    assert not occupancy.free(beside[0])
    assert occupancy.line_of_sight(beside[0], beside[1])
    assert not occupancy.segment_free(beside[0], beside[1])
    across = to_world([[5.5, 1.5], [5.5, 8.5]])
    assert not occupancy.line_of_sight(across[0], across[1])


def test_the_map_border_and_outside_block():
    occupancy = OccupancyMap(np.zeros((4, 4), dtype=bool), RESOLUTION, ORIGIN)
    inside, edge, out = to_world([2.0, 2.0]), to_world([0.0, 2.0]), to_world([-1.0, 2.0])
    assert occupancy.free(inside)
    assert not occupancy.free(edge) and not occupancy.free(out)
    assert not occupancy.line_of_sight(inside, edge)
    assert not occupancy.line_of_sight(out, to_world([-2.0, 3.0]))  # wholly outside
    assert occupancy.line_of_sight(inside, to_world([3.99, 0.01]))


def test_a_point_on_an_occupied_cells_edge_is_not_free():
    obstacles = np.zeros((5, 5), dtype=bool)
    obstacles[2, 2] = True
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    assert not occupancy.free(to_world([3.0, 2.5]))  # on its right edge
    assert not occupancy.free(to_world([1.0, 1.0]) + 0.5)  # its lower-left corner (2, 2)
    assert occupancy.free(to_world([3.01, 2.5]))
    # A segment grazing its corner (3, 3) is blocked; one passing a hair away is not.
    assert not occupancy.line_of_sight(to_world([2.0, 4.0]), to_world([4.0, 2.0]))
    assert occupancy.line_of_sight(to_world([2.0, 4.01]), to_world([4.01, 2.0]))


@pytest.mark.parametrize('cell', [(2, 2), (2, 3), (3, 2), (3, 3)])
@pytest.mark.parametrize('direction', [(1.0, 1.0), (1.0, -1.0), (1.0, 0.0), (0.0, 1.0)])
def test_each_of_the_four_cells_at_a_corner_blocks_a_segment_through_it(cell, direction):
    obstacles = np.zeros((6, 6), dtype=bool)
    obstacles[cell] = True
    occupancy = OccupancyMap(obstacles, RESOLUTION, ORIGIN)
    corner, d = np.array([3.0, 3.0]), np.array(direction)
    for reach in (0.5, 1.0, 2.0):
        for a, b in ((corner - reach * d, corner + reach * d), (corner, corner + reach * d),
                     (corner - reach * d, corner)):
            assert expected_blocked(obstacles, a, b)
            assert not occupancy.line_of_sight(to_world(a), to_world(b)), (a, b)


# --- inflation --------------------------------------------------------------------------
@pytest.mark.parametrize('resolution, radius', [(0.5, 0.0), (0.5, 1.0), (0.5, 1.2),
                                                (0.05, 0.15), (0.25, 0.6)])
def test_inflation_is_every_cell_near_an_obstacle_or_the_outside(resolution, radius):
    rng = np.random.default_rng(5)
    obstacles = random_grid(rng, (9, 13), 0.06)
    occupancy = OccupancyMap(obstacles, resolution, ORIGIN, robot_radius_m=radius)
    height, width = obstacles.shape
    # In whole cells: 0.15 m at 0.05 m is 3 cells, the decimal rounding aside.
    reach = round(radius / resolution, 9)
    for r in range(height):
        for c in range(width):
            near = any((r - rr) ** 2 + (c - cc) ** 2 <= reach ** 2
                       for rr, cc in np.argwhere(obstacles))
            # The nearest cell outside is straight across the border.
            near |= min(r + 1, c + 1, height - r, width - c) <= reach
            assert occupancy.inflated[r, c] == near, (r, c)
    assert np.all(occupancy.inflated[obstacles])


def test_the_grids_are_read_only():
    occupancy = OccupancyMap(np.zeros((3, 3), dtype=bool), RESOLUTION, ORIGIN)
    with pytest.raises(ValueError):
        occupancy.obstacles[0, 0] = True
    with pytest.raises(ValueError):
        occupancy.inflated[0, 0] = True


# --- frames -----------------------------------------------------------------------------
def test_cells_and_world_points_with_an_offset_origin():
    occupancy = OccupancyMap(np.zeros((4, 6), dtype=bool), RESOLUTION, ORIGIN)
    # Cell (row 1, column 3) covers x in [-1.5, -1.0], y in [1.75, 2.25].
    np.testing.assert_array_equal(occupancy.cell_to_world([1, 3]), [-1.25, 2.0])
    np.testing.assert_array_equal(occupancy.world_to_cell([[-1.25, 2.0], [-1.5, 1.75],
                                                           [-3.1, 1.0]]),
                                  [[1, 3], [1, 3], [-1, -1]])
    np.testing.assert_array_equal(occupancy.world_to_grid([-1.25, 2.0]), [3.5, 1.5])
    np.testing.assert_array_equal(occupancy.grid_to_world([3.5, 1.5]), [-1.25, 2.0])
    assert occupancy.shape == (4, 6)


@pytest.mark.parametrize('yaw', [math.pi / 2.0, 0.7, -2.5])
def test_a_rotated_map_is_the_same_map_turned(yaw):
    rng = np.random.default_rng(2)
    obstacles = random_grid(rng, (8, 9), 0.15)
    flat = OccupancyMap(obstacles, RESOLUTION, (0.0, 0.0, 0.0), robot_radius_m=0.4)
    turned = OccupancyMap(obstacles, RESOLUTION, (1.0, -2.0, yaw), robot_radius_m=0.4)
    rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])

    def turn(points):
        return np.array([1.0, -2.0]) + points @ rot.T

    p = rng.uniform(-0.5, 5.0, (300, 2))
    q = rng.uniform(-0.5, 5.0, (300, 2))
    np.testing.assert_array_equal(turned.free(turn(p)), flat.free(p))
    np.testing.assert_array_equal(turned.line_of_sight(turn(p), turn(q)),
                                  flat.line_of_sight(p, q))
    np.testing.assert_array_equal(turned.world_to_cell(turn(p)), flat.world_to_cell(p))
    np.testing.assert_allclose(turned.cell_to_world([[2, 5]]), turn(np.array([[2.75, 1.25]])),
                               rtol=0, atol=1e-12)


# --- occupancy values and OccupancyGrid fields ------------------------------------------------
def test_values_at_or_above_the_threshold_and_unknown_are_obstacles():
    values = np.array([[0, 64, 65, 100], [-1, 30, 99, 0]])
    occupancy = OccupancyMap.from_values(values, RESOLUTION, ORIGIN)
    np.testing.assert_array_equal(occupancy.obstacles, [[False, False, True, True],
                                                        [True, False, True, False]])
    allowed = OccupancyMap.from_values(values, RESOLUTION, ORIGIN, allow_unknown=True,
                                       occupied_thresh=0.3)
    np.testing.assert_array_equal(allowed.obstacles, [[False, True, True, True],
                                                      [False, True, True, False]])
    everything = OccupancyMap.from_values(values, RESOLUTION, ORIGIN, occupied_thresh=0.0,
                                          allow_unknown=True)
    np.testing.assert_array_equal(everything.obstacles[0], [True] * 4)
    assert not everything.obstacles[1, 0]  # unknown, allowed: never at or above a threshold


def test_occupancy_grid_fields_are_read_row_by_row_from_the_origin():
    # data[row * width + column]; rclpy hands data over as array.array('b').
    data = array.array('b', [0, 0, 100, -1, 0, 0])
    occupancy = OccupancyMap.from_grid(3, 2, RESOLUTION, ORIGIN, data, robot_radius_m=0.0)
    np.testing.assert_array_equal(occupancy.obstacles, [[False, False, True],
                                                        [True, False, False]])
    assert not occupancy.free([ORIGIN[0] + 1.25, ORIGIN[1] + 0.25])  # row 0, column 2
    assert occupancy.free([ORIGIN[0] + 0.75, ORIGIN[1] + 0.25])
    same = OccupancyMap.from_grid(3, 2, RESOLUTION, ORIGIN, list(data))
    np.testing.assert_array_equal(same.obstacles, occupancy.obstacles)


# --- map_server files ---------------------------------------------------------------------
def write_map(folder, pixels, image='map.pgm', mode=None, **fields):
    """Write an image and its YAML file; return the YAML's path."""
    Image.fromarray(np.asarray(pixels, dtype=np.uint8)).save(folder / image)
    keys = {'image': image, 'resolution': RESOLUTION, 'origin': list(ORIGIN), 'negate': 0,
            'occupied_thresh': 0.65, 'free_thresh': 0.25}
    keys.update(fields)
    if mode is not None:
        keys['mode'] = mode
    path = folder / 'map.yaml'
    path.write_text(''.join(f'{key}: {value}\n' for key, value in keys.items()),
                    encoding='utf-8')
    return path


def trinary(occ, occupied, free):
    """Return map_server's trinary value of an occupancy (strict inequalities)."""
    return 100 if occ > occupied else 0 if occ < free else -1


GREYS = np.array([[0, 89, 90, 100], [200, 254, 255, 160], [30, 64, 65, 128]])


@pytest.mark.parametrize('negate', [0, 1])
@pytest.mark.parametrize('occupied, free', [(0.65, 0.25), (0.5, 0.1), (0.9, 0.6)])
def test_trinary_pixels_follow_map_servers_rule(tmp_path, negate, occupied, free):
    path = write_map(tmp_path, GREYS, negate=negate, occupied_thresh=occupied, free_thresh=free)
    map_file = read_map_file(path)
    shade = GREYS / 255.0
    occ = shade if negate else 1.0 - shade
    expected = np.array([[trinary(o, occupied, free) for o in row] for row in occ])
    # The image's top row is the grid's last.
    np.testing.assert_array_equal(map_file.values, expected[::-1])
    assert isinstance(map_file, MapFile) and map_file.mode == 'trinary'
    assert map_file.values.dtype == np.int8 and map_file.negate == bool(negate)
    occupancy = OccupancyMap.from_yaml(path)
    np.testing.assert_array_equal(occupancy.obstacles, expected[::-1] != 0)
    allowed = OccupancyMap.from_yaml(path, allow_unknown=True)
    np.testing.assert_array_equal(allowed.obstacles, expected[::-1] == 100)


def test_the_thresholds_are_strict_as_in_map_server(tmp_path):
    # Black is occupancy 1.0: not above occupied_thresh 1.0; white (0.0) not below 0.0.
    path = write_map(tmp_path, [[0, 255]], occupied_thresh=1.0, free_thresh=0.0)
    np.testing.assert_array_equal(read_map_file(path).values, [[-1, -1]])


def test_the_map_equals_the_published_occupancy_grid(tmp_path):
    path = write_map(tmp_path, GREYS, origin=[1.5, -2.0, 0.0], occupied_thresh=0.6)
    map_file = read_map_file(path)
    height, width = GREYS.shape
    from_file = OccupancyMap.from_yaml(path, robot_radius_m=0.5)
    from_grid = OccupancyMap.from_grid(width, height, map_file.resolution, map_file.origin,
                                       map_file.values.ravel().tolist(), occupied_thresh=0.6,
                                       robot_radius_m=0.5)
    np.testing.assert_array_equal(from_file.obstacles, from_grid.obstacles)
    np.testing.assert_array_equal(from_file.inflated, from_grid.inflated)
    assert from_file.origin == (1.5, -2.0, 0.0) and from_file.resolution == RESOLUTION


def test_the_origin_places_the_bottom_left_pixel(tmp_path):
    pixels = np.full((3, 4), 255)
    pixels[0, 1] = 0  # top row, second column
    path = write_map(tmp_path, pixels, origin=[-3.0, 1.25, 0.0])
    occupancy = OccupancyMap.from_yaml(path)
    assert occupancy.obstacles[2, 1] and occupancy.obstacles.sum() == 1
    assert not occupancy.free([-3.0 + 1.5 * RESOLUTION, 1.25 + 2.5 * RESOLUTION])
    assert occupancy.free([-3.0 + 1.5 * RESOLUTION, 1.25 + 1.5 * RESOLUTION])


def test_a_rotated_origin_is_honoured(tmp_path):
    pixels = np.full((3, 4), 255)
    pixels[2, 3] = 0  # bottom row, last column: grid cell (0, 3)
    path = write_map(tmp_path, pixels, origin=[1.0, 2.0, math.pi / 2.0])
    occupancy = OccupancyMap.from_yaml(path)
    # The grid's x axis points along world +y: the cell's centre is (1 - 0.25, 2 + 1.75).
    assert not occupancy.free([0.75, 3.75])
    assert occupancy.free([0.75, 3.25])


def test_scale_mode_scales_between_the_thresholds_and_transparent_is_unknown(tmp_path):
    grey = np.array([[0, 100, 150, 240]])
    alpha = np.array([[255, 255, 255, 128]])
    path = write_map(tmp_path, np.stack([grey, alpha], -1), image='map.png', mode='scale')
    occ = 1.0 - grey[0] / 255.0
    between = np.rint((occ - 0.25) / (0.65 - 0.25) * 100.0).astype(int)
    expected = [100, between[1], between[2], -1]
    assert 0 < between[2] < between[1] < 100
    np.testing.assert_array_equal(read_map_file(path).values, [expected])
    # The grid rule applies the file's occupied_thresh to the values: 0.65 -> 65.
    occupancy = OccupancyMap.from_yaml(path, allow_unknown=True)
    np.testing.assert_array_equal(occupancy.obstacles[0], [True, between[1] >= 65,
                                                           between[2] >= 65, False])


def test_raw_mode_keeps_levels_up_to_100_and_ignores_negate(tmp_path):
    path = write_map(tmp_path, [[0, 37, 100, 101, 255]], mode='raw', negate=1)
    np.testing.assert_array_equal(read_map_file(path).values, [[0, 37, 100, -1, -1]])


def test_colour_and_alpha_are_averaged_as_in_map_server(tmp_path):
    rgba = np.array([[[0, 0, 0, 255], [255, 0, 0, 255], [0, 0, 0, 0], [255, 255, 255, 0],
                      [255, 255, 255, 255]]])
    path = write_map(tmp_path, rgba, image='map.png')
    # Trinary averages R, G, B and alpha (255 opaque): 1/4, 1/2, 0, 3/4 and 1 bright, so
    # occupancy 3/4, 1/2, 1, 1/4 (not below free_thresh 0.25) and 0.
    np.testing.assert_array_equal(read_map_file(path).values, [[100, -1, 100, -1, 0]])
    # Without alpha, R, G and B: 0, 1/3, 0, 1 and 1 bright.
    path = write_map(tmp_path, rgba[..., :3], image='rgb.png')
    np.testing.assert_array_equal(read_map_file(path).values, [[100, 100, 100, 0, 0]])


def test_a_16_bit_image_is_read_at_its_depth(tmp_path):
    # 16-bit samples are quanta themselves: 32768 / 65535 is a shade just above 1/2.
    Image.fromarray(np.array([[0, 32768, 65535, 20000]], dtype=np.uint16)).save(
        tmp_path / 'deep.png')
    path = write_map(tmp_path, [[0]], image='grey.pgm')
    path.write_text(path.read_text(encoding='utf-8').replace('grey.pgm', 'deep.png'),
                    encoding='utf-8')
    occ = 1.0 - np.array([0, 32768, 65535, 20000]) / 65535.0
    np.testing.assert_array_equal(read_map_file(path).values,
                                  [[trinary(o, 0.65, 0.25) for o in occ]])


def test_the_image_path_is_relative_to_the_yaml_file_or_absolute(tmp_path):
    (tmp_path / 'maps').mkdir()
    (tmp_path / 'elsewhere').mkdir()
    Image.fromarray(np.zeros((2, 2), dtype=np.uint8)).save(tmp_path / 'elsewhere' / 'a.pgm')
    path = write_map(tmp_path / 'maps', [[255, 255]], image='b.pgm')
    assert read_map_file(path).image == tmp_path / 'maps' / 'b.pgm'
    path.write_text(path.read_text(encoding='utf-8').replace(
        'image: b.pgm', f'image: {tmp_path / "elsewhere" / "a.pgm"}'), encoding='utf-8')
    assert read_map_file(path).values.shape == (2, 2)


def test_a_number_written_as_5e_2_is_read(tmp_path):
    # yaml-cpp reads 5e-2; PyYAML's YAML 1.1 leaves it a string.
    path = write_map(tmp_path, [[255]], resolution='5e-2')
    assert read_map_file(path).resolution == 0.05


# --- bad input ----------------------------------------------------------------------------
@pytest.mark.parametrize('fields, match', [
    ({'resolution': 0}, 'resolution'),
    ({'resolution': -0.5}, 'resolution'),
    ({'resolution': '.nan'}, 'resolution'),
    ({'resolution': 'fine'}, 'resolution'),
    ({'origin': '[0.0, 0.0]'}, 'origin'),
    ({'origin': '[0.0, .nan, 0.0]'}, r'origin\[1\]'),
    ({'occupied_thresh': 1.5}, 'occupied_thresh'),
    ({'occupied_thresh': '.nan'}, 'occupied_thresh'),
    ({'free_thresh': -0.1}, 'free_thresh'),
    ({'free_thresh': 0.7}, 'free_thresh'),
    ({'negate': 2}, 'negate'),
    ({'negate': 'maybe'}, 'negate'),
    ({'mode': 'binary'}, 'mode'),
])
def test_a_bad_map_file_field_is_named(tmp_path, fields, match):
    path = write_map(tmp_path, [[0, 255]], **fields)
    with pytest.raises(ValueError, match=match):
        read_map_file(path)


def test_a_missing_key_or_file_or_a_bad_document_is_named(tmp_path):
    with pytest.raises(ValueError, match='does not exist'):
        read_map_file(tmp_path / 'nowhere.yaml')
    path = write_map(tmp_path, [[0]])
    text = path.read_text(encoding='utf-8')
    path.write_text(text.replace('free_thresh: 0.25\n', ''), encoding='utf-8')
    with pytest.raises(ValueError, match='missing free_thresh'):
        OccupancyMap.from_yaml(path)
    path.write_text('- just\n- a list\n', encoding='utf-8')
    with pytest.raises(ValueError, match='mapping'):
        read_map_file(path)
    path.write_text('image: [unclosed\n', encoding='utf-8')
    with pytest.raises(ValueError, match='cannot be read'):
        read_map_file(path)
    path = write_map(tmp_path, [[0]])
    (tmp_path / 'map.pgm').write_text('not an image', encoding='utf-8')
    with pytest.raises(ValueError, match="image '.*map.pgm' cannot be read"):
        read_map_file(path)
    (tmp_path / 'map.pgm').unlink()
    with pytest.raises(ValueError, match="image '.*map.pgm' does not exist"):
        read_map_file(path)


@pytest.mark.parametrize('call, match', [
    (lambda: OccupancyMap.from_grid(3, 2, 0.5, ORIGIN, [0] * 5), 'data'),
    (lambda: OccupancyMap.from_grid(3, 2, 0.5, ORIGIN, [[0] * 3] * 2), 'data'),
    (lambda: OccupancyMap.from_grid(3, 1, 0.5, ORIGIN, [0, 101, 0]), 'data'),
    (lambda: OccupancyMap.from_grid(0, 1, 0.5, ORIGIN, []), 'width'),
    (lambda: OccupancyMap.from_grid(1, 1.5, 0.5, ORIGIN, [0]), 'height'),
    (lambda: OccupancyMap.from_grid(1, 1, float('nan'), ORIGIN, [0]), 'resolution'),
    (lambda: OccupancyMap.from_grid(1, 1, 0.0, ORIGIN, [0]), 'resolution'),
    (lambda: OccupancyMap.from_grid(1, 1, 0.5, (0.0, float('nan'), 0.0), [0]), 'origin'),
    (lambda: OccupancyMap.from_grid(1, 1, 0.5, (0.0, 0.0), [0]), 'origin'),
    (lambda: OccupancyMap.from_grid(1, 1, 0.5, ORIGIN, [0], occupied_thresh=1.2),
     'occupied_thresh'),
    (lambda: OccupancyMap.from_grid(1, 1, 0.5, ORIGIN, [0], occupied_thresh=float('nan')),
     'occupied_thresh'),
    (lambda: OccupancyMap.from_grid(1, 1, 0.5, ORIGIN, [0], allow_unknown='yes'),
     'allow_unknown'),
    (lambda: OccupancyMap.from_values([[0.5]], 0.5), 'values'),
    (lambda: OccupancyMap.from_values([[float('nan')]], 0.5), 'values'),
    (lambda: OccupancyMap.from_values([0, 1], 0.5), 'values'),
    (lambda: OccupancyMap(np.zeros(3, dtype=bool), 0.5), 'obstacles'),
    (lambda: OccupancyMap([[0, 2]], 0.5), 'obstacles'),
    (lambda: OccupancyMap([[0]], 0.5, robot_radius_m=-0.1), 'robot_radius_m'),
    (lambda: OccupancyMap([[0]], 0.5, robot_radius_m=float('nan')), 'robot_radius_m'),
    (lambda: OccupancyMap([[0]], True), 'resolution'),
])
def test_bad_arguments_are_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_bad_query_points_are_named():
    occupancy = OccupancyMap(np.zeros((3, 3), dtype=bool), RESOLUTION, ORIGIN)
    with pytest.raises(ValueError, match='points'):
        occupancy.free([float('nan'), 0.0])
    with pytest.raises(ValueError, match='points'):
        occupancy.free([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match='b must be finite'):
        occupancy.line_of_sight([0.0, 0.0], [[1.0, 1.0], [float('inf'), 0.0]])
