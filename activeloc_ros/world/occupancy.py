"""
Occupancy map: obstacles on a grid, inflated by the robot's radius, with exact lines of sight.

Grid frame: the map's origin (x, y, yaw) is the outer corner of cell (row 0, column 0), as in
a nav_msgs/OccupancyGrid (data[row * width + column], row 0 at the origin). Grid coordinates
g = R(-yaw) (p - (x, y)) / resolution count cells along the grid's x axis (columns, pointing
along yaw) and y axis (rows, 90 deg to its left). Cell (row, column) is the closed square
[column, column + 1] x [row, row + 1] of grid coordinates; world_to_cell takes floor(g).

Ties go to the blocked side: a segment (or a point) is blocked when it touches a blocked cell,
an edge or a corner being enough, and everything outside the map is blocked (nothing is known
there). So a point on the edge between a free and an occupied cell is not free, a point on the
map's border is not free, and free(p) is the same test as the degenerate segment (p, p).

Two grids: `obstacles` (cells at or above occupied_thresh, and unknown cells unless
allow_unknown) and `inflated` (cells whose centre lies within robot_radius_m of the centre of
an obstacle cell or of a cell outside the map). The robot's position and its straight moves
use the inflated grid; the camera's line of sight uses the obstacles themselves, because the
camera sees past the clearance the robot keeps: a view beside a wall may look along it.

Map files are read as nav2's map_server reads them (nav2_map_server map_io.cpp,
loadMapFromFile), so that a map built from the YAML file equals the one built from the
OccupancyGrid map_server publishes for it.
"""

import dataclasses
import hashlib
import math
import pathlib
from typing import Tuple

import numpy as np
from PIL import Image
from scipy import ndimage
import yaml

MODES = ('trinary', 'scale', 'raw')
"""The map file modes of map_server; trinary when a file names none."""
_REQUIRED_KEYS = ('image', 'resolution', 'origin', 'negate', 'occupied_thresh', 'free_thresh')
# map_server uses GraphicsMagick built with 16-bit quanta (Q16): an 8-bit sample v is the
# quantum 257 v, and a shade is quantum / 65535. The same arithmetic gives the same doubles,
# so a pixel on a threshold falls on the same side as in map_server.
_MAX_QUANTUM = 65535.0
_QUANTA_PER_8BIT = 257.0
# A radius that is a whole number of cells in decimal (0.15 m at 0.05 m is 2.9999999999999996
# cells) still covers the cell at that distance.
_RADIUS_SLACK = 1e-9
# Strips per batch of the segment test: bounds its temporaries (about 20 arrays of 8 bytes).
_STRIPS_PER_BATCH = 1 << 20


# --- checks -----------------------------------------------------------------------------


def _number(name, value) -> float:
    """Return value as a float, or raise ValueError naming the field if it is not finite."""
    if isinstance(value, (bool, np.bool_)):
        # bool is an int in Python: a flag where a number belongs is a mistake, not 0 or 1.
        raise ValueError(f'{name} must be a number, got {value!r}')
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
    if not math.isfinite(number):
        raise ValueError(f'{name} must be finite, got {value!r}')
    return number


def positive_number(name, value) -> float:
    """Return value as a float > 0, or raise ValueError naming the field."""
    number = _number(name, value)
    if number <= 0.0:
        raise ValueError(f'{name} must be > 0, got {number!r}')
    return number


def _non_negative(name, value) -> float:
    number = _number(name, value)
    if number < 0.0:
        raise ValueError(f'{name} must be >= 0, got {number!r}')
    return number


def _fraction(name, value) -> float:
    number = _number(name, value)
    if not 0.0 <= number <= 1.0:
        raise ValueError(f'{name} must lie in [0, 1], got {number!r}')
    return number


def _flag(name, value) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f'{name} must be True or False, got {value!r}')
    return bool(value)


def _count(name, value) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise ValueError(f'{name} must be an integer, got {value!r}')
    if value <= 0:
        raise ValueError(f'{name} must be > 0, got {value!r}')
    return int(value)


