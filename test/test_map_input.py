"""
Obstacles on the ROS side: the ``map`` input, the robot around walls, occlusion, unreachable goals.

* conversions: nav_msgs/OccupancyGrid -> OccupancyMap against small grids worked by hand
  (which cells are obstacles for a threshold and allow_unknown, where a rotated origin puts a
  cell), and one clear ValueError per kind of bad message;
* the nodes take the mission's map at start, and a ``map`` message replaces it; a bad one is
  refused (status ``<node>/map`` result ``refused`` naming the reason) and the node keeps
  the map it had;
* robot_sim drives around a wall, never into it: its driven path (start, waypoints, end) is
  checked against the inflated obstacle cells and every leg between two published true
  poses against the obstacle cells, with the exact reference ``segment_reference``
  (fractions, no code of activeloc_ros.world); a goal inside a wall is not driven to
  (``goal_aborted``, 'no path');
* the stereo sensor reports ``occluded`` for a target behind a wall (and ``hit`` once the
  map is taken away);
* the planner gives up a goal not reached within ``goal_timeout_s`` (the view is unreachable
  for that target) and decides the next one, at once and elsewhere.

Real rclpy and DDS on this host (``conftest.py``), a fresh Context per test, waits on futures
with deadlines.
"""

import array
import math
import pathlib

from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    occupancy_grid_message, occupancy_grid_to_map, pose2d_to_pose_stamped,
    pose_stamped_to_pose2d, status_values, yaw_to_quaternion,
)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, Quaternion
import mission_harness as h
from nav_msgs.msg import OccupancyGrid
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
import segment_reference as ref
from std_msgs.msg import String
import yaml

pytestmark = pytest.mark.ros

O, F, U = 100, 0, -1  # occupied, free, unknown


# --- conversions ------------------------------------------------------------------------
def _grid(rows, resolution=1.0, origin=(0.0, 0.0), yaw=0.0, frame='map'):
    """Build an OccupancyGrid field by field; rows[0] is row 0 (at the origin)."""
    msg = OccupancyGrid()
    msg.header.frame_id = frame
    msg.info.height, msg.info.width = len(rows), len(rows[0])
    msg.info.resolution = float(resolution)
    msg.info.origin.position.x, msg.info.origin.position.y = map(float, origin)
    msg.info.origin.orientation = yaw_to_quaternion(yaw)
    msg.data = array.array('b', [v for row in rows for v in row])
    return msg


def test_a_small_grid_has_the_obstacles_worked_by_hand():
    # row 0: free, occupied, unknown; row 1: 64 and 65 % around the 0.65 threshold, 0.
    msg = _grid([[F, O, U], [64, 65, F]], resolution=0.5, origin=(1.0, 2.0))
    m = occupancy_grid_to_map(msg)
    assert m.shape == (2, 3) and m.resolution == 0.5 and m.origin == (1.0, 2.0, 0.0)
    assert m.obstacles.tolist() == [[False, True, True], [False, True, False]]
    m = occupancy_grid_to_map(msg, allow_unknown=True)
    assert m.obstacles.tolist() == [[False, True, False], [False, True, False]]
    m = occupancy_grid_to_map(msg, occupied_thresh=0.64, allow_unknown=True)
    assert m.obstacles.tolist() == [[False, True, False], [True, True, False]]
    # Cell (row 1, column 2) spans x in [2.0, 2.5], y in [2.5, 3.0].
    assert m.world_to_cell(np.array([2.25, 2.75])).tolist() == [1, 2]
    assert m.free(np.array([2.25, 2.75])) and not m.free(np.array([1.75, 2.25]))
    # Inflated by 1 m (one cell): the obstacle's four side neighbours (their centres 1 cell
    # away; the diagonal ones sqrt(2)) and the border cells (the outside is an obstacle).
    rows = [[F] * 7 for _ in range(7)]
    rows[3][3] = O
    m = occupancy_grid_to_map(_grid(rows), robot_radius_m=1.0)
    expected = {(r, c) for r in range(7) for c in range(7) if r in (0, 6) or c in (0, 6)}
    expected |= {(3, 3), (2, 3), (4, 3), (3, 2), (3, 4)}
    assert m.obstacles.sum() == 1
    assert {tuple(rc) for rc in np.argwhere(m.inflated).tolist()} == expected


