"""
Kinematic robot simulator: node ``robot_sim``.

Motion model (deliberately simple): the robot drives in a straight line towards the end point
of the latest accepted goal at ``max_speed_mps`` (simulated metres per simulated second) with
its yaw along the direction of travel; once the remaining distance fits in one step it snaps
to the end point. Simulated time runs ``time_scale`` times faster than the steady (wall)
clock, measured between timer ticks, so missions can run faster than real time. Header
stamps are the node clock's time (ROS time), not simulated time.

Obstacles (README, "Obstacles"; :mod:`activeloc_ros.nodes.map_input`: the mission's map at
start, replaced by each valid ``map`` message; parameters ``occupied_thresh``,
``allow_unknown``, ``robot_radius_m``). With a map the robot drives the waypoints of
:meth:`World.path <activeloc_ros.world.world.World.path>` from where it stands to the goal,
straight segment by straight segment (each free on the map inflated by robot_radius_m), with
the kinematics above on each segment (one tick's step carries on past a waypoint), so it
never drives through an obstacle. A goal with no path (in an obstacle or its inflation, off
the map, cut off, or the robot itself stands in one) is not driven to: it is reported at once
as ``goal_aborted`` with a reason starting 'no path', as a Nav2 robot reports a goal its
planner cannot reach, and the robot stays where it is. A new map while driving re-plans the
rest of the drive from where the robot is (no path: ``goal_aborted`` there). Without a map
the drive is the straight line, as before, bit for bit.

Imperfect navigation (both off by default, so the robot then ends exactly on every goal):

* ``stop_short_m``: each goal ends a uniform random distance in [0, stop_short_m] short of
  the goal along the drive (along its waypoints, with a map), never past it (a goal closer
  than that ends where the robot is), with the goal's yaw;
* ``abort_probability``: each accepted goal is aborted with this probability at a uniform
  random fraction of its drive; the robot stops there (yaw: its direction of travel) and
  reports ``goal_aborted``. A new goal (even the same pose sent again) is accepted as usual.

Pose noise (all off by default, so robot_pose is then the true pose bit for bit). The
published robot_pose is the true pose plus an offset over (x, y, yaw) in ``frame_id``:

    offset = pose_bias + b + diag(pose_noise_stddev) z,  b ~ N(0, diag(pose_bias_stddev^2))

where b is drawn once per run (a constant, per-mission localisation error) and z ~ N(0, I)
afresh on every publication (white noise). Messages that carry a covariance (Odometry,
PoseWithCovarianceStamped) carry diag(declared_pose_stddev^2) in rows and columns x, y, yaw
of the 6x6, whatever the real error is: declare less than the truth to study an
overconfident localiser. The true pose is published too, on ``sim/true_pose`` with the same
header stamp as the robot_pose of that tick (and just before it), so that the simulated
sensor takes its picture from the truth while the planner and filter use what the robot
believes.

Randomness: one ``seed`` gives three independent streams (numpy SeedSequence.spawn): the
bias, the white noise (one draw of 3 per publication) and the navigation (one draw of 3 per
accepted goal). So, whatever the timing of the ticks, the same seed and the same sequence of
goals give the same bias, stops and aborts; the white noise depends on the tick count too.

Topics (relative names, QoS from :mod:`activeloc_ros.nodes.interface`):

* publishes ``robot_pose`` at ``publish_rate_hz``, of type ``robot_pose_type``:
  geometry_msgs/PoseStamped, nav_msgs/Odometry (child_frame_id ``base_link``; twist = the
  commanded velocity in the base frame, simulated m/s: linear.x is the distance driven in
  the last tick over its simulated duration, linear.y and angular.z are 0) or
  geometry_msgs/PoseWithCovarianceStamped; frame ``frame_id``;
* publishes ``sim/true_pose`` (geometry_msgs/PoseStamped, reliable, volatile, depth 10);
* publishes ``robot_sim/plan`` (nav_msgs/Path, frame ``frame_id``, reliable, transient
  local, depth 1), as Nav2 publishes its plan: at each accepted goal (and re-plan) the
  robot's position and the waypoints of its drive up to where it ends; empty for a goal with
  no path. The true positions actually passed (start, every waypoint, every drive's end) are
  :attr:`RobotSimNode.driven_path`, what ``activeloc sim`` records as the mission's path;
* subscribes ``goal_pose`` (geometry_msgs/PoseStamped, reliable, transient local, depth 1)
  and ``map`` (nav_msgs/OccupancyGrid, reliable, transient local, depth 1);
* publishes ``diagnostics`` (diagnostic_msgs/DiagnosticArray), one status per goal event,
  name ``robot_sim``, key ``event``:

  - ``goal_accepted`` (OK, message 'goal accepted'): keys x, y, yaw of the goal;
  - ``goal_rejected`` (WARN, message 'goal rejected'): keys reason, frame_id; the previous
    goal is kept. A goal is rejected if its frame_id is not ``frame_id`` or a coordinate or
    the quaternion is not finite (or the quaternion is zero);
  - ``goal_reached`` (OK, message 'goal reached'): keys x, y, yaw of the true pose actually
    reached (the goal itself unless it stopped short);
  - ``goal_aborted`` (WARN, message 'goal aborted'): keys x, y, yaw of the true pose where
    the robot stopped, and reason (a goal with no path: 'no path ...', published at once);
* publishes ``diagnostics`` status ``robot_sim/map`` at start and for every ``map``
  message (:mod:`activeloc_ros.nodes.map_input`).

Parameters: ``mission`` (read-only, preset name or YAML path; gives the start pose and the
default speed), ``start`` (read-only, [x, y, yaw]; default the mission's robot.start and
robot.start_yaw), ``max_speed_mps`` (> 0; default the mission's), ``time_scale`` ([0.1,
1e4]), ``publish_rate_hz`` (read-only), ``frame_id`` (read-only, 'map'), ``robot_pose_type``
(read-only, PoseStamped | Odometry | PoseWithCovarianceStamped), ``seed`` (read-only, [0,
2^31 - 1]), ``pose_noise_stddev`` ([x, y, yaw] m, m, rad >= 0; default zeros),
``pose_bias_stddev`` (read-only, [x, y, yaw] >= 0; default zeros), ``pose_bias`` ([x, y,
yaw], any finite numbers; default zeros), ``declared_pose_stddev`` ([x, y, yaw] >= 0;
default the initial pose_noise_stddev), ``stop_short_m`` ([0, 1000]; default 0) and
``abort_probability`` ([0, 1]; default 0), and the map's ``occupied_thresh``,
``allow_unknown``, ``robot_radius_m`` (read-only; :mod:`activeloc_ros.nodes.map_input`). The
list parameters are 3 finite floats (write 0.0, not 0: an integer list is another parameter
type). Everything but the read-only ones may change at run time; a change of
pose_noise_stddev does not change declared_pose_stddev (set both), and stop_short_m and
abort_probability apply from the next accepted goal.

State file (``state_file``, read-only, default '' = none): the robot's true pose, the drive
it is on (goal, where it ends, whether it aborts, its waypoints left), the stamp of the goal
it took it from and its random streams are written atomically
(:mod:`activeloc_ros.persistence`, kind ``robot_sim``) on every goal event and every 0.2 s
while driving, and restored at start, so a robot killed and restarted does not jump back to
the mission's start: it goes on from where it was (at most 0.2 s of driving back). The
latched goal it then receives again is the one it was on (same stamp) and is not driven
again. A refused file (corrupt, another node's or mission's) is logged with the reason and
the robot starts fresh.
"""

