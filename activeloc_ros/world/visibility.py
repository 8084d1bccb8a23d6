"""
Per-view visibility rasters: which cells a camera sees on an occupancy map, cached per view cell.

The rule. A camera at c sees a point p when all of these hold:

* p lies in a cell of the map (world_to_cell, floor); a point outside the map, or on its upper
  or right border (which belongs to no cell), is not visible;
* the camera's cell is on the map and is not an obstacle (OccupancyMap.line_of_sight: a point
  inside an obstacle cell sees nothing);
* the centre of p's cell lies within max_range_m of the centre of the camera's cell (distance
  <= max_range_m, the distance of the two centres in m);
* the closed segment from the centre of the camera's cell to the centre of p's cell touches no
  obstacle cell other than p's own cell, an edge or a corner being enough (the ties of
  OccupancyMap.line_of_sight). p's own cell does not block: a target on a shelf (an occupied
  cell) is seen when the way to its cell is clear. A neighbour of that cell still blocks when
  the segment touches it, also at the corner where the segment enters the target's cell.

For a target in a free cell this is exactly line_of_sight(centre of c's cell, centre of p's
cell); for one in an obstacle cell it is line_of_sight with that one cell made free.

Rounding. Both ends go to their cells' centres: every view in one cell shares one raster, and
every point in one cell shares one answer. Each end moves by at most half a cell along each axis
(sqrt(2) / 2 cell, under one cell of parallax), so every point of the rounded segment lies within
sqrt(2) / 2 cell of the matching point of the true segment c-p: for p in a free cell the answer
can differ from line_of_sight(c, p) only where an obstacle cell or the outside of the map comes
within sqrt(2) / 2 cell of the segment c-p, at the edges of shadows (tested).

The raster. From a cell centre, a cell centre t with t != c is seen unless an obstacle square
meets the segment; in the octant of t (in octant coordinates, t = (dx, dy) with 0 <= dy <= dx,
dx >= 1 counted in cells from c), an obstacle square in column X < dx meets the segment exactly
when the slope dy / dx lies in the closed interval of slopes its corners span, since the segment
crosses the whole column. Squares in t's own column touch it only on an exact diagonal, at a
corner that the neighbouring octant sees in an earlier column: a diagonal cell is tested in both
octants. So t is seen when the least column of an obstacle interval holding its slope is >= dx.
These least columns come from one segment tree over the sorted slopes of all 8 octants
(range-min updates, then a push down). Slopes are quotients of integers below 2^26, so equal
slopes give equal doubles and distinct ones differ by far more than rounding: the float
comparisons are the exact rational ones, and the raster is the exact segment test at every
cell centre in grid coordinates (tested against Fractions and against line_of_sight). At a
resolution that is not a power of two (0.05 m) the world centres themselves are rounded, so
line_of_sight called with world centres may put an exact tie (a segment through a corner) on
either side: 1 to 2 of 19400 segments on a 400 x 400 map differed, all of them such ties.
A raster costs O(cells + obstacles log cells) array work, once per view cell.
"""

import collections
import math

from activeloc_ros.world.occupancy import as_points, OccupancyMap, positive_number
import numpy as np

# Octants as (swap, sign of the column offset, sign of the row offset): in octant coordinates
# (u_x, u_y) a grid offset (dc, dr) is (sx dc, sy dr), or (sy dr, sx dc) when swapped.
_OCTANTS = tuple((swap, sx, sy) for swap in (False, True) for sx in (1, -1) for sy in (1, -1))
# No obstacle interval holds a slope: larger than every column.
_NONE = np.iinfo(np.int32).max


