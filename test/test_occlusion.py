"""
Occlusion in the sensor, the beliefs and the search, against independent computations.

The reference line of sight is written here with exact rationals (fractions.Fraction): a
closed segment from the camera to a point is blocked when it meets the closed square of an
obstacle cell other than the point's own, when the camera stands in an obstacle, or when
its bounding box reaches the map's border (the outside is unknown). Points lie on a 1/8 m
lattice, so the floats are the rationals. The belief updates are compared with plain loops,
and a target hidden behind a wall from the robot's side is searched for and found from the
other side.
"""

from fractions import Fraction
import itertools
import math

from activeloc_ros.estimation.detection import (
    detection_probability, fan_detection_probability, line_of_sight,
)
from activeloc_ros.estimation.sample_belief import SampleBelief
from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.estimation.target_belief import TargetBelief
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.perception.camera_sim import clutter_stream, in_sight, simulate_picture
from activeloc_ros.perception.stereo_detections import StereoIntrinsics
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.world.occupancy import OccupancyMap
from activeloc_ros.world.world import World
import numpy as np
import pytest

# A 24 x 16 m map at 1 m cells, origin at (0, 0): grid coordinates are world coordinates.
WIDTH, HEIGHT = 24, 16
OBSTACLES = np.zeros((HEIGHT, WIDTH), dtype=bool)
OBSTACLES[3:13, 11] = True  # a wall x in [11, 12], y in [3, 13]
OBSTACLES[6:8, 17:19] = True  # a block
OBSTACLES[12, 5] = True  # a shelf cell (a target there is seen when the way is clear)
WORLD = World(OccupancyMap(OBSTACLES, 1.0))
SENSOR = SensorConfig()
STEREO = StereoModel(SENSOR)


def _meets(a, b, col, row) -> bool:
    """Return whether the closed segment a-b meets the closed square of cell (row, col)."""
    t_low, t_high = Fraction(0), Fraction(1)
    for axis, low in ((0, col), (1, row)):
        d = b[axis] - a[axis]
        if d == 0:
            if not low <= a[axis] <= low + 1:
                return False
            continue
        t0, t1 = (low - a[axis]) / d, (low + 1 - a[axis]) / d
        t_low, t_high = max(t_low, min(t0, t1)), min(t_high, max(t0, t1))
    return t_low <= t_high


def reference_sees(camera, point) -> bool:
    """Return the exact line of sight from camera (2,) to point (2,) (module docstring)."""
    a = [Fraction(float(v)) for v in camera]
    b = [Fraction(float(v)) for v in point]
    if min(a[0], b[0]) <= 0 or min(a[1], b[1]) <= 0 or max(a[0], b[0]) >= WIDTH or \
            max(a[1], b[1]) >= HEIGHT:
        return False
    if OBSTACLES[math.floor(a[1]), math.floor(a[0])]:
        return False  # a camera in an obstacle sees nothing
    own = (math.floor(b[1]), math.floor(b[0]))
    for row, col in zip(*np.nonzero(OBSTACLES)):
        if (row, col) != own and _meets(a, b, col, row):
            return False
    return True


def _lattice_points(rng, n):
    """Return n points (n, 2) on the 1/8 m lattice inside the map."""
    return np.stack([rng.integers(1, 8 * WIDTH, n), rng.integers(1, 8 * HEIGHT, n)], 1) / 8.0


def test_the_reference_blocks_what_it_should():
    assert reference_sees((2.0, 8.0), (9.0, 8.0))
    assert not reference_sees((2.0, 8.0), (20.0, 8.0))  # through the wall
    assert not reference_sees((10.0, 2.0), (12.0, 4.0))  # through the wall's corner (11, 3)
    assert reference_sees((10.0, 1.0), (12.0, 3.0 - 1.0 / 8.0))  # just past it
    assert reference_sees((3.0, 10.0), (5.5, 12.5))  # into the shelf cell: its own
    assert not reference_sees((3.0, 10.0), (6.5, 13.5))  # past it: the shelf blocks
    assert not reference_sees((0.0, 5.0), (3.0, 5.0))  # the map's border