def test_a_rotated_origin_puts_the_cells_where_the_quaternion_says():
    # yaw = +90 deg: the grid's x axis (columns) along world +y, its y axis along world -x.
    msg = _grid([[F, O]], resolution=2.0, origin=(10.0, 0.0), yaw=math.pi / 2)
    m = occupancy_grid_to_map(msg)
    assert m.origin[2] == pytest.approx(math.pi / 2, abs=1e-12)
    # Column 1 spans grid x in [2, 4] (world y 2..4), row 0 grid y in [0, 2] (world x 8..10).
    assert m.world_to_cell(np.array([9.0, 3.0])).tolist() == [0, 1]
    assert not m.free(np.array([9.0, 3.0])) and m.free(np.array([9.0, 1.0]))


BAD_GRIDS = {
    'frame_id': (lambda m: setattr(m.header, 'frame_id', 'odom'), "frame_id must be 'map'"),
    'size': (lambda m: setattr(m.info, 'width', 4), 'info.width * info.height = 4 * 2 = 8'),
    'empty': (lambda m: (setattr(m.info, 'width', 0), setattr(m, 'data', [])),
              'info.width and info.height must be > 0'),
    'nan resolution': (lambda m: setattr(m.info, 'resolution', math.nan),
                       'info.resolution must be finite'),
    'inf resolution': (lambda m: setattr(m.info, 'resolution', math.inf),
                       'info.resolution must be finite'),
    'zero resolution': (lambda m: setattr(m.info, 'resolution', 0.0),
                        'info.resolution must be > 0'),
    'negative resolution': (lambda m: setattr(m.info, 'resolution', -1.0),
                            'info.resolution must be > 0'),
    'nan origin': (lambda m: setattr(m.info.origin.position, 'x', math.nan),
                   'info.origin.position.x must be finite'),
    'roll': (lambda m: setattr(m.info.origin, 'orientation', Quaternion(x=1.0, w=0.0)),
             'must be a rotation about z'),
    'tilt': (lambda m: setattr(m.info.origin, 'orientation',
                               Quaternion(x=0.0, y=0.1, z=0.0, w=1.0)),
             'must be a rotation about z'),
    'zero quaternion': (lambda m: setattr(m.info.origin, 'orientation',
                                          Quaternion(x=0.0, y=0.0, z=0.0, w=0.0)),
                        'must be a non-zero quaternion'),
    'value 101': (lambda m: m.data.__setitem__(4, 101), 'got data[4] = 101'),
    'value -2': (lambda m: m.data.__setitem__(1, -2), 'got data[1] = -2'),
}


@pytest.mark.parametrize('case', sorted(BAD_GRIDS))
def test_a_bad_grid_is_refused_with_the_reason(case):
    msg = _grid([[F, F, F], [F, O, F]])
    occupancy_grid_to_map(msg)  # the unchanged grid is fine
    spoil, words = BAD_GRIDS[case]
    spoil(msg)
    with pytest.raises(ValueError, match=None) as info:
        occupancy_grid_to_map(msg)
    assert words in str(info.value), (case, str(info.value))


def test_the_published_map_reads_back_as_the_map_files_map(tmp_path):
    from activeloc_ros.world.occupancy import OccupancyMap, read_map_file
    yaml_path = _write_map(tmp_path, WALL)
    map_file = read_map_file(yaml_path)
    msg = occupancy_grid_message(map_file.values, map_file.resolution, map_file.origin)
    assert msg.header.frame_id == 'map' and msg.info.width == 20 and msg.info.height == 14
    back = occupancy_grid_to_map(msg, map_file.occupied_thresh, False, 1.0)
    expected = OccupancyMap.from_values(map_file.values, map_file.resolution, map_file.origin,
                                        occupied_thresh=map_file.occupied_thresh,
                                        robot_radius_m=1.0)
    assert np.array_equal(back.obstacles, expected.obstacles)
    assert np.array_equal(back.inflated, expected.inflated)
    # And the reference reads the same obstacle cells straight from the image.
    cells = ref.read_trinary_map(yaml_path)['cells']
    assert {tuple(c) for c in np.argwhere(back.obstacles).tolist()} == cells


