"""
The obstacle map of a node: the mission's at start, replaced by each valid ``map`` message.

The planner, kf, stereo_sensor and robot_sim share this input (README, "Obstacles"):

* parameters (read-only, declared with :class:`~activeloc_ros.nodes.params.NodeParameters`):
  ``occupied_thresh`` ([0, 1]; default the mission's map file's, else 0.65: a cell of value
  v is an obstacle when v / 100 >= occupied_thresh), ``allow_unknown`` (default the
  mission's map.allow_unknown, else false: unknown cells (-1) are obstacles) and
  ``robot_radius_m`` ([0, 100] m; default the mission's map.robot_radius_m, else 0.3: the
  obstacles' inflation for where the robot may stand and drive);
* at start the World of the mission's map (:meth:`~activeloc_ros.world.world.World.from_mission`,
  which checks the files against the sha256 the mission pinned), read with these three
  parameters; None for a mission without a map (free space);
* subscribes ``map`` (nav_msgs/OccupancyGrid, reliable, transient local, depth 1, as
  map_server publishes it): each valid message replaces the World
  (:func:`~activeloc_ros.nodes.conversions.occupancy_grid_to_map`). A bad one is refused: a
  warning names the reason, and the node goes on with the map it had (nothing it fused or
  decided is touched). A message equal to the map in use keeps it (and its path caches).

Each event publishes one status ``<node>/map`` (StatusName.*_MAP) on ``diagnostics``, keys
``result`` (:class:`~activeloc_ros.nodes.interface.MapResult`: ``mission`` at start,
``accepted``, ``unchanged`` or ``refused``), ``reason`` ('' unless refused), ``width``,
``height``, ``resolution`` and ``obstacles`` (cells, uninflated) of the map in use after it
('' for none).
"""

from typing import Callable, Optional

from activeloc_ros.nodes.conversions import occupancy_grid_to_map
from activeloc_ros.nodes.interface import FRAME_ID, MAP_QOS, MAP_TOPIC, MapResult, StatusKey
from activeloc_ros.world.occupancy import OccupancyMap, read_map_file
from activeloc_ros.world.world import World
from diagnostic_msgs.msg import DiagnosticStatus
from nav_msgs.msg import OccupancyGrid
import numpy as np

DEFAULT_OCCUPIED_THRESH = 0.65
DEFAULT_ROBOT_RADIUS_M = 0.3


def map_defaults(mission) -> tuple:
    """
    Return the defaults (occupied_thresh, allow_unknown, robot_radius_m) of a mission.

    The mission's map section and its map file's occupied_thresh; without a map (or when
    the mission is None: it could not be read) 0.65, False and 0.3.
    """
    config = None if mission is None else mission.map
    if config is None:
        return DEFAULT_OCCUPIED_THRESH, False, DEFAULT_ROBOT_RADIUS_M
    thresh = DEFAULT_OCCUPIED_THRESH
    if config.path is not None:
        try:
            thresh = read_map_file(config.path).occupied_thresh
        except ValueError:
            pass  # World.from_mission says why, where the map is read
    return thresh, bool(config.allow_unknown), float(config.robot_radius_m)


def declare_map_parameters(declare, mission) -> tuple:
    """
    Declare occupied_thresh, allow_unknown and robot_radius_m; return their values.

    :param declare: NodeParameters(node).declare.
    :param mission: the Mission their defaults come from (None: the free-space defaults).
    """
    thresh, allow, radius = map_defaults(mission)
    return (
        declare('occupied_thresh', float(thresh), 'Map cells with occupancy value v / 100 '
                '>= occupied_thresh are obstacles (default: that of the mission map file, else '
                '0.65).', bounds=(0.0, 1.0), read_only=True),
        declare('allow_unknown', bool(allow), 'Unknown map cells (-1) are free; otherwise '
                'obstacles (default: map.allow_unknown of the mission, else false).',
                read_only=True),
        declare('robot_radius_m', float(radius), 'Obstacles are inflated by this radius (m) '
                'for where the robot may stand and drive (default: map.robot_radius_m of '
                'the mission, else 0.3).', bounds=(0.0, 100.0), read_only=True),
    )


def mission_world(mission, occupied_thresh: float, allow_unknown: bool,
                  robot_radius_m: float) -> Optional[World]:
    """
    Return the World of the mission's map read with these settings, or None without a map.

    :raises ValueError: the map files are missing, unreadable or changed since the mission
        pinned their sha256 (World.from_mission).
    """
    world = World.from_mission(mission)
    if world is None:
        return None
    config = mission.map
    map_file = read_map_file(config.path)
    if (occupied_thresh, allow_unknown, robot_radius_m) == (
            map_file.occupied_thresh, config.allow_unknown, config.robot_radius_m):
        return world
    return World(OccupancyMap.from_values(
        map_file.values, map_file.resolution, map_file.origin, occupied_thresh=occupied_thresh,
        allow_unknown=allow_unknown, robot_radius_m=robot_radius_m))