from dataclasses import dataclass
import math
import time

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import pose2d_to_pose_stamped, pose_stamped_to_pose2d
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    FRAME_ID, GOAL_POSE_QOS, GOAL_POSE_TOPIC, NodeName, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC,
    ROBOT_POSE_TYPES, ROBOT_SIM_PLAN_QOS, ROBOT_SIM_PLAN_TOPIC, RobotSimEvent, StatusKey,
    StatusName, TRUE_POSE_QOS, TRUE_POSE_TOPIC,
)
from activeloc_ros.nodes.map_input import MapInput
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.pose_input import robot_pose_message
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.persistence import (
    read_state, restore_rng, restored_or_fresh, rng_state, saved_or_logged, StateError,
    StateReader, write_state,
)
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry, Path
import numpy as np
from rclpy.node import Node

ZEROS3 = [0.0, 0.0, 0.0]
STATE_KIND = 'robot_sim'
SAVE_PERIOD_S = 0.2


def triple_problem(value, nonnegative: bool) -> str:
    """
    Return why `value` is not a valid [x, y, yaw] list ('' if it is one).

    :param nonnegative: the list holds standard deviations (each >= 0).
    """
    what = '3 finite numbers >= 0' if nonnegative else '3 finite numbers'
    try:
        v = np.asarray(list(value), dtype=float)
    except (TypeError, ValueError):
        return f'must be {what} [x, y, yaw], got {value!r}'
    if v.shape != (3,) or not np.all(np.isfinite(v)) or (nonnegative and np.any(v < 0.0)):
        return f'must be {what} [x, y, yaw], got {v.tolist()!r}'
    return ''