def _origin(value) -> Tuple[float, float, float]:
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f'origin must be [x, y, yaw], got {value!r}') from None
    if len(items) != 3:
        raise ValueError(f'origin must be [x, y, yaw] (3 numbers), got {value!r}')
    x, y, yaw = (_number(f'origin[{i}]', v) for i, v in enumerate(items))
    return x, y, yaw


def as_points(name, points) -> np.ndarray:
    """
    Return points as a float array (..., 2), or raise ValueError naming them.

    :param name: the argument's name, for the message.
    :param points: array-like (..., 2) of finite world coordinates.
    :return: float array (..., 2).
    """
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be numeric (..., 2), got {points!r}') from None
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f'{name} must have shape (..., 2), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} must be finite, got {arr.tolist()}')
    return arr


def _grid_values(name, values) -> np.ndarray:
    """Return occupancy values (H, W) as int16, or raise ValueError naming them."""
    arr = np.asarray(values)
    if arr.ndim != 2 or 0 in arr.shape:
        raise ValueError(f'{name} must be a non-empty (H, W) array, got shape {arr.shape}')
    if arr.dtype.kind == 'f':
        bad = ~np.isfinite(arr) | (arr != np.round(arr))
        if np.any(bad):
            raise ValueError(f'{name} must be integers -1 (unknown) or 0..100, got '
                             f'{arr[bad][:5].tolist()}')
    elif arr.dtype.kind not in 'iu':
        raise ValueError(f'{name} must be integers -1 (unknown) or 0..100, got dtype {arr.dtype}')
    bad = (arr < -1) | (arr > 100)
    if np.any(bad):
        raise ValueError(f'{name} must be -1 (unknown) or 0..100, got {arr[bad][:5].tolist()}')
    return arr.astype(np.int16)


# --- the map file pair ------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MapFile:
    """
    A map_server map (YAML file and image), read as map_server reads it.

    Attributes: values (H, W) int8, the OccupancyGrid values map_server publishes (-1 unknown,
    0..100), row 0 at the origin (the image's bottom row); resolution in m per cell; origin
    (x, y, yaw) of the outer corner of the bottom-left pixel; occupied_thresh and free_thresh;
    negate; mode (one of MODES); image, the image's path; sha256, of the YAML file's bytes
    and the image's (what a mission pins its map by).
    """

    values: np.ndarray
    resolution: float
    origin: Tuple[float, float, float]
    occupied_thresh: float
    free_thresh: float
    negate: bool
    mode: str
    image: pathlib.Path
    sha256: str = ''


def _yaml_number(name, value) -> float:
    # yaml-cpp (map_server) reads '5e-2', which YAML 1.1 (PyYAML) leaves a string.
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f'{name} must be a number, got {value!r}') from None
    return _number(name, value)


def _quanta(path: pathlib.Path):
    """
    Return an image's pixels as Q16 quanta and whether the last channel is alpha.

    :param path: the image file.
    :return: (float array (H, W, C), bool): C = 3 (RGB) or 4 (RGBA, alpha 65535 = opaque)
        for 8-bit images, C = 1 for 16-bit grey ones.
    """
    try:
        with Image.open(path) as image:
            image.load()
            if image.mode in ('I;16', 'I;16L', 'I;16B', 'I'):
                grey = np.asarray(image).astype(float)
                if grey.min(initial=0.0) < 0.0 or grey.max(initial=0.0) > _MAX_QUANTUM:
                    raise ValueError(f'image {str(path)!r}: 32-bit samples are not supported')
                return grey[..., None], False
            alpha = 'A' in image.mode or 'a' in image.mode or (
                image.mode == 'P' and 'transparency' in image.info)
            rgb = image.convert('RGBA' if alpha else 'RGB')
            return np.asarray(rgb).astype(float) * _QUANTA_PER_8BIT, alpha
    except FileNotFoundError:
        raise ValueError(f'image {str(path)!r} does not exist') from None
    except OSError as exc:
        raise ValueError(f'image {str(path)!r} cannot be read: {exc}') from None


