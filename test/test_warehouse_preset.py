"""
The hex10_warehouse preset really tests obstacles: checked by an independent exact test.

The reference (segment_reference) reads the obstacle cells straight from the preset's PGM
and map YAML and tests segments against cells exactly, in Fractions; it shares no code with
the package's OccupancyMap, segments_blocked or World. At each target's prior mean and at
its true position, the views of its polar grid (ViewGrid, the views the planners choose
from) are classified:

* a view is blocked when the robot may not stand there: the view point touches (an edge or
  a corner is enough) an inflated cell, or the map's border or outside. Inflated cells are
  those whose centre lies within robot_radius_m of an obstacle cell's centre or of a cell
  just outside the map;
* or when the closed segment from the view to the target touches an obstacle cell other
  than the target's own cell (a target on a shelf is seen from the aisle), or the outside;
* a bearing (one direction from the target, all its rings) is hidden when at least 70 % of
  its views are blocked.

The preset must block at least 30 % of the views of at least three targets, and hide one
target from at least half of its bearings; and the package's World.allowed must agree with
the reference on every view (a segment through a cell's corner or along its edge is blocked
in both).
"""

from fractions import Fraction
import pathlib

from activeloc_ros.mission.config import load_mission
from activeloc_ros.solver.grid import ViewGrid
from activeloc_ros.world.world import World
import numpy as np
import pytest
from segment_reference import cell_of
from segment_reference import inflate
from segment_reference import read_trinary_map
from segment_reference import segment_touches

PRESET = pathlib.Path(__file__).resolve().parent.parent / 'config' / 'hex10_warehouse.yaml'
MIN_BLOCKED_SHARE = Fraction(3, 10)
MIN_TARGETS_BLOCKED = 3
HIDDEN_BEARING_SHARE = Fraction(7, 10)
MIN_HIDDEN_BEARINGS_SHARE = Fraction(1, 2)
CENTRES = ('prior_mean', 'true_position')


@pytest.fixture(scope='module')
def preset():
    """Return (mission, reference map dict with its inflated cells)."""
    mission = load_mission(str(PRESET))
    assert mission.map is not None, 'the preset has no map'
    ref = read_trinary_map(mission.map.path, allow_unknown=mission.map.allow_unknown)
    ref['inflated'] = inflate(ref['cells'], ref['shape'], mission.map.robot_radius_m,
                              ref['resolution'])
    return mission, ref


def standable(ref, point) -> bool:
    """Return whether the robot may stand at a world point (the reference's rule)."""
    return not segment_touches(ref['inflated'], point, point, ref['resolution'],
                               ref['origin'], shape=ref['shape'])


def view_blocked(ref, view, target) -> bool:
    """Return whether a view may not be taken: not standable, or no sight of the target."""
    if not standable(ref, view):
        return True
    own = cell_of(target, ref['resolution'], ref['origin'])
    return segment_touches(ref['cells'], view, target, ref['resolution'], ref['origin'],
                           spared=own, shape=ref['shape'])


@pytest.fixture(scope='module')
def classified(preset):
    """Return {centre: [(name, views (V, 2), blocked (rings, bearings) bool)]} by the reference."""
    mission, ref = preset
    out = {}
    for centre in CENTRES:
        rows = []
        for i, target in enumerate(mission.targets):
            point = tuple(float(v) for v in getattr(target, centre))
            grid = mission.target_grid(i)
            views = ViewGrid(grid).positions(point)
            blocked = [view_blocked(ref, tuple(float(v) for v in view), point)
                       for view in views]
            rows.append((target.name, views,
                         np.array(blocked).reshape(grid.rings, grid.bearings)))
        out[centre] = rows
    return out


def summary(rows) -> str:
    """Return 'name blocked/views (hidden bearings)' per target, for the messages."""
    return ', '.join(f'{name} {int(b.sum())}/{b.size} ({len(hidden_bearings(b))} hidden)'
                     for name, _, b in rows)


def hidden_bearings(blocked):
    """Return the bearing indices with at least HIDDEN_BEARING_SHARE of their views blocked."""
    rings = blocked.shape[0]
    return [a for a in range(blocked.shape[1])
            if Fraction(int(blocked[:, a].sum()), rings) >= HIDDEN_BEARING_SHARE]


def test_every_prior_mean_and_truth_lies_on_the_map(preset):
    mission, ref = preset
    height, width = ref['shape']
    for target in mission.targets:
        for centre in CENTRES:
            point = getattr(target, centre)
            row, column = cell_of(point, ref['resolution'], ref['origin'])
            assert 0 < row < height - 1 and 0 < column < width - 1, (target.name, centre, point)


def test_the_robot_start_is_standable(preset):
    mission, ref = preset
    assert standable(ref, tuple(mission.robot.start)), mission.robot.start


@pytest.mark.parametrize('centre', CENTRES)
def test_at_least_three_targets_lose_30_percent_of_their_views(classified, centre):
    rows = classified[centre]
    heavy = [name for name, _, b in rows
             if Fraction(int(b.sum()), b.size) >= MIN_BLOCKED_SHARE]
    assert len(heavy) >= MIN_TARGETS_BLOCKED, summary(rows)


@pytest.mark.parametrize('centre', CENTRES)
def test_a_target_is_hidden_from_at_least_half_of_its_bearings(classified, centre):
    rows = classified[centre]
    hidden = [name for name, _, b in rows
              if Fraction(len(hidden_bearings(b)), b.shape[1]) >= MIN_HIDDEN_BEARINGS_SHARE]
    assert hidden, summary(rows)


@pytest.mark.parametrize('centre', CENTRES)
def test_the_worlds_allowed_views_are_the_references(preset, classified, centre):
    mission, _ = preset
    world = World.from_mission(mission)
    disagree = []
    for i, (name, views, blocked) in enumerate(classified[centre]):
        point = np.array(getattr(mission.targets[i], centre), dtype=float)
        allowed = world.allowed(point, views)
        for v in np.flatnonzero(allowed == blocked.ravel()):
            disagree.append((name, int(v), views[v].tolist(), 'reference blocked'
                             if blocked.ravel()[v] else 'reference allowed'))
    assert not disagree, disagree


def test_the_world_reads_the_same_cells_and_start_as_the_reference(preset):
    mission, ref = preset
    world = World.from_mission(mission)
    assert {tuple(c) for c in np.argwhere(world.map.obstacles).tolist()} == ref['cells']
    assert {tuple(c) for c in np.argwhere(world.map.inflated).tolist()} == ref['inflated']
    assert bool(world.standable(np.array(mission.robot.start))) == standable(
        ref, tuple(mission.robot.start))
