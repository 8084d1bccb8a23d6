"""
An exact segment-against-cell test, independent of activeloc_ros.world, for the tests.

Tests import it (``from segment_reference import segment_touches, path_clear``; pytest puts
the test folder on sys.path, as for mission_harness) to check the package's answers about
obstacles: the robot's driven path, every picture's line of sight, which views are allowed.
It shares no code with the package: plain Python, cells as sets of (row, column), arithmetic
in fractions.Fraction, and a different walk (always column by column, where the package
cuts a segment into strips along its major axis).

Conventions (those of a nav_msgs/OccupancyGrid and of the package's module docstring):

* the map's origin (x, y, yaw) is the outer corner of cell (row 0, column 0); only yaw 0 is
  supported here (an exact rotation is not a Fraction);
* grid coordinates are gx = (x - origin_x) / resolution (columns), gy likewise (rows);
  cell (row, column) is the closed square [column, column + 1] x [row, row + 1];
* a closed segment touches a cell when it meets the closed square: an edge or a corner is
  enough. A segment a-a is the point a, so a point on an edge touches both cells;
* with a grid (or a shape), every cell outside [0, H) x [0, W) is blocked: a segment that
  reaches the map's border touches the outside.

Every float is converted with Fraction(x), exactly, so the only rounding is the package's.
"""

from fractions import Fraction
import math
import pathlib

from PIL import Image
import yaml


def _exact(value) -> Fraction:
    if isinstance(value, Fraction):
        return value
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f'coordinates must be finite, got {value!r}')
    return Fraction(number)


def _frame(resolution, origin):
    origin = tuple(origin)
    if len(origin) == 2:
        origin = origin + (0.0,)
    if len(origin) != 3:
        raise ValueError(f'origin must be (x, y) or (x, y, yaw), got {origin!r}')
    if float(origin[2]) != 0.0:
        raise ValueError(f'only yaw 0 is supported, got {origin[2]!r}')
    res = _exact(resolution)
    if res <= 0:
        raise ValueError(f'resolution must be > 0, got {resolution!r}')
    return res, _exact(origin[0]), _exact(origin[1])


def to_grid(point, resolution, origin):
    """Return the exact grid coordinates (gx, gy) of a world point (x, y)."""
    res, ox, oy = _frame(resolution, origin)
    return (_exact(point[0]) - ox) / res, (_exact(point[1]) - oy) / res


def _floor(value: Fraction) -> int:
    return value.numerator // value.denominator