# --- maps on disk and in missions ---------------------------------------------------------
# 20 x 14 cells of 1 m from (0, 0): a wall at column 10, rows 0..7; above it open to the top.
WALL = [['#' if c == 10 and r <= 7 else '.' for c in range(20)] for r in range(14)]


def _write_map(folder, rows, name='wall'):
    """Write a trinary map_server map (rows[0] = row 0 = the image's bottom); return its YAML."""
    folder = pathlib.Path(folder)
    height, width = len(rows), len(rows[0])
    pixel = {'#': 0, '.': 254, '?': 205}
    image = bytes(pixel[v] for row in reversed(rows) for v in row)
    (folder / f'{name}.pgm').write_bytes(b'P5\n%d %d\n255\n' % (width, height) + image)
    (folder / f'{name}.yaml').write_text(yaml.safe_dump({
        'image': f'{name}.pgm', 'mode': 'trinary', 'resolution': 1.0,
        'origin': [0.0, 0.0, 0.0], 'negate': 0, 'occupied_thresh': 0.65,
        'free_thresh': 0.25}), encoding='utf-8')
    return folder / f'{name}.yaml'


def _mission(folder, rows=None, radius=1.0, **robot):
    """Write a one-target mission (with the map of `rows`, if any); return its path."""
    folder = pathlib.Path(folder)
    data = {
        'name': 'walled',
        'robot': dict({'start': [3.5, 2.5], 'start_yaw': 0.0, 'max_speed_mps': 2.0}, **robot),
        'targets': [{'name': 't0', 'prior_mean': [16.5, 2.5],
                     'prior_cov': [[1.0, 0.0], [0.0, 1.0]], 'true_position': [16.5, 2.5]}],
    }
    if rows is not None:
        _write_map(folder, rows)
        data['map'] = {'file': 'wall.yaml', 'robot_radius_m': radius, 'allow_unknown': False}
    path = folder / 'walled.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return str(path)


def _wall_grid(rows, frame='map'):
    return _grid([[O if v == '#' else U if v == '?' else F for v in row] for row in rows],
                 frame=frame)


class Probe(Node):
    """Test node: publishes map, goals and requests; records poses, plans and statuses."""

    def __init__(self, ctx):
        super().__init__('map_probe', context=ctx)
        self.truths, self.statuses, self.goals, self.plans = [], [], [], []
        self.create_subscription(PoseStamped, interface.TRUE_POSE_TOPIC, self.truths.append,
                                 interface.TRUE_POSE_QOS)
        self.create_subscription(PoseStamped, interface.GOAL_POSE_TOPIC, self.goals.append,
                                 interface.GOAL_POSE_QOS)
        from nav_msgs.msg import Path
        self.create_subscription(Path, interface.ROBOT_SIM_PLAN_TOPIC, self.plans.append,
                                 interface.ROBOT_SIM_PLAN_QOS)
        self.create_subscription(DiagnosticArray, interface.DIAGNOSTICS_TOPIC,
                                 lambda msg: self.statuses.extend(msg.status),
                                 interface.DIAGNOSTICS_QOS)
        self.map_pub = self.create_publisher(OccupancyGrid, interface.MAP_TOPIC,
                                             interface.MAP_QOS)
        self.goal_pub = self.create_publisher(PoseStamped, interface.GOAL_POSE_TOPIC,
                                              interface.GOAL_POSE_QOS)
        self.observe_pub = self.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                                 interface.OBSERVE_TARGET_QOS)
        self.pose_pub = self.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                              interface.ROBOT_POSE_QOS)

    def named(self, name):
        return [status_values(s) for s in self.statuses if s.name == name]

    def send_goal(self, x, y, yaw=0.0):
        self.goal_pub.publish(pose2d_to_pose_stamped([x, y], yaw,
                                                     self.get_clock().now().to_msg(), 'map'))


def _robot(ctx, mission, **params):
    from activeloc_ros.nodes.robot_sim_node import RobotSimNode
    return RobotSimNode(context=ctx, parameter_overrides=[
        Parameter('mission', value=mission), Parameter('publish_rate_hz', value=100.0),
        *(Parameter(k, value=v) for k, v in params.items())])


