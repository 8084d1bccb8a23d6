"""
Mission figures on a map: the obstacles are drawn where the map has them.

The figure is read back as pixels (PIL) and each cell of a small hand-made map is looked up
where matplotlib put its centre: obstacle cells must be dark grey, the robot's margin light
grey, free cells neither. The map is placed by hand arithmetic (origin, resolution, yaw),
not by the package's frames.
"""

import math
from types import SimpleNamespace

from activeloc_ros.mission.config import load_mission
from activeloc_ros.plotting import draw_mission, MARGIN_GREY, OBSTACLE_GREY, plot_mission
from activeloc_ros.plotting import pyplot
import numpy as np
from PIL import Image
import pytest
import yaml

ROWS, COLUMNS = 40, 60
RESOLUTION = 0.5
ORIGIN = (-5.0, -3.0)
BLOCK_ROWS, BLOCK_COLUMNS = range(10, 20), range(20, 30)  # x in [5, 10], y in [2, 7]
RADIUS_M = 1.0  # two cells of margin
OBSTACLE = round(OBSTACLE_GREY * 255)
MARGIN = round(MARGIN_GREY * 255)


def obstacle_grid():
    """Return the obstacle cells (rows from the origin up) of the test map."""
    grid = np.zeros((ROWS, COLUMNS), dtype=bool)
    grid[np.ix_(BLOCK_ROWS, BLOCK_COLUMNS)] = True
    grid[30:33, 5:8] = True  # a small second block, off the centre line
    return grid


def write_map_mission(folder, yaw=0.0):
    """Write the test map (PGM + YAML) and a mission using it; return the mission's path."""
    pixels = np.where(obstacle_grid(), 0, 254).astype(np.uint8)[::-1]  # image top = last row
    Image.fromarray(pixels, mode='L').save(folder / 'map.pgm')
    (folder / 'map.yaml').write_text(yaml.safe_dump({
        'image': 'map.pgm', 'mode': 'trinary', 'resolution': RESOLUTION,
        'origin': [ORIGIN[0], ORIGIN[1], yaw], 'negate': 0, 'occupied_thresh': 0.65,
        'free_thresh': 0.25}), encoding='utf-8')
    mission = {
        'name': 'plot_map',
        'robot': {'start': [-2.0, 0.0]},
        'map': {'file': 'map.yaml', 'robot_radius_m': RADIUS_M},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 12.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]],
             'true_position': [0.5, 12.5]},
            {'name': 'b', 'prior_mean': [18.0, 3.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]],
             'true_position': [18.5, 2.5]},
        ],
    }
    path = folder / 'mission.yaml'
    path.write_text(yaml.safe_dump(mission), encoding='utf-8')
    return path


def fake_result(mission, path=((-2.0, 0.0), (2.0, 10.0), (18.0, 12.0), (18.0, 6.0))):
    """
    Return what draw_mission reads of a MissionResult (direct_loop), without running one.

    The default path goes around the block and ends near target b.
    """
    targets = [SimpleNamespace(name=t.name, true_position=list(t.true_position),
                               final_estimate=[t.true_position[0] + 0.1, t.true_position[1]],
                               covariance=[[0.01, 0.0], [0.0, 0.01]], error_m=0.1,
                               status='localized')
               for t in mission.targets]
    return SimpleNamespace(planner='dp', targets=targets, distance_m=40.0, objective_H=1.0,
                           path=[list(p) for p in path])


def render(tmp_path, mission, name='figure.png'):
    """Draw the mission on a figure, save it; return (pixels (H, W, 3), to_pixel, map, ax)."""
    plt = pyplot()
    fig = plt.figure(figsize=(6, 5), dpi=100)
    ax = fig.add_subplot()
    drew = draw_mission(ax, mission, fake_result(mission))
    fig.canvas.draw()
    transform = ax.transData
    png = tmp_path / name
    fig.savefig(png, dpi=fig.dpi)
    plt.close(fig)
    pixels = np.asarray(Image.open(png).convert('RGB')).astype(int)

    def to_pixel(x, y):
        px, py = transform.transform((x, y))
        return pixels.shape[0] - 1 - int(math.floor(py)), int(math.floor(px))

    return pixels, to_pixel, drew, ax


def is_grey(pixel, level):
    """Return whether an RGB pixel is the grey `level` (0..255), within 2 levels."""
    return all(abs(int(c) - level) <= 2 for c in pixel)


def cell_centre(row, column, yaw):
    """Return the world centre of a cell by hand: origin + R(yaw) (column + 1/2, row + 1/2) res."""
    gx, gy = (column + 0.5) * RESOLUTION, (row + 0.5) * RESOLUTION
    return (ORIGIN[0] + math.cos(yaw) * gx - math.sin(yaw) * gy,
            ORIGIN[1] + math.sin(yaw) * gx + math.cos(yaw) * gy)