def test_line_of_sight_is_the_exact_segment_test():
    rng = np.random.default_rng(0)
    cameras, points = _lattice_points(rng, 3000), _lattice_points(rng, 3000)
    # corners and edges of the obstacles: the ties go to the blocked side
    corners = np.array([[11.0, 3.0], [12.0, 13.0], [17.0, 6.0], [19.0, 8.0], [5.0, 12.0]])
    cameras = np.concatenate([cameras, np.repeat([[3.0, 1.0], [20.0, 14.0]], 5, axis=0)])
    points = np.concatenate([points, corners, corners])
    # targets on shelves: points inside obstacle cells (their own cell spared), seen from
    # near and far, and cameras inside obstacle cells
    rows, cols = np.nonzero(OBSTACLES)
    pick = rng.integers(0, rows.size, 1500)
    inner = np.stack([cols[pick], rows[pick]], 1) + rng.integers(1, 8, (1500, 2)) / 8.0
    near = np.clip(inner + rng.integers(-24, 25, (1500, 2)) / 8.0, 0.125,
                   [WIDTH - 0.125, HEIGHT - 0.125])
    cameras = np.concatenate([cameras, near, _lattice_points(rng, 500), inner[:200]])
    points = np.concatenate([points, inner, inner[200:700], inner[:200] + 0.0])
    want = np.array([reference_sees(c, p) for c, p in zip(cameras, points)])
    assert 0.2 < want.mean() < 0.9  # both outcomes are exercised
    np.testing.assert_array_equal(line_of_sight(WORLD, cameras, points), want)
    np.testing.assert_array_equal(WORLD.sees(cameras, points), want)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_p_d_is_the_free_p_d_times_the_line_of_sight(mode):
    rng = np.random.default_rng(1)
    points = _lattice_points(rng, 400)
    centres = np.array([[2.0, 8.0], [14.5, 2.5], [22.0, 12.0], [8.0, 14.5]])
    headings = np.array([0.0, 2.2, -2.6, -0.9])
    free = detection_probability(STEREO, points, centres, headings, mode, 0.2)
    got = detection_probability(STEREO, points, centres, headings, mode, 0.2, world=WORLD)
    for k in range(len(centres)):
        sight = np.array([reference_sees(centres[k], p) for p in points])
        np.testing.assert_array_equal(got[k], free[k] * sight)
        assert np.any((free[k] > 0) & ~sight)  # the wall hides some of what is in view
    fan = fan_detection_probability(STEREO, points, centres, headings[:, None] + [0.0, 1.0],
                                    mode, 0.2, world=WORLD)
    fan_free = fan_detection_probability(STEREO, points, centres,
                                         headings[:, None] + [0.0, 1.0], mode, 0.2)
    for k in range(len(centres)):
        sight = np.array([reference_sees(centres[k], p) for p in points])
        np.testing.assert_array_equal(fan[k], fan_free[k] * sight)


def test_no_world_is_free_space_bit_for_bit():
    rng = np.random.default_rng(2)
    points = _lattice_points(rng, 200)
    for mode in ('gaussian', 'pixel'):
        a = detection_probability(STEREO, points, [[2.0, 8.0]], [0.3], mode, 0.1)
        b = detection_probability(STEREO, points, [[2.0, 8.0]], [0.3], mode, 0.1, world=None)
        assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize('dropout', [0.0, 0.5])
def test_a_miss_behind_a_wall_does_not_lower_the_samples_behind_it(dropout):
    # prior across the wall; the camera at x = 4 looks along +x through it
    x0, P0 = np.array([12.0, 8.0]), np.diag([16.0, 4.0])
    belief = SampleBelief(x0, P0, SENSOR, 'gaussian', n_samples=400, seed=3,
                          dropout=dropout, world=WORLD)
    x, w = belief.samples, belief.weights
    centre, heading = np.array([4.0, 8.0]), 0.0
    belief.miss(centre, heading)
    assert belief.n_resampled == 0  # the weights are the update's, not a resample's
    expected = []
    for xi, wi in zip(x, w):  # w_i (1 - p_d(x_i)), p_d = (1 - dropout) visible sees
        seen = bool(STEREO.visible(xi, centre, heading)) and reference_sees(centre, xi)
        expected.append(wi * (1.0 - (1.0 - dropout) * seen))
    expected = np.array(expected) / np.sum(expected)
    np.testing.assert_allclose(belief.weights, expected, rtol=1e-12, atol=0)
    behind = (x[:, 0] > 12.0) & (np.abs(x[:, 1] - 8.0) < 4.0)
    assert behind.sum() > 30
    # the samples behind the wall keep their share relative to each other and gain mass
    ratio = belief.weights[behind] / w[behind]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    assert ratio[0] > 1.0
    # ... though the view's field of view covers them (free space would lower them)
    assert np.all(STEREO.visible(x[behind & (x[:, 0] < 20.0)], centre, heading))


def test_the_target_belief_hands_its_world_to_every_sample_set():
    belief = TargetBelief([12.0, 8.0], np.diag([16.0, 4.0]), SENSOR, 'gaussian',
                          n_samples=200)
    assert belief.world is None and belief.samples.world is None
    belief.world = WORLD  # the map arrives
    assert belief.samples.world is WORLD
    restored = TargetBelief([12.0, 8.0], np.diag([16.0, 4.0]), SENSOR, 'gaussian',
                            n_samples=200, world=WORLD)
    state = belief.state()
    assert 'world' not in state and 'world' not in state['samples']
    restored.restore(state)
    assert restored.samples.world is WORLD
    p_free = TargetBelief([12.0, 8.0], np.diag([16.0, 4.0]), SENSOR, 'gaussian',
                          n_samples=200).detection_probability([4.0, 8.0], 0.0)
    assert belief.detection_probability([4.0, 8.0], 0.0) < p_free  # the wall hides some