def _events(probe, event):
    return [v for v in probe.named('robot_sim') if v.get('event') == event]


def _check_never_in_a_wall(robot, probe, rows, radius):
    """Check that the driven path misses the inflated walls, each true-pose leg the walls."""
    cells, shape = ref.blocked_cells([[v == '#' for v in row] for row in rows])
    inflated = ref.inflate(cells, shape, radius, 1.0)
    driven = robot.driven_path
    assert ref.path_clear(inflated, driven, 1.0, (0.0, 0.0), shape=shape), \
        (ref.first_blocked_leg(inflated, driven, 1.0, (0.0, 0.0), shape=shape), driven)
    assert len(driven) >= 3, driven  # it turned at least once
    truths = [pose_stamped_to_pose2d(m)[0] for m in probe.truths]
    assert len(truths) > 10
    assert ref.path_clear(cells, truths, 1.0, (0.0, 0.0), shape=shape), \
        ref.first_blocked_leg(cells, truths, 1.0, (0.0, 0.0), shape=shape)
    return driven, truths


def test_robot_sim_drives_around_the_mission_map_wall_and_never_into_it(context, tmp_path):
    mission = _mission(tmp_path, WALL, radius=1.0)
    robot = _robot(context, mission, time_scale=20.0)
    probe = Probe(context)
    with h.spinning(context, robot, probe) as executor:
        assert robot.world is not None and robot.world.map.robot_radius_m == 1.0
        assert h.wait_until(executor, probe, lambda: len(probe.truths) > 2)
        probe.send_goal(16.5, 2.5, 0.5)
        assert h.wait_until(executor, probe, lambda: _events(probe, 'goal_reached'),
                            timeout=20.0), probe.named('robot_sim')
        h.spin_for(executor, probe, 0.1)
    reached = _events(probe, 'goal_reached')[0]
    assert (float(reached['x']), float(reached['y'])) == (16.5, 2.5)
    driven, truths = _check_never_in_a_wall(robot, probe, WALL, 1.0)
    assert driven[0].tolist() == [3.5, 2.5] and driven[-1].tolist() == [16.5, 2.5]
    assert max(p[1] for p in driven) > 8.0  # over the wall's top (row 7 ends at y = 8)
    length = float(np.sum(np.linalg.norm(np.diff(driven, axis=0), axis=1)))
    assert length > 13.0 + 2.0  # well beyond the straight 13 m through the wall
    # The plan published at acceptance is the drive: the robot's position, then waypoints.
    plan = [pose_stamped_to_pose2d(p)[0].tolist() for p in probe.plans[-1].poses]
    assert plan == driven.tolist()


def test_a_map_message_replaces_the_map_and_a_bad_one_is_refused(context, basic_mission):
    robot = _robot(context, basic_mission, time_scale=20.0, start=[3.5, 2.5, 0.0],
                   robot_radius_m=1.0)
    probe = Probe(context)
    with h.spinning(context, robot, probe) as executor:
        assert robot.world is None  # the basic mission has no map: free space
        probe.map_pub.publish(_wall_grid(WALL))
        assert h.wait_until(executor, probe, lambda: robot.world is not None)
        good = robot.world
        assert h.wait_until(executor, probe, lambda: probe.named('robot_sim/map'))
        statuses = probe.named('robot_sim/map')
        assert [s['result'] for s in statuses][-1] == 'accepted'
        assert statuses[-1]['obstacles'] == '8' and statuses[-1]['width'] == '20'
        # A bad map: refused with the reason, the good one kept.
        for bad, words in ((_wall_grid(WALL, frame='odom'), "frame_id must be 'map'"),
                           (_grid([[F, 101]]), 'data[1] = 101')):
            count = len(probe.named('robot_sim/map'))
            probe.map_pub.publish(bad)
            assert h.wait_until(executor, probe,
                                lambda: len(probe.named('robot_sim/map')) > count)
            status = probe.named('robot_sim/map')[-1]
            assert status['result'] == 'refused' and words in status['reason'], status
            assert robot.world is good
        # The same map again keeps the World (its caches) as it is.
        probe.map_pub.publish(_wall_grid(WALL))
        assert h.wait_until(executor, probe,
                            lambda: probe.named('robot_sim/map')[-1]['result'] == 'unchanged')
        assert robot.world is good
        # And the robot still drives around the wall it kept.
        assert h.wait_until(executor, probe, lambda: len(probe.truths) > 2)
        probe.send_goal(16.5, 2.5)
        assert h.wait_until(executor, probe, lambda: _events(probe, 'goal_reached'),
                            timeout=20.0), probe.named('robot_sim')
    _check_never_in_a_wall(robot, probe, WALL, 1.0)