def same_map(a: OccupancyMap, b: OccupancyMap) -> bool:
    """Return True if two maps have the same grid, frame and inflation."""
    return a.shape == b.shape and a.resolution == b.resolution and a.origin == b.origin and \
        a.robot_radius_m == b.robot_radius_m and \
        bool(np.array_equal(a.obstacles, b.obstacles)) and \
        bool(np.array_equal(a.inflated, b.inflated))


class MapInput:
    """
    A node's obstacle map (module docstring).

    :param node: the node (its logger, subscriptions).
    :param declare: NodeParameters(node).declare.
    :param mission: the Mission (its map, the parameters' defaults).
    :param status: the node's StatusPublisher.
    :param status_name: its ``<node>/map`` status name.
    :param on_world: called with the new World (never None) when a map message replaces it.
    :param start: take the mission's map and subscribe ``map`` now; the planner does both
        at configure instead (:meth:`reset`, :meth:`subscribe`), and its mission may be None
        here (it could not be read: the parameters get the free-space defaults).
    :raises ValueError: the mission's map files cannot be read (mission_world).
    """

    def __init__(self, node, declare, mission, status, status_name: str,
                 on_world: Callable[[World], None], start: bool = True):
        self._node, self._status, self._name = node, status, status_name
        self._on_world = on_world
        self.occupied_thresh, self.allow_unknown, self.robot_radius_m = \
            declare_map_parameters(declare, mission)
        self.world: Optional[World] = None
        self.refused = 0
        self._sub = None
        if start:
            self.reset(mission)
            self.subscribe()

    def reset(self, mission) -> Optional[World]:
        """Take the mission's map (the planner's configure); return the World (or None)."""
        self.world = mission_world(mission, self.occupied_thresh, self.allow_unknown,
                                   self.robot_radius_m)
        where = 'free space (no map)' if self.world is None else \
            f'the map of mission {mission.name!r} ({mission.map.file})'
        self._node.get_logger().info(f'obstacles: {where}')
        self._publish(DiagnosticStatus.OK, MapResult.MISSION, '')
        return self.world

    def subscribe(self) -> None:
        """Subscribe ``map`` (once)."""
        if self._sub is None:
            self._sub = self._node.create_subscription(OccupancyGrid, MAP_TOPIC, self._on_map,
                                                       MAP_QOS)

    def destroy(self) -> None:
        """Drop the ``map`` subscription and the World (the planner's cleanup)."""
        if self._sub is not None:
            self._node.destroy_subscription(self._sub)
            self._sub = None
        self.world = None

    def _on_map(self, msg: OccupancyGrid) -> None:
        try:
            occupancy = occupancy_grid_to_map(
                msg, self.occupied_thresh, self.allow_unknown, self.robot_radius_m, FRAME_ID)
        except ValueError as exc:
            self.refused += 1
            self._node.get_logger().warning(f'map refused, the map in use is kept: {exc}')
            self._publish(DiagnosticStatus.WARN, MapResult.REFUSED, str(exc))
            return
        if self.world is not None and same_map(self.world.map, occupancy):
            self._publish(DiagnosticStatus.OK, MapResult.UNCHANGED, '')
            return
        self.world = World(occupancy)
        height, width = occupancy.shape
        self._node.get_logger().info(
            f'map accepted: {width} x {height} cells of {occupancy.resolution:g} m, '
            f'{int(occupancy.obstacles.sum())} obstacle cells, inflated by '
            f'{occupancy.robot_radius_m:g} m')
        self._on_world(self.world)
        self._publish(DiagnosticStatus.OK, MapResult.ACCEPTED, '')

    def _publish(self, level, result: MapResult, reason: str) -> None:
        occupancy = None if self.world is None else self.world.map
        if occupancy is None:
            size = [('width', ''), ('height', ''), ('resolution', ''), ('obstacles', '')]
        else:
            height, width = occupancy.shape
            size = [('width', width), ('height', height),
                    ('resolution', occupancy.resolution),
                    ('obstacles', int(occupancy.obstacles.sum()))]
        self._status.publish(self._name, level, f'map {result}',
                             [(StatusKey.RESULT, result), (StatusKey.REASON, reason), *size])
