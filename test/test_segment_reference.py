"""
The independent segment-against-cell test (segment_reference) on hand-worked cases.

Every expected set of cells below was worked out by hand on squared paper (resolution 1 m,
origin at (0, 0) unless a test says otherwise), and a random sweep compares the column walk
with a plain clip of the segment against each cell's square.
"""

from fractions import Fraction
import random

from PIL import Image
import pytest
from segment_reference import cell_of
from segment_reference import first_blocked_leg
from segment_reference import inflate
from segment_reference import path_clear
from segment_reference import read_trinary_map
from segment_reference import segment_touches
from segment_reference import touched_cells

F = Fraction


def cells(a, b):
    """Return the cells touched by a-b (grid coordinates = world at resolution 1, origin 0)."""
    return touched_cells((F(a[0]), F(a[1])), (F(b[0]), F(b[1])))


def test_a_diagonal_through_two_corners_touches_all_four_cells_at_each():
    # y = x from (0.5, 0.5) to (2.5, 2.5) passes the corners (1, 1) and (2, 2).
    assert cells((0.5, 0.5), (2.5, 2.5)) == {
        (0, 0), (0, 1), (1, 0), (1, 1), (1, 2), (2, 1), (2, 2)}
    # Either direction, the same cells.
    assert cells((2.5, 2.5), (0.5, 0.5)) == cells((0.5, 0.5), (2.5, 2.5))


def test_a_segment_along_an_edge_touches_the_cells_on_both_sides():
    # y = 1 is the edge between rows 0 and 1.
    assert cells((0.5, 1), (2.5, 1)) == {(0, 0), (1, 0), (0, 1), (1, 1), (0, 2), (1, 2)}
    # x = 1 is the edge between columns 0 and 1.
    assert cells((1, 0.5), (1, 1.5)) == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_a_point_touches_one_two_or_four_cells():
    assert cells((0.5, 0.5), (0.5, 0.5)) == {(0, 0)}
    assert cells((1, 0.5), (1, 0.5)) == {(0, 0), (0, 1)}
    assert cells((1, 1), (1, 1)) == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_a_shallow_and_a_steep_diagonal_between_the_corners():
    # y = 0.2 + (x - 0.5) / 2: y(1) = 0.45, y(2) = 0.95, y(2.5) = 1.2.
    assert cells((0.5, 0.2), (2.5, 1.2)) == {(0, 0), (0, 1), (0, 2), (1, 2)}
    # The same turned: x = 0.2 + (y - 0.5) / 2, steeper than 45 deg.
    assert cells((0.2, 0.5), (1.2, 2.5)) == {(0, 0), (1, 0), (2, 0), (2, 1)}


def test_a_corner_touched_blocks_and_a_hair_beside_it_does_not():
    block = {(1, 1)}  # the square [1, 2] x [1, 2]
    # y = x + 1 passes the corner (1, 2) of the blocked cell.
    assert segment_touches(block, (0.5, 1.5), (1.5, 2.5), 1.0, (0.0, 0.0))
    # Shifted up by 2^-40 it passes above the corner.
    hair = 2.0 ** -40
    assert not segment_touches(block, (0.5, 1.5 + hair), (1.5, 2.5 + hair), 1.0, (0.0, 0.0))
    # ... and shifted down, it cuts the cell's corner.
    assert segment_touches(block, (0.5, 1.5 - hair), (1.5, 2.5 - hair), 1.0, (0.0, 0.0))


def test_the_spared_cell_does_not_block_but_its_neighbours_do():
    block = {(1, 1), (1, 2)}
    # From (0.5, 1.5) to the centre of (1, 1): only (1, 0) and (1, 1) are touched.
    assert not segment_touches(block, (0.5, 1.5), (1.5, 1.5), 1.0, (0, 0), spared=(1, 1))
    assert segment_touches(block, (0.5, 1.5), (1.5, 1.5), 1.0, (0, 0))
    # To the corner it shares with (1, 2): (1, 2) touched, and it is not spared.
    assert segment_touches(block, (0.5, 1.5), (2.0, 1.5), 1.0, (0, 0), spared=(1, 1))


def test_the_outside_blocks_when_the_shape_is_known():
    empty = [[False] * 3 for _ in range(3)]
    assert not segment_touches(empty, (0.5, 0.5), (2.5, 2.5), 1.0, (0, 0))
    assert segment_touches(empty, (0.0, 1.5), (0.0, 1.5), 1.0, (0, 0))  # on the border
    assert segment_touches(empty, (0.5, 0.5), (3.0, 0.5), 1.0, (0, 0))  # reaches x = 3
    assert segment_touches(empty, (0.5, 0.5), (0.5, -1.0), 1.0, (0, 0))  # leaves the map
    # A bare set has no outside unless given a shape.
    assert not segment_touches(set(), (0.0, 1.5), (0.0, 1.5), 1.0, (0, 0))
    assert segment_touches(set(), (0.0, 1.5), (0.0, 1.5), 1.0, (0, 0), shape=(3, 3))