def test_a_goal_inside_a_wall_or_cut_off_is_not_driven_to(context, tmp_path):
    # Column 10 a wall from bottom to top: the right half is cut off.
    closed = [['#' if c == 10 else '.' for c in range(20)] for _ in range(14)]
    robot = _robot(context, _mission(tmp_path, closed, radius=0.3), time_scale=20.0)
    probe = Probe(context)
    with h.spinning(context, robot, probe) as executor:
        assert h.wait_until(executor, probe, lambda: len(probe.truths) > 2)
        for k, (x, y) in enumerate(((10.5, 3.5), (16.5, 2.5)), start=1):
            probe.send_goal(x, y)
            assert h.wait_until(executor, probe,
                                lambda: len(_events(probe, 'goal_aborted')) == k)
            assert 'no path' in _events(probe, 'goal_aborted')[-1]['reason']
            assert h.wait_until(executor, probe, lambda: probe.plans and
                                not probe.plans[-1].poses)
        h.spin_for(executor, probe, 0.2)
    assert not _events(probe, 'goal_accepted') and not _events(probe, 'goal_reached')
    assert {tuple(pose_stamped_to_pose2d(m)[0]) for m in probe.truths} == {(3.5, 2.5)}
    assert robot.driven_path.tolist() == [[3.5, 2.5]]


def test_without_a_map_the_drive_is_the_straight_line(context, basic_mission):
    robot = _robot(context, basic_mission, time_scale=20.0, start=[3.5, 2.5, 0.0])
    probe = Probe(context)
    with h.spinning(context, robot, probe) as executor:
        assert h.wait_until(executor, probe, lambda: len(probe.truths) > 2)
        probe.send_goal(16.5, 2.5)
        assert h.wait_until(executor, probe, lambda: _events(probe, 'goal_reached'),
                            timeout=20.0)
    assert robot.driven_path.tolist() == [[3.5, 2.5], [16.5, 2.5]]
    assert all(pose_stamped_to_pose2d(m)[0][1] == 2.5 for m in probe.truths)


# --- every node reads the mission's map -----------------------------------------------------
def test_every_node_starts_with_the_mission_map_and_its_parameters(context, tmp_path):
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
    mission = _mission(tmp_path, WALL, radius=1.0)
    param = Parameter('mission', value=mission)
    nodes = [_robot(context, mission), StereoSensorNode(context=context,
                                                        parameter_overrides=[param]),
             KalmanFilterNode(context=context, parameter_overrides=[param]),
             PlannerNode(context=context, parameter_overrides=[
                 param, Parameter('planner', value='greedy')])]
    try:
        for node in nodes:
            assert node.get_parameter('robot_radius_m').value == 1.0, node.get_name()
            assert node.get_parameter('allow_unknown').value is False
            assert node.get_parameter('occupied_thresh').value == 0.65
            world = node.world
            assert world is not None and world.map.robot_radius_m == 1.0, node.get_name()
            assert int(world.map.obstacles.sum()) == 8
        robot, sensor, kf, plan = nodes
        assert plan.planner.world is plan.world and plan.planner.search.world is plan.world
        assert all(b.world is kf.world for b in kf.filters.values())
    finally:
        for node in nodes:
            node.destroy_node()