def margin_cells():
    """Return the cells within RADIUS_M (centre to centre) of an obstacle or the outside."""
    obstacles = obstacle_grid()
    reach = int(RADIUS_M / RESOLUTION)
    margin = np.zeros_like(obstacles)
    for r in range(ROWS):
        for c in range(COLUMNS):
            near_edge = min(r + 1, c + 1, ROWS - r, COLUMNS - c) <= reach
            rs, cs = slice(max(r - reach, 0), r + reach + 1), slice(max(c - reach, 0),
                                                                    c + reach + 1)
            near = any((rr - r) ** 2 + (cc - c) ** 2 <= reach ** 2
                       for rr, cc in np.argwhere(obstacles[rs, cs]) + (rs.start, cs.start))
            margin[r, c] = (near or near_edge) and not obstacles[r, c]
    return margin


@pytest.mark.parametrize('yaw', [0.0, math.pi / 2])
def test_obstacle_cells_are_drawn_dark_and_the_margin_light(tmp_path, yaw):
    mission = load_mission(str(write_map_mission(tmp_path, yaw)))
    pixels, to_pixel, drew, _ = render(tmp_path, mission)
    assert drew is not None
    obstacles, margin = obstacle_grid(), margin_cells()
    counts = {'obstacle': [0, 0], 'margin': [0, 0], 'free': [0, 0]}
    for r in range(ROWS):
        for c in range(COLUMNS):
            row, column = to_pixel(*cell_centre(r, c, yaw))
            pixel = pixels[row, column]
            kind = 'obstacle' if obstacles[r, c] else 'margin' if margin[r, c] else 'free'
            counts[kind][0] += 1
            if kind == 'free':
                counts[kind][1] += is_grey(pixel, OBSTACLE) or is_grey(pixel, MARGIN)
            else:
                counts[kind][1] += is_grey(pixel, OBSTACLE if kind == 'obstacle' else MARGIN)
    # Lines drawn over the map (grid, ellipses, the path) may cover a few cell centres.
    assert counts['obstacle'][1] >= 0.95 * counts['obstacle'][0], counts
    assert counts['margin'][1] >= 0.9 * counts['margin'][0], counts
    assert counts['free'][1] <= 0.01 * counts['free'][0], counts
    # The block's first column is dark, the cell left of it margin: placed to the cell.
    for r in (12, 15, 17):
        assert is_grey(pixels[to_pixel(*cell_centre(r, 20, yaw))], OBSTACLE)
        assert is_grey(pixels[to_pixel(*cell_centre(r, 19, yaw))], MARGIN)
        assert not is_grey(pixels[to_pixel(*cell_centre(r, 17, yaw))], OBSTACLE)


def test_a_mission_without_a_map_draws_no_image(tmp_path):
    mission = load_mission('hex10')
    plt = pyplot()
    fig, ax = plt.subplots()
    assert draw_mission(ax, mission, fake_result(mission, [mission.robot.start])) is None
    assert not ax.images and 'map' not in ax.get_title()
    plt.close(fig)


def test_a_map_gone_since_loading_is_named_and_the_rest_drawn(tmp_path):
    mission = load_mission(str(write_map_mission(tmp_path)))
    (tmp_path / 'map.pgm').unlink()
    pixels, to_pixel, drew, ax = render(tmp_path, mission)
    assert drew is None and not ax.images
    assert 'map not drawn' in ax.get_title() and 'map.pgm' in ax.get_title()
    assert not is_grey(pixels[to_pixel(*cell_centre(15, 25, 0.0))], OBSTACLE)
    plot_mission(mission, fake_result(mission), tmp_path / 'mission.png')  # no exception
    assert (tmp_path / 'mission.png').stat().st_size > 0


def test_plot_mission_writes_the_map_and_names_it_in_the_legend(tmp_path, monkeypatch):
    from matplotlib.figure import Figure
    mission = load_mission(str(write_map_mission(tmp_path)))
    saved = []
    save = Figure.savefig
    monkeypatch.setattr(Figure, 'savefig', lambda fig, *a, **k: (
        saved.append([t.get_text() for ax in fig.axes for t in ax.get_legend().get_texts()]),
        save(fig, *a, **k)))
    plot_mission(mission, fake_result(mission), tmp_path / 'mission.png')
    assert 'obstacle' in saved[0] and 'robot radius margin' in saved[0]
    pixels = np.asarray(Image.open(tmp_path / 'mission.png').convert('RGB')).astype(int)
    dark = np.all(np.abs(pixels - OBSTACLE) <= 2, axis=-1)
    # The two blocks (109 cells) at several pixels per cell.
    assert dark.sum() > 109 * 4
    # A margin thinner than a cell is not named; a free-space mission's legend names no map.
    saved.clear()
    warehouse = load_mission('hex10_warehouse')
    plot_mission(warehouse, fake_result(warehouse), tmp_path / 'warehouse.png')
    assert 'obstacle' in saved[0] and 'robot radius margin' not in saved[0]
    saved.clear()
    hex10 = load_mission('hex10')
    plot_mission(hex10, fake_result(hex10), tmp_path / 'hex10.png')
    assert 'obstacle' not in saved[0]