def _pixel_values(quanta, alpha, mode, negate, occupied_thresh, free_thresh) -> np.ndarray:
    """
    Convert pixels to occupancy values as map_server's loadMapFromFile does.

    :param quanta: (H, W, C) Q16 quanta from _quanta, the image's top row first.
    :return: (H, W) int8 values, row 0 at the origin (the image's bottom row).
    """
    # Trinary averages alpha in with the colour (map_server: 'to preserve existing behavior').
    channels = quanta if (alpha and mode == 'trinary') else quanta[..., :3]
    shade = channels.sum(-1) / channels.shape[-1] / _MAX_QUANTUM
    occ = shade if negate else 1.0 - shade
    if mode == 'raw':
        # std::round (half away from zero) of the shade in 8-bit levels; raw ignores negate.
        level = shade * 255.0
        rounded = np.floor(level) + (level - np.floor(level) >= 0.5)
        values = np.where(rounded <= 100.0, rounded, -1.0)
    else:
        if mode == 'scale':
            # Between the thresholds, scale maps occupancy linearly onto 0..100 (std::rint).
            values = np.rint((occ - free_thresh) / (occupied_thresh - free_thresh) * 100.0)
        else:
            values = np.full(shade.shape, -1.0)
        values[occ > occupied_thresh] = 100.0
        values[occ < free_thresh] = 0.0
        if mode == 'scale' and alpha:
            values[quanta[..., 3] != _MAX_QUANTUM] = -1.0
    return np.ascontiguousarray(np.flipud(values)).astype(np.int8)


def read_map_file(path) -> MapFile:
    """
    Read a map_server map: the YAML file and the image it names.

    The keys are map_server's: image (relative to the YAML file's folder unless absolute),
    resolution, origin [x, y, yaw], negate (0/1 or a bool), occupied_thresh, free_thresh, and
    an optional mode (trinary by default, scale, raw). Other keys are ignored, as map_server
    does. The thresholds must satisfy 0 <= free_thresh < occupied_thresh <= 1 (map_saver's
    rule). A pixel becomes 100 when its occupancy exceeds occupied_thresh and 0 when it is
    below free_thresh (map_server's strict inequalities).

    :param path: the YAML file.
    :return: MapFile.
    :raises ValueError: naming the file and the field, for a missing or unreadable file, a
        missing key or a bad value.
    """
    path = pathlib.Path(path)
    try:
        raw = path.read_bytes()
        doc = yaml.safe_load(raw.decode('utf-8'))
    except FileNotFoundError:
        raise ValueError(f'map file {str(path)!r} does not exist') from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f'map file {str(path)!r} cannot be read: {exc}') from None
    if not isinstance(doc, dict):
        raise ValueError(f'map file {str(path)!r} must hold a mapping, got {doc!r}')
    try:
        map_file = _map_file(path, doc)
    except ValueError as exc:
        raise ValueError(f'map file {str(path)!r}: {exc}') from None
    try:
        image = map_file.image.read_bytes()
    except OSError as exc:  # read a moment ago: removed since
        raise ValueError(f'image {str(map_file.image)!r} cannot be read: {exc}') from None
    digest = hashlib.sha256(raw)
    digest.update(b'\0')
    digest.update(image)
    return dataclasses.replace(map_file, sha256=digest.hexdigest())