class VisibilityCache:
    """
    Visibility rasters of an OccupancyMap's obstacles, cached per view cell (module docstring).

    Attributes: map (the OccupancyMap), max_range_m (float or None: unlimited), cache_size,
    hits and misses (raster look-ups served from the cache and computed).
    """

    def __init__(self, occupancy: OccupancyMap, max_range_m=None, cache_size: int = 64):
        """
        Prepare the slope tables of a map.

        :param occupancy: OccupancyMap; its obstacles (not the inflated grid) block the view.
        :param max_range_m: the camera's range in m (> 0), or None for no limit.
        :param cache_size: how many rasters to keep (each holds one byte per cell), >= 1.
        """
        if not isinstance(occupancy, OccupancyMap):
            raise ValueError(f'occupancy must be an OccupancyMap, got {type(occupancy).__name__}')
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 1:
            raise ValueError(f'cache_size must be an integer >= 1, got {cache_size!r}')
        self.map = occupancy
        self.max_range_m = None if max_range_m is None else \
            positive_number('max_range_m', max_range_m)
        self.cache_size = cache_size
        self.hits = 0
        self.misses = 0
        self._rasters = collections.OrderedDict()
        height, width = occupancy.shape
        reach = max(height, width) - 1
        if self.max_range_m is not None:
            # Cells whose centre is in range are at most this many cells away along each axis.
            reach = min(reach, int(math.floor(self.max_range_m / occupancy.resolution)) + 1)
        self._reach = reach
        # Sorted distinct slopes dy / dx (1 <= dx <= reach, 0 <= dy <= dx) of one octant, and
        # the rank of each offset among them: the leaves of the segment tree, per octant.
        dx, dy = np.meshgrid(np.arange(reach + 1), np.arange(reach + 1), indexing='ij')
        inside = (dx >= 1) & (dy <= dx)
        slope = np.zeros(dx.shape)
        slope[inside] = dy[inside] / dx[inside]
        self._slopes = np.unique(slope[inside])
        self._rank = np.searchsorted(self._slopes, slope).astype(np.int32)
        self._empty = np.zeros(occupancy.shape, dtype=bool)
        self._empty.setflags(write=False)

    # --- rasters ----------------------------------------------------------------------------
    def view_cell(self, centre):
        """
        Return the cell (row, column) of a camera centre, or None where it is off the map.

        :param centre: (2,) world point.
        """
        c = as_points('centre', centre)
        if c.shape != (2,):
            raise ValueError(f'centre must have shape (2,), got {c.shape}')
        row, col = (int(v) for v in self.map.world_to_cell(c))
        height, width = self.map.shape
        if not (0 <= row < height and 0 <= col < width):
            return None
        return row, col

    def raster(self, centre) -> np.ndarray:
        """
        Return the read-only (H, W) bool raster of the cells a camera at centre sees.

        Computed from the centre of the camera's cell and cached (least recently used out).
        A camera off the map sees nothing (an all-False raster, not cached).

        :param centre: (2,) world point of the camera.
        :return: (H, W) bool, [row, column].
        """
        cell = self.view_cell(centre)
        if cell is None:
            return self._empty
        return self.cell_raster(cell)

    def cell_raster(self, cell) -> np.ndarray:
        """
        Return the read-only (H, W) bool raster seen from a cell's centre, from the cache.

        :param cell: (row, column) of a cell of the map.
        :return: (H, W) bool, [row, column].
        """
        height, width = self.map.shape
        try:
            row, col = (int(v) for v in cell)
        except (TypeError, ValueError):
            raise ValueError(f'cell must be (row, column), got {cell!r}') from None
        if not (0 <= row < height and 0 <= col < width):
            raise ValueError(f'cell must lie on the {height} x {width} map, got {cell!r}')
        key = (row, col)
        raster = self._rasters.get(key)
        if raster is not None:
            self.hits += 1
            self._rasters.move_to_end(key)
            return raster
        self.misses += 1
        raster = self._compute(row, col)
        raster.setflags(write=False)
        self._rasters[key] = raster
        if len(self._rasters) > self.cache_size:
            self._rasters.popitem(last=False)  # the least recently used
        return raster

    def _compute(self, row, col) -> np.ndarray:
        """Return the (H, W) raster seen from the centre of cell (row, col) (module docstring)."""
        obstacles = self.map.obstacles
        height, width = obstacles.shape
        out = np.zeros((height, width), dtype=bool)
        if obstacles[row, col]:
            return out
        reach = self._reach
        r0, r1 = max(0, row - reach), min(height, row + reach + 1)
        c0, c1 = max(0, col - reach), min(width, col + reach + 1)
        dr = np.arange(r0, r1)[:, None] - row
        dc = np.arange(c0, c1)[None, :] - col
        dr, dc = np.broadcast_arrays(dr, dc)
        in_range = np.ones(dr.shape, dtype=bool)
        if self.max_range_m is not None:
            distance = np.sqrt((dr * dr + dc * dc).astype(float)) * self.map.resolution
            in_range = distance <= self.max_range_m
        in_range[row - r0, col - c0] = False  # the camera's own cell: seen, set below
        # Each target's octant: the one it lies in, and for a diagonal also the swapped one.
        ax, ay = np.abs(dc), np.abs(dr)
        swap = ay > ax
        ux, uy = np.maximum(ax, ay), np.minimum(ax, ay)
        octant = swap * 4 + (dc < 0) * 2 + (dr < 0)
        target = np.flatnonzero(in_range)
        diagonal = target[(ax.ravel()[target] == ay.ravel()[target])]
        t_index = np.concatenate([target, diagonal])
        t_octant = np.concatenate([octant.ravel()[target], octant.ravel()[diagonal] + 4])
        t_ux = ux.ravel()[t_index]
        n = len(self._slopes)
        leaf = t_octant * n + self._rank[t_ux, uy.ravel()[t_index]]
        least = self._least_columns(obstacles[r0:r1, c0:c1], row - r0, col - c0, n)
        blocked = least[leaf] < t_ux
        seen = np.ones(dr.size, dtype=bool)
        seen[t_index[blocked]] = False
        seen &= in_range.ravel()
        seen[(row - r0) * (c1 - c0) + (col - c0)] = True
        out[r0:r1, c0:c1] = seen.reshape(dr.shape)
        return out

    def _least_columns(self, window, row, col, n) -> np.ndarray:
        """
        Return, per slope leaf (8 n,), the least column of an obstacle interval holding it.

        :param window: (h, w) bool obstacles around the camera, which sits at (row, col).
        :param n: slopes per octant.
        :return: (8 n,) int32, _NONE where no interval holds the slope.
        """
        rows, cols = np.nonzero(window)
        dr, dc = rows - row, cols - col
        starts, stops, values = [], [], []
        for k, (swap, sx, sy) in enumerate(_OCTANTS):
            big_x, big_y = (sy * dr, sx * dc) if swap else (sx * dc, sy * dr)
            # Only squares in 0 <= Y <= X + 1 reach slopes in [0, 1]; Y = X + 1 and the
            # square (0, 1) beside the camera touch the diagonal (slope 1) at a corner.
            keep = (big_x >= 1) & (big_y >= 0) & (big_y <= big_x + 1)
            x, y = big_x[keep].astype(float), big_y[keep].astype(float)
            low = np.where(y >= 1, (2.0 * y - 1.0) / (2.0 * x + 1.0), 0.0)
            high = np.minimum((2.0 * y + 1.0) / (2.0 * x - 1.0), 1.0)
            column = big_x[keep]
            if np.any((big_x == 0) & (big_y == 1)):
                low, high = np.append(low, 1.0), np.append(high, 1.0)
                column = np.append(column, 0)
            starts.append(np.searchsorted(self._slopes, low, side='left') + k * n)
            stops.append(np.searchsorted(self._slopes, high, side='right') + k * n)
            values.append(column)
        return _range_min(8 * n, np.concatenate(starts), np.concatenate(stops),
                          np.concatenate(values))

    # --- look-ups ---------------------------------------------------------------------------
    def cell_index(self, points) -> np.ndarray:
        """
        Return the flat index row * W + column (...,) of each point's cell, -1 off the map.

        A planner that scores many views against the same points computes this once and
        calls visible_index per view.

        :param points: (..., 2) finite world points.
        :return: (...,) int (intp).
        """
        cells = self.map.world_to_cell(as_points('points', points))
        height, width = self.map.shape
        rows, cols = cells[..., 0], cells[..., 1]
        inside = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
        return np.where(inside, rows * width + cols, -1)

    def visible_index(self, centre, index) -> np.ndarray:
        """
        Return whether a camera at centre sees the cells of cell_index (..., ) (-1: never).

        :param centre: (2,) world point of the camera.
        :param index: (...,) int flat cell indices from cell_index.
        :return: (...,) bool.
        """
        idx = np.asarray(index)
        if idx.dtype.kind not in 'iu':
            raise ValueError(f'index must hold integers, got dtype {idx.dtype}')
        size = self.map.obstacles.size
        if idx.size and (idx.min() < -1 or idx.max() >= size):
            raise ValueError(f'index must lie in -1..{size - 1}, got '
                             f'{idx.min()}..{idx.max()}')
        flat = self.raster(centre).ravel()
        return flat[np.maximum(idx, 0)] & (idx >= 0)

    def visible(self, centre, points) -> np.ndarray:
        """
        Return whether a camera at centre sees each point (module docstring's rule).

        :param centre: (2,) world point of the camera.
        :param points: (..., N, 2) world points.
        :return: (..., N) bool.
        """
        return self.visible_index(centre, self.cell_index(points))