def test_a_map_message_reaches_the_planner_kf_and_sensor_and_a_bad_one_changes_nothing(
        context, basic_mission):
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
    param = Parameter('mission', value=basic_mission)
    sensor = StereoSensorNode(context=context, parameter_overrides=[param])
    kf = KalmanFilterNode(context=context, parameter_overrides=[param])
    plan = PlannerNode(context=context, parameter_overrides=[
        param, Parameter('planner', value='greedy')])
    probe = Probe(context)
    nodes = (sensor, kf, plan)
    with h.spinning(context, sensor, kf, plan, probe) as executor:
        assert all(node.world is None for node in nodes)
        probe.map_pub.publish(_wall_grid(WALL))
        assert h.wait_until(executor, probe, lambda: all(n.world is not None for n in nodes))
        worlds = [node.world for node in nodes]
        assert plan.planner.world is worlds[2] and plan.planner.search.world is worlds[2]
        assert all(b.world is worlds[1] for b in kf.filters.values())
        estimates = {name: (b.x.copy(), b.P.copy()) for name, b in kf.filters.items()}
        probe.map_pub.publish(_wall_grid(WALL, frame='odom'))
        names = ('stereo_sensor/map', 'kf/map', 'planner/map')
        assert h.wait_until(executor, probe, lambda: all(
            probe.named(n) and probe.named(n)[-1]['result'] == 'refused' for n in names))
        assert [node.world for node in nodes] == worlds
        assert plan.planner.world is worlds[2]
        for name, b in kf.filters.items():  # nothing fused is lost
            assert np.array_equal(b.x, estimates[name][0])
            assert np.array_equal(b.P, estimates[name][1])


# --- the stereo sensor: occluded ------------------------------------------------------------
def test_the_sensor_reports_occluded_behind_a_wall_and_hit_in_the_open(context, tmp_path):
    from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
    # The camera at (3.5, 2.5) faces +x; t0 at (16.5, 2.5), 13 m away behind the wall.
    mission = _mission(tmp_path, WALL, radius=0.3)
    sensor = StereoSensorNode(context=context, parameter_overrides=[
        Parameter('mission', value=mission), Parameter('fresh_pose_timeout_s', value=0.0)])
    probe = Probe(context)

    def observe(x, y):
        count = len(probe.named('stereo_sensor'))
        probe.pose_pub.publish(pose2d_to_pose_stamped([x, y], 0.0, h.now_stamp(probe), 'map'))
        assert h.wait_until(executor, probe, lambda: sensor._pose is not None and
                            np.array_equal(sensor._pose.position, [x, y]))
        probe.observe_pub.publish(String(data='t0'))
        assert h.wait_until(executor, probe, lambda: len(probe.named('stereo_sensor')) > count)
        return probe.named('stereo_sensor')[-1]

    with h.spinning(context, sensor, probe) as executor:
        # The exact reference agrees: the segment touches the wall, (but not from above).
        cells, shape = ref.blocked_cells([[v == '#' for v in row] for row in WALL])
        spared = ref.cell_of((16.5, 2.5), 1.0, (0, 0))
        assert ref.segment_touches(cells, (3.5, 2.5), (16.5, 2.5), 1.0, (0, 0), spared=spared)
        assert not ref.segment_touches(cells, (12.5, 2.5), (16.5, 2.5), 1.0, (0, 0),
                                       spared=spared)
        status = observe(3.5, 2.5)
        assert (status['result'], status['reason']) == ('miss', 'occluded'), status
        status = observe(12.5, 2.5)  # past the wall, 4 m in front of it
        assert (status['result'], status['reason']) == ('hit', ''), status
    assert sensor.hits['t0'] == 1