def test_resolution_and_origin_place_the_cells():
    # At 0.5 m per cell from (-1.5, 2.0): x = -1.5 + 0.5 column, y = 2.0 + 0.5 row.
    assert cell_of((-1.25, 2.25), 0.5, (-1.5, 2.0, 0.0)) == (0, 0)
    assert cell_of((0.0, 3.0), 0.5, (-1.5, 2.0)) == (2, 3)
    block = {(2, 3)}  # the square x in [0, 0.5], y in [3, 3.5]
    assert segment_touches(block, (-1.0, 3.75), (0.0, 3.5), 0.5, (-1.5, 2.0))  # its corner
    assert not segment_touches(block, (-1.0, 3.75), (-0.01, 3.5), 0.5, (-1.5, 2.0))
    with pytest.raises(ValueError, match='yaw'):
        segment_touches(block, (0, 0), (1, 1), 0.5, (-1.5, 2.0, 0.3))


def test_a_path_around_a_block_is_clear_and_a_short_cut_is_not():
    grid = [[False] * 5 for _ in range(5)]
    grid[2][2] = True  # the square [2, 3] x [2, 3]
    around = [(0.5, 2.5), (0.5, 4.5), (4.5, 4.5), (4.5, 2.5)]
    assert path_clear(grid, around, 1.0, (0, 0))
    assert first_blocked_leg(grid, around, 1.0, (0, 0)) is None
    cut = [(0.5, 2.5), (1.5, 2.5), (4.5, 2.5)]
    assert not path_clear(grid, cut, 1.0, (0, 0))
    assert first_blocked_leg(grid, cut, 1.0, (0, 0)) == 1
    assert path_clear(grid, [(0.5, 0.5)], 1.0, (0, 0))  # one waypoint: the point
    assert not path_clear(grid, [(2.5, 2.5)], 1.0, (0, 0))
    # The same with a set of cells and a shape: the border blocks.
    assert not path_clear({(2, 2)}, [(0.5, 0.5), (5.0, 0.5)], 1.0, (0, 0), shape=(5, 5))


def test_inflation_covers_cells_within_the_radius_and_the_map_border():
    # One obstacle in the middle of a 7 x 7 map.
    assert inflate({(3, 3)}, (7, 7), 0.5, 1.0) == {(3, 3)}
    border = {(r, c) for r in range(7) for c in range(7) if r in (0, 6) or c in (0, 6)}
    plus = {(3, 3), (2, 3), (4, 3), (3, 2), (3, 4)}
    assert inflate({(3, 3)}, (7, 7), 1.0, 1.0) == plus | border
    # sqrt(2) cells: the 3 x 3 block; 0.15 m at 0.05 m is 3 cells (the decimals).
    block = {(3 + dr, 3 + dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1)}
    assert inflate({(3, 3)}, (7, 7), 2 ** 0.5 + 1e-12, 1.0) - border == block - border
    assert (4, 6) in inflate({(4, 3)}, (9, 13), 0.15, 0.05)
    assert (4, 7) not in inflate({(4, 3)}, (9, 13), 0.15, 0.05)


def test_a_trinary_map_is_read_bottom_row_first(tmp_path):
    # Image rows top first: black occupied, 128 unknown (occupancy 127/255), 254 free.
    pixels = [[0, 254, 254],
              [254, 128, 254]]
    Image.frombytes('L', (3, 2), bytes(sum(pixels, []))).save(tmp_path / 'm.pgm')
    (tmp_path / 'm.yaml').write_text(
        'image: m.pgm\nresolution: 0.5\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n'
        'occupied_thresh: 0.65\nfree_thresh: 0.25\n', encoding='utf-8')
    known = read_trinary_map(tmp_path / 'm.yaml', allow_unknown=True)
    assert known['cells'] == {(1, 0)} and known['shape'] == (2, 3)
    assert known['resolution'] == 0.5 and known['origin'] == (-1.0, 2.0, 0.0)
    assert read_trinary_map(tmp_path / 'm.yaml')['cells'] == {(1, 0), (0, 1)}


def clip_meets_square(a, b, column, row):
    """Return whether segment a-b meets the closed square of a cell (Liang-Barsky, exact)."""
    t_low, t_high = F(0), F(1)
    for axis, low in ((0, column), (1, row)):
        start, delta = a[axis], b[axis] - a[axis]
        if delta == 0:
            if not low <= start <= low + 1:
                return False
            continue
        t0, t1 = (low - start) / delta, (low + 1 - start) / delta
        t_low, t_high = max(t_low, min(t0, t1)), min(t_high, max(t0, t1))
    return t_low <= t_high


def test_the_column_walk_is_the_clip_of_every_cell_on_random_segments():
    rng = random.Random(15)
    for _ in range(400):
        # Quarter-cell coordinates: many ends, edges and corners exactly on the lines.
        a = (F(rng.randint(0, 24), 4), F(rng.randint(0, 24), 4))
        b = (F(rng.randint(0, 24), 4), F(rng.randint(0, 24), 4))
        expected = {(r, c) for r in range(-1, 8) for c in range(-1, 8)
                    if clip_meets_square(a, b, c, r)}
        assert touched_cells(a, b) == expected, (a, b)