def _ceil(value: Fraction) -> int:
    return -((-value.numerator) // value.denominator)


def touched_cells(ga, gb):
    """
    Return the set of cells (row, column) whose closed squares meet the segment ga-gb.

    :param ga: (gx, gy) exact grid coordinates (Fractions or ints) of one end.
    :param gb: the other end; ga == gb gives the cells touching that point (1, 2 or 4).
    """
    (x0, y0), (x1, y1) = ga, gb
    if x1 < x0:
        x0, y0, x1, y1 = x1, y1, x0, y0
    cells = set()
    # Columns c whose closed strip [c, c + 1] meets [x0, x1].
    for column in range(_ceil(x0) - 1, _floor(x1) + 1):
        lo, hi = max(x0, Fraction(column)), min(x1, Fraction(column + 1))
        if x1 == x0:
            ya, yb = y0, y1
        else:
            ya = y0 + (lo - x0) * (y1 - y0) / (x1 - x0)
            yb = y0 + (hi - x0) * (y1 - y0) / (x1 - x0)
        y_lo, y_hi = min(ya, yb), max(ya, yb)
        for row in range(_ceil(y_lo) - 1, _floor(y_hi) + 1):
            cells.add((row, column))
    return cells


def blocked_cells(grid):
    """
    Return (set of (row, column) that are True, (H, W)) of a 2-D grid (lists or an array).

    :param grid: rows of truthy/falsy values, row 0 at the map's origin.
    """
    rows = [list(row) for row in grid]
    width = len(rows[0]) if rows else 0
    if not rows or not width or any(len(row) != width for row in rows):
        raise ValueError('grid must be a non-empty rectangle')
    cells = {(r, c) for r, row in enumerate(rows) for c, value in enumerate(row) if value}
    return cells, (len(rows), width)


def _cells_and_shape(blocked, shape):
    if isinstance(blocked, (set, frozenset)):
        return blocked, shape
    cells, grid_shape = blocked_cells(blocked)
    if shape is not None and tuple(shape) != grid_shape:
        raise ValueError(f'shape {shape!r} is not that of the grid, {grid_shape!r}')
    return cells, grid_shape


def segment_touches(blocked, a, b, resolution, origin, spared=None, shape=None) -> bool:
    """
    Return whether the closed world segment a-b touches a blocked cell (exact).

    :param blocked: a set of (row, column) blocked cells, or a 2-D grid (True = blocked).
    :param a: (x, y) world point; floats are converted exactly (Fraction(x)).
    :param b: (x, y) world point; a == b tests the point.
    :param resolution: metres per cell.
    :param origin: (x, y) or (x, y, 0) of the outer corner of cell (0, 0).
    :param spared: a (row, column) cell that does not block (a target's own cell), or None.
    :param shape: (H, W): cells outside it block. Taken from the grid when one is given; a
        bare set without a shape has no outside.
    """
    cells, shape = _cells_and_shape(blocked, shape)
    ga, gb = to_grid(a, resolution, origin), to_grid(b, resolution, origin)
    spared = None if spared is None else tuple(spared)
    for cell in touched_cells(ga, gb):
        if cell == spared:
            continue
        if cell in cells:
            return True
        if shape is not None and not (0 <= cell[0] < shape[0] and 0 <= cell[1] < shape[1]):
            return True
    return False


def path_clear(blocked, waypoints, resolution, origin, shape=None) -> bool:
    """
    Return whether every straight leg between consecutive waypoints touches no blocked cell.

    One waypoint is a point test; no waypoint is clear. For the robot's path pass the
    inflated cells (inflate), for a line of sight the obstacles (and use segment_touches
    with the target's cell spared).

    :param blocked: a set of (row, column) blocked cells, or a 2-D grid.
    :param waypoints: sequence of (x, y) world points.
    """
    points = [tuple(p) for p in waypoints]
    if len(points) == 1:
        points = points * 2
    cells, shape = _cells_and_shape(blocked, shape)
    return not any(segment_touches(cells, p, q, resolution, origin, shape=shape)
                   for p, q in zip(points, points[1:]))


def first_blocked_leg(blocked, waypoints, resolution, origin, shape=None):
    """Return the index i of the first leg waypoints[i]-waypoints[i + 1] blocked, or None."""
    points = [tuple(p) for p in waypoints]
    cells, shape = _cells_and_shape(blocked, shape)
    for i, (p, q) in enumerate(zip(points, points[1:])):
        if segment_touches(cells, p, q, resolution, origin, shape=shape):
            return i
    return None


def cell_of(point, resolution, origin):
    """Return the cell (row, column) holding a world point: floor of its grid coordinates."""
    gx, gy = to_grid(point, resolution, origin)
    return _floor(gy), _floor(gx)


def inflate(cells, shape, radius_m, resolution):
    """
    Return the cells whose centre lies within radius_m of an obstacle's or the outside's.

    The outside is the ring of cells just beyond the map (row -1 or H, column -1 or W); it
    stands for everything beyond, which is farther. The radius and resolution are read as
    the decimals they print as (Fraction(repr(x))), so 0.15 m at 0.05 m is 3 cells.

    :param cells: set of obstacle cells (row, column).
    :param shape: (H, W).
    :param radius_m: the robot's radius in m, >= 0.
    :param resolution: m per cell.
    :return: set of (row, column) inside the map, the obstacles included.
    """
    height, width = shape
    radius = Fraction(repr(float(radius_m))) / Fraction(repr(float(resolution)))
    reach = _floor(radius)
    limit = radius * radius
    sources = set(cells)
    sources |= {(r, c) for r in (-1, height) for c in range(-1, width + 1)}
    sources |= {(r, -1) for r in range(height)} | {(r, width) for r in range(height)}
    offsets = [(dr, dc) for dr in range(-reach, reach + 1) for dc in range(-reach, reach + 1)
               if dr * dr + dc * dc <= limit]
    out = set()
    for r, c in sources:
        for dr, dc in offsets:
            rr, cc = r + dr, c + dc
            if 0 <= rr < height and 0 <= cc < width:
                out.add((rr, cc))
    return out


def read_trinary_map(yaml_path, allow_unknown=False):
    """
    Read a map_server trinary map's obstacle cells straight from its YAML file and image.

    A pixel's occupancy is (255 - p) / 255 (p / 255 when negate); above occupied_thresh it is
    an obstacle, below free_thresh free, between them unknown (an obstacle unless
    allow_unknown). Only 8-bit grey images in trinary mode are read.

    :param yaml_path: the map's YAML file.
    :return: dict with cells (set of (row, column), row 0 the image's bottom row), shape
        (H, W), resolution, origin (x, y, yaw).
    """
    yaml_path = pathlib.Path(yaml_path)
    doc = yaml.safe_load(yaml_path.read_text(encoding='utf-8'))
    if doc.get('mode', 'trinary') != 'trinary':
        raise ValueError(f'{yaml_path}: only trinary maps are read here')
    with Image.open(yaml_path.parent / doc['image']) as image:
        if image.mode != 'L':
            raise ValueError(f'{yaml_path}: only 8-bit grey images are read here')
        width, height = image.size
        pixels = image.tobytes()
    occupied = Fraction(repr(float(doc['occupied_thresh'])))
    free = Fraction(repr(float(doc['free_thresh'])))
    cells = set()
    for index, p in enumerate(pixels):
        occ = Fraction(p, 255) if doc['negate'] else Fraction(255 - p, 255)
        unknown = free <= occ <= occupied
        if occ > occupied or (unknown and not allow_unknown):
            top_row, column = divmod(index, width)
            cells.add((height - 1 - top_row, column))
    return {'cells': cells, 'shape': (height, width),
            'resolution': float(doc['resolution']),
            'origin': tuple(float(v) for v in doc['origin'])}
