"""
Write the hex10_warehouse preset's map: hex10's site with shelf rows and a loading bay.

Run from the repository root: ``python tools/make_warehouse_map.py``; it rewrites
config/maps/hex10_warehouse.pgm and .yaml (map_server's format, trinary: black occupied,
white free). The layout, at 1 m per cell over x in [-70, 360], y in [-140, 140]:

* racks of four shelf rows (2 m deep, 44 m long, 8 m apart) centred on the prior means of
  t1, t0 and t8, running along y, and on t2, running along x: a view across a row does not
  see the target, and the robot drives around the rows' ends;
* a loading bay around t9, walls 2 m thick on its west, north and south sides 10 m from
  the prior mean, open to the east: t9 is hidden from six of its ten bearings beyond 10 m;
* an outer wall around the site.
"""

import pathlib

import numpy as np
from PIL import Image
import yaml

RESOLUTION = 1.0
ORIGIN = (-70.0, -140.0)
SIZE = (280, 430)  # rows (y), columns (x)
HERE = pathlib.Path(__file__).resolve().parent.parent / 'config' / 'maps'


def _box(grid, x0, x1, y0, y1):
    """Mark the cells whose centres lie in [x0, x1] x [y0, y1] (world m) occupied."""
    xs = ORIGIN[0] + (np.arange(SIZE[1]) + 0.5) * RESOLUTION
    ys = ORIGIN[1] + (np.arange(SIZE[0]) + 0.5) * RESOLUTION
    cols = (xs >= x0) & (xs <= x1)
    rows = (ys >= y0) & (ys <= y1)
    grid[np.ix_(rows, cols)] = True


def obstacles() -> np.ndarray:
    """Return the occupied cells (rows from y = -140 up, columns from x = -70)."""
    grid = np.zeros(SIZE, dtype=bool)
    # Outer wall, 1 m thick.
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    # Racks along y at t1 (100, 0), t0 (200, 0), t8 (300, 0): rows at mu_x -16, -8, 8, 16.
    for mx in (100.0, 200.0, 300.0):
        for dx in (-16.0, -8.0, 8.0, 16.0):
            _box(grid, mx + dx - 1.0, mx + dx + 1.0, -22.0, 22.0)
    # A rack along x at t2 (150, 86.6): rows at mu_y -16, -8, 8, 16.
    my = 86.60254
    for dy in (-16.0, -8.0, 8.0, 16.0):
        _box(grid, 150.0 - 22.0, 150.0 + 22.0, my + dy - 1.0, my + dy + 1.0)
    # Loading bay around t9 (0, 0), open to +x.
    _box(grid, -12.0, -10.0, -12.0, 12.0)
    _box(grid, -12.0, 6.0, 10.0, 12.0)
    _box(grid, -12.0, 6.0, -12.0, -10.0)
    return grid


def main() -> None:
    """Write the map image and its YAML."""
    HERE.mkdir(parents=True, exist_ok=True)
    grid = obstacles()
    pixels = np.where(grid, 0, 254).astype(np.uint8)[::-1]  # image row 0 is the top (max y)
    Image.fromarray(pixels, mode='L').save(HERE / 'hex10_warehouse.pgm')
    meta = {'image': 'hex10_warehouse.pgm', 'mode': 'trinary', 'resolution': RESOLUTION,
            'origin': [ORIGIN[0], ORIGIN[1], 0.0], 'negate': 0, 'occupied_thresh': 0.65,
            'free_thresh': 0.25}
    (HERE / 'hex10_warehouse.yaml').write_text(
        "# The hex10_warehouse preset's map (tools/make_warehouse_map.py writes it).\n"
        + yaml.safe_dump(meta, sort_keys=False), encoding='utf-8')


if __name__ == '__main__':
    main()