def _range_min(size, starts, stops, values) -> np.ndarray:
    """
    Return out (size,) with out[i] the least value of the ranges [start, stop) holding i.

    A segment tree: each range is split into its O(log size) canonical nodes (all ranges at
    once, level by level), then every node passes its minimum down to its children.

    :param size: number of leaves.
    :param starts: (M,) int first leaf of each range.
    :param stops: (M,) int leaf after the last one (stop <= start: empty).
    :param values: (M,) int values.
    :return: (size,) int32, _NONE where no range holds the leaf.
    """
    leaves = 1
    while leaves < size:
        leaves *= 2
    tree = np.full(2 * leaves, _NONE, dtype=np.int32)
    keep = stops > starts
    low, high = starts[keep] + leaves, stops[keep] + leaves
    value = values[keep].astype(np.int32)
    while low.size:
        odd = (low & 1) == 1
        np.minimum.at(tree, low[odd], value[odd])
        low = low + odd
        odd = (high & 1) == 1
        high = high - odd
        np.minimum.at(tree, high[odd], value[odd])
        low, high = low >> 1, high >> 1
        keep = low < high
        low, high, value = low[keep], high[keep], value[keep]
    level = 1
    while level < leaves:
        children = tree[2 * level:4 * level].reshape(-1, 2)
        np.minimum(children, tree[level:2 * level, None], out=children)
        level *= 2
    return tree[leaves:leaves + size]