def _stddev_problem(value) -> str:
    return triple_problem(value, nonnegative=True)


def _offset_problem(value) -> str:
    return triple_problem(value, nonnegative=False)


def drive_end(position, goal, short: float) -> np.ndarray:
    """
    Return where a drive from `position` (2,) to `goal` (2,) ends when it stops `short` m early.

    The end is on the segment: ``goal - short * u`` with u the unit vector of the drive, or
    ``position`` itself if the goal is no farther than `short`. ``short == 0`` gives `goal`
    exactly (a copy), bit for bit.
    """
    goal = np.array(goal, dtype=float)
    delta = goal - position
    distance = float(np.hypot(delta[0], delta[1]))
    if short <= 0.0 or distance == 0.0:
        return goal
    remaining = max(0.0, distance - short)  # D_end = max(0, D - s)
    return position + delta * (remaining / distance)


NO_PATH = 'no path to the goal on the map'


def polyline_length(points) -> float:
    """Return the length of a polyline (K, 2)."""
    legs = np.diff(np.asarray(points, dtype=float), axis=0)
    return float(np.sum(np.hypot(legs[:, 0], legs[:, 1])))


def polyline_cut(points, distance: float) -> np.ndarray:
    """
    Return the polyline (K, 2) cut `distance` along it: its points up to there, then the cut.

    The first point is always kept; a distance at or beyond the length gives the whole
    polyline (its last point exactly).
    """
    points = np.asarray(points, dtype=float)
    out = [points[0].copy()]
    left = float(distance)
    for a, b in zip(points[:-1], points[1:]):
        length = float(np.hypot(*(b - a)))
        if length >= left:
            if left > 0.0:
                out.append(b.copy() if length == left else a + (b - a) * (left / length))
            return np.array(out)
        out.append(b.copy())
        left -= length
    return np.array(out)


@dataclass
class Drive:
    """An accepted goal as the simulator executes it."""

    goal: np.ndarray  # (2,) the goal position
    goal_yaw: float
    end: np.ndarray  # (2,) where the robot stops: the goal, short of it or the abort point
    abort_reason: str  # '' unless this drive is aborted at `end`
    waypoints: np.ndarray = None  # (K, 2) the points still to reach, the last one `end`

    def __post_init__(self):
        if self.waypoints is None:
            self.waypoints = np.array([self.end], dtype=float)