def _map_file(path: pathlib.Path, doc: dict) -> MapFile:
    missing = [key for key in _REQUIRED_KEYS if key not in doc]
    if missing:
        raise ValueError(f'missing {", ".join(missing)}')
    image = doc['image']
    if not isinstance(image, str) or not image:
        raise ValueError(f'image must be a file name, got {image!r}')
    resolution = positive_number('resolution', _yaml_number('resolution', doc['resolution']))
    origin = doc['origin']
    if not isinstance(origin, list) or len(origin) != 3:
        raise ValueError(f'origin must be [x, y, yaw], got {origin!r}')
    origin = tuple(_yaml_number(f'origin[{i}]', v) for i, v in enumerate(origin))
    negate = doc['negate']
    if negate not in (0, 1) or isinstance(negate, float):
        raise ValueError(f'negate must be 0, 1, true or false, got {negate!r}')
    occupied = _fraction('occupied_thresh', _yaml_number('occupied_thresh',
                                                         doc['occupied_thresh']))
    free = _fraction('free_thresh', _yaml_number('free_thresh', doc['free_thresh']))
    if not free < occupied:
        raise ValueError(f'free_thresh ({free!r}) must be below occupied_thresh ({occupied!r})')
    mode = doc.get('mode', 'trinary')
    if mode not in MODES:
        raise ValueError(f'mode must be one of {", ".join(MODES)}, got {mode!r}')
    image_path = path.parent / image  # an absolute image path replaces the folder
    quanta, alpha = _quanta(image_path)
    values = _pixel_values(quanta, alpha, mode, bool(negate), occupied, free)
    values.setflags(write=False)
    return MapFile(values, resolution, origin, occupied, free, bool(negate), mode, image_path)


# --- exact segment test -----------------------------------------------------------------


def _batches(counts):
    """Yield slices of consecutive segments holding about _STRIPS_PER_BATCH strips each."""
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        base = ends[start - 1] if start else 0
        stop = int(np.searchsorted(ends, base + _STRIPS_PER_BATCH, side='right'))
        stop = max(stop, start + 1)
        yield slice(start, stop)
        start = stop


def _strips_blocked(blocked, steep, u0, v0, u1, v1, spared=None):
    """
    Return, per segment (u0 <= u1, |v1 - v0| <= u1 - u0), whether a touched cell is blocked.

    spared: (N, 2) (row, column) per segment of a cell that does not block it, or None.
    """
    first = np.ceil(u0).astype(np.intp) - 1  # the strip ending at u0 touches it too (closed)
    count = np.floor(u1).astype(np.intp) - first + 1
    offsets = np.cumsum(count) - count
    seg = np.repeat(np.arange(len(u0)), count)
    strip = first[seg] + (np.arange(seg.size) - offsets[seg])
    s_u0, s_u1, s_v0, s_v1 = u0[seg], u1[seg], v0[seg], v1[seg]
    du = s_u1 - s_u0
    safe_du = np.where(du > 0.0, du, 1.0)
    v_lo, v_hi = np.minimum(s_v0, s_v1), np.maximum(s_v0, s_v1)

    def v_at(u):
        # The ends are used as given, and v is kept within them against rounding, so the
        # cells found never leave the segment's bounding box (inside the map, checked).
        inner = s_v0 + (u - s_u0) * (s_v1 - s_v0) / safe_du
        v = np.where(u == s_u0, s_v0, np.where(u == s_u1, s_v1, inner))
        return np.clip(v, v_lo, v_hi)

    va = v_at(np.maximum(s_u0, strip))
    vb = v_at(np.minimum(s_u1, strip + 1))
    low = np.ceil(np.minimum(va, vb)).astype(np.intp) - 1
    high = np.floor(np.maximum(va, vb)).astype(np.intp)
    s_steep = steep[seg]
    hit = np.zeros(seg.size, dtype=bool)
    # |slope| <= 1, so a strip of width 1 touches at most 3 cells across it.
    for step in range(3):
        across = np.minimum(low + step, high)
        rows = np.where(s_steep, strip, across)
        cols = np.where(s_steep, across, strip)
        cell_hit = blocked[rows, cols]
        if spared is not None:
            cell_hit &= (rows != spared[seg, 0]) | (cols != spared[seg, 1])
        hit |= cell_hit
    return np.logical_or.reduceat(hit, offsets)