# --- the planner: an unreachable goal -------------------------------------------------------
def test_a_goal_not_reached_in_time_is_unreachable_and_the_planner_moves_on(
        context, basic_mission):
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    param = Parameter('mission', value=basic_mission)
    kf = KalmanFilterNode(context=context, parameter_overrides=[param])
    plan = PlannerNode(context=context, parameter_overrides=[
        param, Parameter('planner', value='greedy'), Parameter('goal_timeout_s', value=0.5),
        Parameter('goal_stall_s', value=600.0)])
    probe = Probe(context)
    with h.spinning(context, kf, plan, probe) as executor:
        # A robot that stands at its start and never moves (a blocked path).
        timer = probe.create_timer(0.02, lambda: probe.pose_pub.publish(
            pose2d_to_pose_stamped([10.0, 0.0], 0.0, probe.get_clock().now().to_msg(),
                                   'map')))
        assert h.wait_until(executor, probe, lambda: probe.goals, timeout=10.0)
        sent = probe.get_clock().now().nanoseconds * 1e-9
        first = pose_stamped_to_pose2d(probe.goals[0])[0]
        assert h.wait_until(executor, probe, lambda: any(
            v.get('reason') == 'goal unreachable' for v in probe.named('planner')), timeout=5.0)
        waited = probe.get_clock().now().nanoseconds * 1e-9 - sent
        assert h.wait_until(executor, probe, lambda: len(probe.goals) >= 2, timeout=5.0)
        probe.destroy_timer(timer)
    assert 0.4 <= waited <= 3.0, waited
    second = pose_stamped_to_pose2d(probe.goals[1])[0]
    target = plan.goal.target
    unreachable = plan.planner.unreachable
    assert sum(len(u) for u in unreachable) >= 1
    assert float(np.linalg.norm(second - first)) > 1.0  # a view elsewhere
    assert plan.decisions >= 2 and not plan.outcomes  # no picture was taken
    assert plan.planner.targets[target].misses == 0
    status = [v for v in probe.named('planner') if v.get('reason') == 'goal unreachable'][0]
    assert status['unreachable'] == '1'


# --- activeloc sim ---------------------------------------------------------------------------
def test_activeloc_sim_with_a_map_records_the_driven_path_around_the_wall(tmp_path):
    import json
    from activeloc_ros.in_process import run_sim
    mission = _mission(tmp_path, WALL, radius=1.0)
    summary = run_sim(mission, None, str(tmp_path / 'out'), planner='greedy',
                      noise='gaussian', time_scale=50.0, timeout_s=60.0, progress=False)
    assert summary['completed'], summary['done_reason']
    assert json.loads((tmp_path / 'out' / 'summary.json').read_text()) == summary
    path = summary['path']
    assert path[0] == [3.5, 2.5] and len(path) >= 3
    cells, shape = ref.blocked_cells([[v == '#' for v in row] for row in WALL])
    inflated = ref.inflate(cells, shape, 1.0, 1.0)
    assert ref.path_clear(inflated, path, 1.0, (0.0, 0.0), shape=shape), \
        ref.first_blocked_leg(inflated, path, 1.0, (0.0, 0.0), shape=shape)
    length = float(np.sum(np.linalg.norm(np.diff(np.array(path), axis=0), axis=1)))
    assert summary['distance_m'] == pytest.approx(length, rel=1e-12)


def test_the_planner_grows_its_path_trees_before_deciding_and_while_driving(context, tmp_path):
    from activeloc_ros.nodes.kf_node import KalmanFilterNode
    from activeloc_ros.nodes.planner_node import PlannerNode
    param = Parameter('mission', value=_mission(tmp_path, WALL, radius=1.0))
    kf = KalmanFilterNode(context=context, parameter_overrides=[param])
    plan = PlannerNode(context=context, parameter_overrides=[
        param, Parameter('planner', value='greedy')])
    probe = Probe(context)
    planner, calls = plan.planner, []
    prepare, decide = planner.prepare, planner.next_action

    def recorded_prepare(goal):
        calls.append(('prepare', np.array(goal, dtype=float)))
        prepare(goal)

    def recorded_decide(position, *args):
        calls.append(('decide', np.array(position, dtype=float)))
        action = decide(position, *args)
        calls.append(('action', np.array(action.position, dtype=float)))
        return action

    planner.prepare, planner.next_action = recorded_prepare, recorded_decide
    with h.spinning(context, kf, plan, probe) as executor:
        timer = probe.create_timer(0.02, lambda: probe.pose_pub.publish(
            pose2d_to_pose_stamped([3.5, 2.5], 0.0, probe.get_clock().now().to_msg(), 'map')))
        assert h.wait_until(executor, probe, lambda: probe.goals, timeout=10.0)
        probe.destroy_timer(timer)
    kinds = [k for k, _ in calls]
    first = kinds.index('decide')
    # the start's tree before the first decision, the goal's as soon as the goal is out
    assert 'prepare' in kinds[:first]
    np.testing.assert_array_equal(calls[kinds.index('prepare')][1], calls[first][1])
    assert kinds[first + 1:first + 3] == ['action', 'prepare']
    np.testing.assert_array_equal(calls[first + 2][1], calls[first + 1][1])