def test_the_simulated_camera_never_detects_a_target_out_of_sight():
    intrinsics = StereoIntrinsics.from_sensor(SENSOR)
    rng = np.random.default_rng(4)
    truths = _lattice_points(rng, 40)
    counts = {True: 0, False: 0}
    for k in range(30):
        centre = _lattice_points(rng, 1)[0]
        heading = float(rng.uniform(-math.pi, math.pi))
        pic = simulate_picture(STEREO, intrinsics, truths, (centre, heading),
                               [np.random.default_rng([k, i]) for i in range(len(truths))],
                               np.random.default_rng(k), clutter_stream(k), mode='gaussian',
                               world=WORLD)
        for i, truth in enumerate(truths):
            visible = bool(STEREO.visible(truth, centre, heading))
            sight = reference_sees(centre, truth)
            assert (i in pic.detected) == (visible and sight)  # dropout 0, gaussian
            assert in_sight(STEREO, truth, centre, heading, WORLD) == (visible and sight)
            assert in_sight(STEREO, truth, centre, heading) == visible
            if visible:
                counts[sight] += 1
    assert counts[True] > 10 and counts[False] > 10  # both cases are exercised


# --- the search ---------------------------------------------------------------------------
# paper_single: prior N(0, 100 I), robot at (36, 0). A wall x in [-3, -1], y in [-15, 16]
# stands between the robot and the target at (-6, 1).
SEARCH_OBSTACLES = np.zeros((120, 120), dtype=bool)
SEARCH_OBSTACLES[45:76, 57:59] = True
SEARCH_WORLD = World(OccupancyMap(SEARCH_OBSTACLES, 1.0, (-60.0, -60.0, 0.0),
                                  robot_radius_m=0.5))
HIDDEN = np.array([-6.0, 1.0])


def _search(mission, seed, world, pictures):
    """Return the views [(position, heading, detected)] of a search loop, up to a detection."""
    target = mission.targets[0]
    belief = SampleBelief(target.prior_mean, target.prior_cov, mission.sensor, 'gaussian',
                          n_samples=1000, seed=seed, world=world)
    planner = SearchPlanner(mission, 'gaussian', world=world)
    stereo, intrinsics = StereoModel(mission.sensor), StereoIntrinsics.from_sensor(
        mission.sensor)
    position = np.array(mission.robot.start, dtype=float)
    views = []
    for k in range(pictures):
        view = planner.decide(0, belief.samples, belief.weights, position)
        if view is None:
            break
        # the sensor is always the world's: the wall hides the target whatever the planner
        pic = simulate_picture(stereo, intrinsics, HIDDEN[None], (view.position, view.heading),
                               [np.random.default_rng([seed, k])], np.random.default_rng(k),
                               clutter_stream(k), mode='gaussian', world=SEARCH_WORLD)
        views.append((view.position, view.heading, bool(pic.detected)))
        if pic.detected:
            break
        belief.miss(view.position, view.heading)
        position = view.position
    return views


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_a_target_hidden_behind_a_wall_from_one_side_is_found_from_another(seed):
    mission = load_mission('paper_single')
    views = _search(mission, seed, SEARCH_WORLD, 4)
    assert not views[0][2]  # the first view, from the robot's side, cannot see it
    assert views[0][0][0] > -1.0 and not reference_sees_search(views[0][0], HIDDEN)
    assert views[-1][2], f'not found in {len(views)} pictures: {views}'
    position = views[-1][0]
    assert SEARCH_WORLD.standable(position)
    # found from beyond the wall or past its ends, where the line of sight is free
    assert position[0] < -3.0 or abs(position[1] - 0.5) > 15.5
    # planning as if in free space (misses from the robot's side lower what the wall hides)
    # does not find it so soon
    assert not _search(mission, seed, None, 4)[-1][2]


def reference_sees_search(camera, point) -> bool:
    """Return the exact line of sight on the search map (the reference, shifted)."""
    shift = np.array([60.0, 60.0])
    a = [Fraction(float(v)) for v in np.asarray(camera) + shift]
    b = [Fraction(float(v)) for v in np.asarray(point) + shift]
    own = (math.floor(b[1]), math.floor(b[0]))
    for row, col in itertools.product(range(45, 76), range(57, 59)):
        if (row, col) != own and _meets(a, b, col, row):
            return False
    return True


def test_search_candidates_are_standable_and_reachable():
    mission = load_mission('paper_single')
    planner = SearchPlanner(mission, 'gaussian', world=SEARCH_WORLD)
    rng = np.random.default_rng(5)
    samples = rng.normal(0.0, 10.0, (500, 2))
    positions, _ = planner.candidates(0, samples, np.ones(500))
    assert np.all(SEARCH_WORLD.standable(positions))
    free = SearchPlanner(mission, 'gaussian').candidates(0, samples, np.ones(500))[0]
    assert not np.all(SEARCH_WORLD.standable(free))  # the wall and its margin remove some