class RobotSimNode(Node):
    """
    Integrate a point robot towards the latest goal and publish its (noisy) pose.

    :param kwargs: forwarded to :class:`rclpy.node.Node` (context, parameter_overrides,
        cli_args, namespace, ...).
    """

    def __init__(self, **kwargs):
        super().__init__(NodeName.ROBOT_SIM.value, **kwargs)
        p = NodeParameters(self).declare
        mission_name = p('mission', 'hex10', 'Mission preset name or YAML path (start pose, '
                         'default speed).', read_only=True)
        mission = load_mission(mission_name)
        robot = mission.robot
        start = p('start', [float(robot.start[0]), float(robot.start[1]),
                            float(robot.start_yaw)],
                  'Start pose [x, y, yaw] in frame_id (default: from the mission).',
                  read_only=True)
        if len(start) != 3 or not all(math.isfinite(v) for v in start):
            raise ValueError(f'parameter start must be 3 finite numbers [x, y, yaw], got '
                             f'{list(start)}')
        p('max_speed_mps', float(robot.max_speed_mps), 'Speed in simulated m/s (default: '
          'from the mission).', bounds=(0.001, 1000.0))
        p('time_scale', 1.0, 'Simulated seconds per wall-clock second.', bounds=(0.1, 1e4))
        rate = p('publish_rate_hz', 20.0, 'robot_pose publication (and integration) rate, '
                 'wall-clock Hz.', bounds=(0.1, 1000.0), read_only=True)
        self._frame_id = p('frame_id', FRAME_ID, 'Frame of robot_pose; goals in any other '
                           'frame are rejected.', read_only=True)
        self._pose_type = p('robot_pose_type', 'PoseStamped', 'Message type of robot_pose: '
                            'PoseStamped, Odometry (nav_msgs) or PoseWithCovarianceStamped.',
                            choices=tuple(ROBOT_POSE_TYPES), read_only=True)
        seed = p('seed', 0, 'Seed of the pose bias, the white pose noise and the navigation '
                 'draws (stop short, abort).', bounds=(0, 2 ** 31 - 1), read_only=True)
        noise_stddev = p('pose_noise_stddev', list(ZEROS3), 'White Gaussian noise added to '
                         'every robot_pose, standard deviations [x, y, yaw] (m, m, rad).',
                         check=_stddev_problem)
        bias_stddev = p('pose_bias_stddev', list(ZEROS3), 'Standard deviations [x, y, yaw] '
                        '(m, m, rad) of a constant pose bias drawn once per run with the '
                        'seed.', check=_stddev_problem, read_only=True)
        p('pose_bias', list(ZEROS3), 'Explicit constant bias [x, y, yaw] (m, m, rad) added '
          'to every robot_pose.', check=_offset_problem)
        p('declared_pose_stddev', [float(s) for s in noise_stddev], 'Standard deviations '
          '[x, y, yaw] (m, m, rad) of the covariance put in robot_pose messages that carry '
          'one (default: pose_noise_stddev).', check=_stddev_problem)
        p('stop_short_m', 0.0, 'Each goal ends a uniform random distance in [0, stop_short_m] '
          'short of the goal along the drive.', bounds=(0.0, 1000.0))
        p('abort_probability', 0.0, 'Probability that an accepted goal is aborted at a '
          'uniform random fraction of its drive.', bounds=(0.0, 1.0))
        self._state_file = p('state_file', '', 'State file (JSON) of the pose and drive, '
                             'restored at start; empty: none.', read_only=True)
        self._mission_sha = mission.sha256

        # Independent streams from one seed: the navigation draws depend only on the goals,
        # not on how many ticks (white-noise draws) happened in between.
        bias_seq, noise_seq, nav_seq = np.random.SeedSequence(seed).spawn(3)
        # b ~ N(0, diag(s_b^2)), drawn once
        self._drawn_bias = np.asarray(bias_stddev, dtype=float) * \
            np.random.default_rng(bias_seq).standard_normal(3)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._nav_rng = np.random.default_rng(nav_seq)

        self._position = np.array(start[:2], dtype=float)
        self._yaw = float(start[2])
        self._drive = None  # the Drive of the latest accepted goal, until it ends
        self._speed = 0.0  # distance driven in the last tick / its simulated duration
        self._goal_stamp = None  # (sec, nanosec) of the goal message last taken
        self._saved_at = -math.inf
        self._restore()
        self._driven = [self._position.copy()]  # true positions passed: start, waypoints, ends

        self._true_pub = self.create_publisher(PoseStamped, TRUE_POSE_TOPIC, TRUE_POSE_QOS)
        self._pose_pub = self.create_publisher(ROBOT_POSE_TYPES[self._pose_type],
                                               ROBOT_POSE_TOPIC, ROBOT_POSE_QOS)
        self._plan_pub = self.create_publisher(Path, ROBOT_SIM_PLAN_TOPIC, ROBOT_SIM_PLAN_QOS)
        self._status = StatusPublisher(self)
        self._map = MapInput(self, p, mission, self._status, StatusName.ROBOT_SIM_MAP,
                             self._on_world)
        self._goal_sub = self.create_subscription(PoseStamped, GOAL_POSE_TOPIC, self._on_goal,
                                                  GOAL_POSE_QOS)
        self._last_tick = time.monotonic()
        self._timer = self.create_timer(1.0 / rate, self._on_timer)
        self.get_logger().info(
            f'mission {mission.name!r}: start ({self._position[0]:.3f}, '
            f'{self._position[1]:.3f}, yaw {self._yaw:.3f}) in {self._frame_id!r}; '
            f'robot_pose is {self._pose_type}, seed {seed}')

    # --- callbacks ------------------------------------------------------------------------
    def _on_goal(self, msg: PoseStamped) -> None:
        if msg.header.frame_id != self._frame_id:
            self._reject_goal(f'frame_id must be {self._frame_id!r}, got '
                              f'{msg.header.frame_id!r}', msg.header.frame_id)
            return
        try:
            position, yaw = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self._reject_goal(str(exc), msg.header.frame_id)
            return
        stamp = (int(msg.header.stamp.sec), int(msg.header.stamp.nanosec))
        if self._goal_stamp == stamp and any(stamp):
            return  # the latched goal again after a restart: the drive restored is its own
        self._goal_stamp = stamp
        self._note_turn()
        self._drive = self._plan_drive(position, yaw)
        if self._drive is None:  # no path on the map: not driven, reported as given up
            self._save()
            self._publish_plan(None)
            self._publish_no_path(f'{NO_PATH} (in an obstacle, off the map or cut off)')
            return
        self._save()
        self._publish_plan(self._drive)
        self._publish_status(DiagnosticStatus.OK, 'goal accepted', RobotSimEvent.GOAL_ACCEPTED,
                             [('x', float(position[0])), ('y', float(position[1])),
                              ('yaw', float(yaw))])

    def _on_world(self, world) -> None:
        """Re-plan the rest of the drive on a new map (give it up if it has no path there)."""
        drive = self._drive
        if drive is None:
            return
        self._note_turn()
        path = world.path(self._position, drive.end)
        if path is None:
            self._drive = None
            self._save()
            self._publish_plan(None)
            self._publish_no_path(f'{NO_PATH} after the map changed')
            return
        drive.waypoints = np.array(path[1:], dtype=float)
        self._save()
        self._publish_plan(drive)

    def _on_timer(self) -> None:
        now = time.monotonic()
        dt = (now - self._last_tick) * self.get_parameter('time_scale').value
        self._last_tick = now
        self._speed = 0.0
        if self._drive is not None:
            self._advance(dt)
            if self._drive is None or now - self._saved_at >= SAVE_PERIOD_S:
                self._save()
        stamp = self.get_clock().now().to_msg()
        # The truth first, so a subscriber of both has it when the believed pose arrives.
        self._true_pub.publish(pose2d_to_pose_stamped(
            self._position, self._yaw, stamp, self._frame_id))
        self._pose_pub.publish(self._robot_pose(stamp))

    # --- state file -----------------------------------------------------------------------
    def _save(self) -> None:
        if not self._state_file:
            return
        drive = None
        if self._drive is not None:
            d = self._drive
            drive = {'goal': [float(v) for v in d.goal], 'goal_yaw': float(d.goal_yaw),
                     'end': [float(v) for v in d.end], 'abort_reason': d.abort_reason,
                     'waypoints': np.asarray(d.waypoints, dtype=float).tolist()}
        payload = {'position': [float(v) for v in self._position], 'yaw': float(self._yaw),
                   'drive': drive,
                   'goal_stamp': None if self._goal_stamp is None else list(self._goal_stamp),
                   'noise_rng': rng_state(self._noise_rng), 'nav_rng': rng_state(self._nav_rng)}
        saved_or_logged(lambda: write_state(self._state_file, STATE_KIND, self._mission_sha,
                                            payload), self.get_logger())
        self._saved_at = time.monotonic()

    def _restore(self) -> None:
        if not self._state_file:
            return
        log = self.get_logger()
        if restored_or_fresh(self._state_file, lambda: read_state(
                self._state_file, STATE_KIND, self._mission_sha,
                restore=self._read_payload), log) is None:
            return
        log.info(f'restored from {self._state_file}: at ({self._position[0]:.3f}, '
                 f'{self._position[1]:.3f}), {"driving" if self._drive else "standing"}')

    def _read_payload(self, payload) -> bool:
        """Check every field of a state payload, then apply it."""
        reader = StateReader(payload, 'robot_sim')
        position, yaw = reader.numbers('position', (2,)), reader.number('yaw')
        drive = None
        if not reader.is_null('drive'):
            sub = reader.sub('drive')
            waypoints = None
            if 'waypoints' in sub.tree:  # a file of a version before maps has none
                waypoints = sub.numbers('waypoints', (len(sub.items('waypoints')), 2))
                if len(waypoints) == 0 or not np.array_equal(waypoints[-1],
                                                             sub.numbers('end', (2,))):
                    raise StateError(f'{sub.path("waypoints")}: must end at the drive\'s end')
            drive = Drive(sub.numbers('goal', (2,)), sub.number('goal_yaw'),
                          sub.numbers('end', (2,)), sub.text('abort_reason'), waypoints)
        stamp = None
        if not reader.is_null('goal_stamp'):
            items = reader.items('goal_stamp', length=2)
            stamp = tuple(StateReader.check_int(v, reader.path('goal_stamp'), 0) for v in items)
        apply_noise = restore_rng(reader, 'noise_rng', self._noise_rng)
        apply_nav = restore_rng(reader, 'nav_rng', self._nav_rng)
        apply_noise()
        apply_nav()
        self._position, self._yaw, self._drive, self._goal_stamp = position, yaw, drive, stamp
        return True

    # --- helpers --------------------------------------------------------------------------
    def _plan_drive(self, goal, goal_yaw: float):
        """
        Draw how the drive to a new goal ends (stop short, abort) and return it.

        Without a map the drive is the straight line; with one it follows the map's
        waypoints, and a goal without a path returns None (the draws are made all the same).
        """
        u_short, u_abort, u_fraction = self._nav_rng.random(3)  # always 3: a stable stream
        short = float(u_short) * self.get_parameter('stop_short_m').value  # s ~ U[0, s_max]
        probability = self.get_parameter('abort_probability').value
        aborts = u_abort < probability  # u ~ U[0, 1): P(abort) = p exactly, never at p = 0
        fraction = float(u_fraction)
        reason = '' if not aborts else (
            f'simulated navigation failure (abort_probability {probability:g}) '
            f'after {100.0 * fraction:.0f} % of the drive')
        goal = np.array(goal, dtype=float)
        world = self._map.world
        if world is None:
            end = drive_end(self._position, goal, short)
            if aborts:
                end = self._position + (end - self._position) * fraction
            return Drive(goal, float(goal_yaw), end, reason)
        path = world.path(self._position, goal)
        if path is None:
            return None
        if short > 0.0 or aborts:
            # D_end = max(0, L - s), times the abort fraction, along the waypoints.
            reach = max(0.0, polyline_length(path) - short) * (fraction if aborts else 1.0)
            path = polyline_cut(path, reach)
        end = path[-1].copy() if len(path) > 1 else self._position.copy()
        waypoints = np.array(path[1:], dtype=float) if len(path) > 1 else end[None].copy()
        return Drive(goal, float(goal_yaw), end, reason, waypoints)

    def _advance(self, dt: float) -> None:
        """Move up to max_speed * dt along the drive's waypoints (straight, segment by segment)."""
        drive = self._drive
        speed = self.get_parameter('max_speed_mps').value
        step = speed * dt
        travelled = 0.0
        last = None  # the last leg moved along this tick
        while True:
            delta = drive.waypoints[0] - self._position
            distance = float(np.hypot(delta[0], delta[1]))
            if distance > step:
                self._position = self._position + delta * (step / distance)
                self._yaw = math.atan2(delta[1], delta[0])  # face the direction of travel
                self._speed = speed
                return
            self._position = drive.waypoints[0].copy()
            step -= distance
            travelled += distance
            if distance > 0.0:
                last = delta
            if len(drive.waypoints) == 1:
                break
            drive.waypoints = drive.waypoints[1:]
            self._driven.append(self._position.copy())
        self._driven.append(self._position.copy())
        if dt > 0.0:
            self._speed = travelled / dt
        self._drive = None
        if drive.abort_reason:  # stopped on the way: the yaw stays that of the travel
            if last is not None:
                self._yaw = math.atan2(last[1], last[0])
            self.get_logger().warning(f'goal aborted: {drive.abort_reason}')
            self._publish_status(DiagnosticStatus.WARN, 'goal aborted',
                                 RobotSimEvent.GOAL_ABORTED,
                                 [*self._pose_values(), (StatusKey.REASON, drive.abort_reason)])
            return
        self._yaw = drive.goal_yaw
        self._publish_status(DiagnosticStatus.OK, 'goal reached', RobotSimEvent.GOAL_REACHED,
                             self._pose_values())

    def _note_turn(self) -> None:
        """Record where the robot is when its drive changes (a new goal or map)."""
        if not np.array_equal(self._driven[-1], self._position):
            self._driven.append(self._position.copy())

    @property
    def driven_path(self) -> np.ndarray:
        """Return the true positions (K, 2) passed: the start, every waypoint, every end."""
        return np.array(self._driven, dtype=float)

    @property
    def world(self):
        """Return the World the robot drives in (None: free space)."""
        return self._map.world

    def _publish_plan(self, drive) -> None:
        """Publish the drive's waypoints from the robot's position (empty: no drive)."""
        msg = Path()
        msg.header.frame_id = self._frame_id
        msg.header.stamp = self.get_clock().now().to_msg()
        if drive is not None:
            points = [self._position, *drive.waypoints]
            # Each pose faces along its leg; the last one the goal's yaw.
            headings = [math.atan2(b[1] - a[1], b[0] - a[0])
                        for a, b in zip(points, points[1:])] + [drive.goal_yaw]
            for point, heading in zip(points, headings):
                msg.poses.append(pose2d_to_pose_stamped(point, heading, msg.header.stamp,
                                                        self._frame_id))
        self._plan_pub.publish(msg)

    def _publish_no_path(self, reason: str) -> None:
        self.get_logger().warning(f'goal aborted: {reason}')
        self._publish_status(DiagnosticStatus.WARN, 'goal aborted', RobotSimEvent.GOAL_ABORTED,
                             [*self._pose_values(), (StatusKey.REASON, reason)])

    def _pose_values(self):
        return [('x', float(self._position[0])), ('y', float(self._position[1])),
                ('yaw', float(self._yaw))]

    def _robot_pose(self, stamp):
        """Return the robot_pose message of this tick: the truth plus the pose offset."""
        # offset = pose_bias + b + diag(s_white) z, z ~ N(0, I) drawn on every tick
        z = self._noise_rng.standard_normal(3)
        offset = np.asarray(self.get_parameter('pose_bias').value, dtype=float) + \
            self._drawn_bias + \
            np.asarray(self.get_parameter('pose_noise_stddev').value, dtype=float) * z
        position, yaw = self._position, self._yaw
        if np.any(offset):  # else the truth itself, bit for bit
            position = position + offset[:2]
            yaw = yaw + float(offset[2])
        declared = np.asarray(self.get_parameter('declared_pose_stddev').value, dtype=float)
        msg = robot_pose_message(self._pose_type, position, yaw, np.diag(declared ** 2),
                                 stamp, self._frame_id)
        if isinstance(msg, Odometry):
            # The commanded velocity in the base frame: forward along the heading it drove.
            msg.twist.twist.linear.x = float(self._speed)
        return msg

    def _reject_goal(self, reason: str, frame_id: str) -> None:
        self.get_logger().warning(f'goal rejected: {reason}')
        self._publish_status(DiagnosticStatus.WARN, 'goal rejected',
                             RobotSimEvent.GOAL_REJECTED,
                             [(StatusKey.REASON, reason), ('frame_id', frame_id)])

    def _publish_status(self, level, message: str, event: RobotSimEvent, values) -> None:
        self._status.publish(StatusName.ROBOT_SIM, level, message,
                             [(StatusKey.EVENT, event), *values])


def main(args=None):
    """Run the robot_sim node until shutdown."""
    run_node(RobotSimNode, NodeName.ROBOT_SIM.value, args)


if __name__ == '__main__':
    main()