def segments_blocked(blocked, start, end, spared=None) -> np.ndarray:
    """
    Return whether each closed segment touches a blocked cell or the outside of the grid.

    Exact supercover in grid coordinates: the segment is cut into strips one cell wide along
    its major axis, and in each strip every cell whose closed square meets the segment is
    looked at (an edge or a corner touched counts). A segment whose bounding box reaches the
    grid's border or beyond is blocked: the outside is unknown.

    :param blocked: (H, W) bool grid, True where blocked, [row, column].
    :param start: (N, 2) grid coordinates (x along columns, y along rows) of one end.
    :param end: (N, 2) grid coordinates of the other end; start == end tests a point.
    :param spared: (N, 2) int (row, column): per segment, one cell of the grid that does not
        block it (a target's own cell: a target on a shelf is seen from the aisle), or None.
    :return: (N,) bool, True where the segment is blocked.
    """
    blocked = np.asarray(blocked, dtype=bool)
    start = np.asarray(start, dtype=float).reshape(-1, 2)
    end = np.asarray(end, dtype=float).reshape(-1, 2)
    height, width = blocked.shape
    low, high = np.minimum(start, end), np.maximum(start, end)
    inside = ((low[:, 0] > 0.0) & (low[:, 1] > 0.0)
              & (high[:, 0] < width) & (high[:, 1] < height))
    out = ~inside
    index = np.flatnonzero(inside)
    if index.size == 0:
        return out
    x0, y0 = start[index, 0], start[index, 1]
    x1, y1 = end[index, 0], end[index, 1]
    steep = np.abs(y1 - y0) > np.abs(x1 - x0)
    u0, v0 = np.where(steep, y0, x0), np.where(steep, x0, y0)
    u1, v1 = np.where(steep, y1, x1), np.where(steep, x1, y1)
    flip = u1 < u0
    u0, u1 = np.where(flip, u1, u0), np.where(flip, u0, u1)
    v0, v1 = np.where(flip, v1, v0), np.where(flip, v0, v1)
    counts = np.floor(u1) - np.ceil(u0) + 2
    if spared is not None:
        spared = np.asarray(spared, dtype=np.intp).reshape(-1, 2)[index]
    for part in _batches(counts):
        out[index[part]] = _strips_blocked(blocked, steep[part], u0[part], v0[part],
                                           u1[part], v1[part],
                                           None if spared is None else spared[part])
    return out


def _inflate(obstacles, radius_cells) -> np.ndarray:
    """Return the cells within radius_cells (centre to centre) of an obstacle or the outside."""
    # A frame of obstacle cells stands for the outside, so the robot's disc stays on the map.
    framed = np.pad(obstacles, 1, constant_values=True)
    distance = ndimage.distance_transform_edt(~framed)[1:-1, 1:-1]
    return distance <= radius_cells + _RADIUS_SLACK


# --- the map ------------------------------------------------------------------------------


class OccupancyMap:
    """
    Obstacles on a grid, inflated by the robot's radius, in a world frame (module docstring).

    Attributes: obstacles (H, W) bool and inflated (H, W) bool, [row, column], read-only;
    resolution (m per cell); origin (x, y, yaw); robot_radius_m; shape (H, W).
    """

    def __init__(self, obstacles, resolution, origin=(0.0, 0.0, 0.0), robot_radius_m=0.0):
        """
        Build a map from an obstacle grid.

        :param obstacles: (H, W) bool (or 0/1) array, [row, column], row 0 at the origin.
        :param resolution: cell size in m, > 0.
        :param origin: (x, y, yaw) of the outer corner of cell (0, 0) and the grid's heading.
        :param robot_radius_m: inflation radius in m, >= 0.
        """
        grid = np.asarray(obstacles)
        if grid.ndim != 2 or 0 in grid.shape:
            raise ValueError(f'obstacles must be a non-empty (H, W) array, got shape {grid.shape}')
        if grid.dtype != bool:
            if not np.all((grid == 0) | (grid == 1)):
                raise ValueError('obstacles must be bool or 0/1')
            grid = grid.astype(bool)
        self.resolution = positive_number('resolution', resolution)
        self.origin = _origin(origin)
        self.robot_radius_m = _non_negative('robot_radius_m', robot_radius_m)
        self.obstacles = np.array(grid, dtype=bool)
        self.inflated = _inflate(self.obstacles, self.robot_radius_m / self.resolution)
        self.obstacles.setflags(write=False)
        self.inflated.setflags(write=False)
        yaw = self.origin[2]
        # Columns of _axes: the grid's x and y axes in the world (exactly the identity at yaw 0).
        self._axes = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        self._corner = np.array(self.origin[:2])

    @classmethod
    def from_values(cls, values, resolution, origin=(0.0, 0.0, 0.0), *, occupied_thresh=0.65,
                    allow_unknown=False, robot_radius_m=0.0):
        """
        Build a map from occupancy values: obstacles at or above occupied_thresh, and unknown.

        A value v (0..100) is an obstacle when v / 100 >= occupied_thresh; -1 (unknown) is one
        unless allow_unknown.

        :param values: (H, W) integers -1 or 0..100, [row, column], row 0 at the origin.
        :param resolution: cell size in m, > 0.
        :param origin: (x, y, yaw).
        :param occupied_thresh: in [0, 1].
        :param allow_unknown: whether unknown cells are free.
        :param robot_radius_m: inflation radius in m, >= 0.
        :return: OccupancyMap.
        """
        grid = _grid_values('values', values)
        threshold = _fraction('occupied_thresh', occupied_thresh)
        allow = _flag('allow_unknown', allow_unknown)
        # v / 100 compared with the threshold (not v with 100 t): 65 / 100 is the double 0.65.
        obstacles = grid / 100.0 >= threshold
        if not allow:
            obstacles |= grid == -1
        return cls(obstacles, resolution, origin, robot_radius_m)

    @classmethod
    def from_grid(cls, width, height, resolution, origin, data, *, occupied_thresh=0.65,
                  allow_unknown=False, robot_radius_m=0.0):
        """
        Build a map from the fields of a nav_msgs/OccupancyGrid.

        :param width: info.width (columns), > 0.
        :param height: info.height (rows), > 0.
        :param resolution: info.resolution in m.
        :param origin: (x, y, yaw) of info.origin (yaw about z from its quaternion).
        :param data: the width * height values, row by row from the origin.
        :param occupied_thresh: in [0, 1] (see from_values).
        :param allow_unknown: whether unknown cells are free.
        :param robot_radius_m: inflation radius in m, >= 0.
        :return: OccupancyMap.
        """
        width, height = _count('width', width), _count('height', height)
        flat = np.asarray(data)
        if flat.ndim != 1 or flat.size != width * height:
            raise ValueError(f'data must hold width * height = {width * height} values, '
                             f'got shape {flat.shape}')
        values = _grid_values('data', flat.reshape(height, width))
        return cls.from_values(values, resolution, origin,
                               occupied_thresh=occupied_thresh, allow_unknown=allow_unknown,
                               robot_radius_m=robot_radius_m)

    @classmethod
    def from_yaml(cls, path, *, allow_unknown=False, robot_radius_m=0.0):
        """
        Build a map from a map_server YAML file (read_map_file).

        The values are those map_server publishes for the file, and the file's own
        occupied_thresh is the obstacle threshold: the result equals from_grid of the
        published map with that threshold.

        :param path: the YAML file.
        :param allow_unknown: whether unknown cells are free.
        :param robot_radius_m: inflation radius in m, >= 0.
        :return: OccupancyMap.
        """
        map_file = read_map_file(path)
        return cls.from_values(map_file.values, map_file.resolution, map_file.origin,
                               occupied_thresh=map_file.occupied_thresh,
                               allow_unknown=allow_unknown, robot_radius_m=robot_radius_m)

    @property
    def shape(self) -> Tuple[int, int]:
        """Return (H, W): the grid's rows and columns."""
        return self.obstacles.shape

    # --- frames ---------------------------------------------------------------------------
    def world_to_grid(self, points) -> np.ndarray:
        """
        Return grid coordinates (..., 2) (x along columns, y along rows, in cells).

        :param points: (..., 2) finite world points.
        """
        p = as_points('points', points)
        return ((p - self._corner) @ self._axes) / self.resolution

    def grid_to_world(self, coords) -> np.ndarray:
        """
        Return world points (..., 2) of grid coordinates (..., 2).

        :param coords: (..., 2) grid coordinates (x along columns, y along rows).
        """
        g = as_points('coords', coords)
        return self._corner + (g * self.resolution) @ self._axes.T

    def world_to_cell(self, points) -> np.ndarray:
        """
        Return the cells (..., 2) int (row, column) holding world points; they may lie outside.

        :param points: (..., 2) finite world points.
        """
        g = np.floor(self.world_to_grid(points)).astype(np.intp)
        return g[..., ::-1].copy()

    def cell_to_world(self, cells) -> np.ndarray:
        """
        Return the world centres (..., 2) of cells (..., 2) (row, column).

        :param cells: (..., 2) integer (row, column).
        """
        rc = np.asarray(cells)
        return self.grid_to_world(rc[..., ::-1] + 0.5)

    # --- queries --------------------------------------------------------------------------
    def free(self, points) -> np.ndarray:
        """
        Return whether the robot may stand at each point: no inflated cell touched, on the map.

        :param points: (..., 2) finite world points.
        :return: (...,) bool.
        """
        g = self.world_to_grid(points)
        return ~segments_blocked(self.inflated, g, g).reshape(g.shape[:-1])

    def line_of_sight(self, a, b) -> np.ndarray:
        """
        Return whether each segment a-b stays on the map and touches no (uninflated) obstacle.

        The camera sees past the robot's clearance, so the obstacles themselves block, not the
        inflated grid. Both ends count: a point inside an obstacle cell sees nothing.

        :param a: (..., 2) world points (one point (2,) broadcasts against many b).
        :param b: (..., 2) world points.
        :return: bool array of the broadcast shape without the last axis.
        """
        return self._clear(self.obstacles, a, b)

    def sees(self, camera, points) -> np.ndarray:
        """
        Return whether a camera at each `camera` point sees each point: exact, own cell spared.

        line_of_sight, except that the point's own cell does not block: a target on a shelf
        (an occupied cell) is seen when the way to its cell is clear. A neighbour of that cell
        still blocks when the segment touches it, and a camera inside an obstacle sees nothing.

        :param camera: (..., 2) world points (one (2,) broadcasts against many points).
        :param points: (..., 2) world points.
        :return: bool array of the broadcast shape without the last axis.
        """
        ga, gb = np.broadcast_arrays(self.world_to_grid(as_points('camera', camera)),
                                     self.world_to_grid(as_points('points', points)))
        cells = np.floor(gb).astype(np.intp)[..., ::-1]
        blocked = segments_blocked(self.obstacles, ga, gb, spared=cells)
        # The camera's own cell is never spared (unless it is the point's): a camera in an
        # obstacle sees nothing.
        height, width = self.shape
        cam = np.floor(ga).astype(np.intp)[..., ::-1].reshape(-1, 2)
        on_map = ((cam[:, 0] >= 0) & (cam[:, 0] < height) & (cam[:, 1] >= 0)
                  & (cam[:, 1] < width))
        inside = np.zeros(len(cam), dtype=bool)
        inside[on_map] = self.obstacles[cam[on_map, 0], cam[on_map, 1]]
        return ~(blocked | inside).reshape(ga.shape[:-1])

    def segment_free(self, a, b) -> np.ndarray:
        """
        Return whether the robot may drive straight along each segment a-b (inflated grid).

        :param a: (..., 2) world points.
        :param b: (..., 2) world points.
        :return: bool array of the broadcast shape without the last axis.
        """
        return self._clear(self.inflated, a, b)

    def _clear(self, blocked, a, b):
        ga, gb = np.broadcast_arrays(self.world_to_grid(as_points('a', a)),
                                     self.world_to_grid(as_points('b', b)))
        return ~segments_blocked(blocked, ga, gb).reshape(ga.shape[:-1])
