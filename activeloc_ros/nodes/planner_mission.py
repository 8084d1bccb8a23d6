"""
The planner node's mission: the state machine of one configured mission (no lifecycle).

The cycle is decide -> ``goal_pose`` -> wait until ``robot_pose`` reaches it ->
``observe_target`` -> wait for the observation's outcome -> decide again, with the decision
logic of :mod:`activeloc_ros.planners` (this module only converts messages and keeps time).
:class:`MissionRun` is built by the node's ``configure`` transition and dropped by
``cleanup``; it commands only while :attr:`MissionRun.active` (the node's ``activate`` /
``deactivate``); its inputs are :mod:`activeloc_ros.nodes.planner_inputs`.

Poses. The policy's views are RIG poses. The decision position is the rig centre of the
latest robot pose (:mod:`activeloc_ros.nodes.pose_input`: base pose + ``camera_mount``); the
goal published on ``goal_pose`` is the BASE pose that puts the rig at the view
(:func:`~activeloc_ros.estimation.rig_pose.base_from_rig`); arrival is judged on the base
pose received against that base goal (:mod:`activeloc_ros.nodes.arrival`, tolerances
``goal_tolerance_m`` and ``yaw_tolerance_rad``); ``path`` (and the distance) records the
rig centre actually reached at each observation.

A goal given up (robot_sim's status ``goal_aborted`` stamped after the goal was sent; a Nav2
robot simply stops: it stood still outside the tolerance for ``goal_stall_s``) is sent again, up to
``max_goal_attempts`` sends in all; after the last one the picture is taken from where the
robot stands (a warning is logged) in free space, while with a map (the planner's ``world``)
the view is unreachable, as below: a robot that cannot get there is blocked by the map.

Unreachable goals. A goal not reached within the goal timeout of its decision (node clock;
parameter ``goal_timeout_s``, or with 0 derived at the decision as GOAL_TIMEOUT_MARGIN_S +
GOAL_TIMEOUT_FACTOR x the travel length from the robot's base to the base goal (the map's
path length where it has one, else the straight line) / the mission's ``max_speed_mps``) is
unreachable: the planner is told so (``report_unreachable``: no picture was taken, not a
miss, and that view is not asked again for that target), the status ``planner`` says
``reason`` ``goal unreachable`` (PlannerReason), and the next decision is taken at once.

Deactivating while driving cancels the goal by publishing the robot's current base pose as
the goal; activating again re-sends the goal.

Outcome of an observation of target i: the kf's status for target i (status ``kf`` on
``diagnostics``): ``fused`` is a measurement, ``negative`` (a miss fused: the sensor saw
nothing) or ``rejected`` a miss. After ``fused`` or ``negative`` the run waits until the
estimate stamped with the status's ``stamp`` has arrived and, if the cloud of target i was
not empty at the request or the status's ``phase`` is ``search`` (the kf re-opened the
search), the cloud with that stamp too (the three topics are separate, so they may arrive in
any order); then it decides. A rejection changes nothing the kf publishes: it decides at
once. The stereo sensor's ``error`` (status ``stereo_sensor``) is a miss too (no picture was
taken), and so is ``observe_timeout_s`` without an outcome (with a known outcome whose
estimate or cloud is late, that outcome; without the kf's status, a sensor hit followed by a
new estimate is a measurement). The sensor's error ``no robot pose`` says nothing about
visibility: the request is repeated every 0.1 s instead, within the same timeout.

A planner that solves part of its policy online (the DP planner with an approximate policy:
it solves the window of each target it switches to) decides in a worker thread, so that the
node's executor goes on serving the other callbacks meanwhile; the robot stands still (the
last observation is done, no goal is out) until the decision is back, which a guard
condition hands to the executor. Its windows are solved in a process of their own
(:class:`~activeloc_ros.solver.window_dp.ProcessWindowSolver`: in a thread they would wait
for the executor's GIL). Other planners decide in the timer's callback.

Every time (timeouts, the settle and stall times, the retry period, pose staleness) is the
node clock's, so ``use_sim_time`` with ``/clock`` drives them; the state machine itself is
polled by a steady timer at ``tick_hz``, which does not wait for ``/clock``.
"""

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
import math
import time
from typing import List, Optional, Tuple

from activeloc_ros.estimation.rig_pose import base_from_rig, rig_from_base
from activeloc_ros.nodes import planner_state
from activeloc_ros.nodes.arrival import ArrivalCheck
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, stamp_to_nanoseconds, status_values,
)
from activeloc_ros.nodes.interface import (
    FRAME_ID, GOAL_POSE_QOS, GOAL_POSE_TOPIC, OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC,
    PLANNER_MARKERS_QOS, PLANNER_MARKERS_TOPIC, PLANNER_PATH_QOS, PLANNER_PATH_TOPIC,
    PlannerReason, PlannerState, RobotSimEvent, StatusKey, StatusName,
)
from activeloc_ros.nodes.markers import mission_markers
from activeloc_ros.nodes.planner_inputs import PlannerInputs
from activeloc_ros.persistence import restored_or_fresh, saved_or_logged
from activeloc_ros.planners.base import Action, FAILED
from activeloc_ros.solver.window_dp import ProcessWindowSolver, solve_window
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.task import Future
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

RETRY_PERIOD_S = 0.1
GOAL_TIMEOUT_MARGIN_S = 10.0
GOAL_TIMEOUT_FACTOR = 3.0
"""The derived goal timeout: margin + factor x travel length / max speed (seconds)."""
MAX_REQUESTS = 3
"""Requests of one picture that the sensor never answered before it counts as a miss."""


@dataclass
class MissionState:
    """
    What the mission has done and is doing: the part of the planner to save and restore.

    The per-target logs (measurements, misses, status) are the planner's own
    (``planner.targets``, with its step); everything the node re-learns from latched topics
    after a restart (robot pose, estimates, clouds) is in :class:`PlannerInputs` instead.
    """

    phase: PlannerState = PlannerState.WAITING
    goal: Optional[Action] = None  # the view (rig pose) driven to or observed
    goal_base: Optional[Tuple[np.ndarray, float]] = None  # the base pose commanded for it
    goal_attempts: int = 0  # sends of the current goal
    decisions: int = 0
    path: List[np.ndarray] = field(default_factory=list)  # rig centres at observations
    outcomes: List[bool] = field(default_factory=list)  # measured? per observation
    latencies: List[float] = field(default_factory=list)  # seconds per decision


class MissionRun:
    """
    One configured mission of the planner node (module docstring).

    :param node: the lifecycle node (its parameters, clock, logger, publishers).
    :param mission: the Mission.
    :param planner: the planner (with its search phase) deciding the actions.
    :param mount: [x, y, yaw] of the rig in the base frame.
    :param status: the node's StatusPublisher.
    :param reject: reject(what, reason): the node's report of a refused input.
    :param state_file: the planner's state file ('' for none): :mod:`.planner_state`.
    """

    def __init__(self, node, mission, planner, mount, status, reject, state_file=''):
        self.node, self.mission, self.planner = node, mission, planner
        self.mount = list(mount)
        self.names = [t.name for t in mission.targets]
        self.status = status
        self.state = MissionState()
        self.active = False
        self.done = Future()
        self.arrival = ArrivalCheck()
        self.aborted = False  # robot_sim gave the current goal up
        self.goal_sent_ns = 0  # node-clock time the current goal was last sent
        self.goal_deadline = math.inf  # node-clock time by which the current goal is reached
        self.goal_timeout = math.inf  # its timeout (s)
        self.resume = False  # a goal was cancelled by deactivate: re-send it on activate
        self.observe_sent_at = 0.0
        self.retry_at = None  # when to repeat a request the sensor could not serve yet
        self.requests = 0  # requests of the current picture
        self.state_file = state_file
        self._last_block = ''
        self.goal_pub = node.create_lifecycle_publisher(PoseStamped, GOAL_POSE_TOPIC,
                                                        GOAL_POSE_QOS)
        self.observe_pub = node.create_lifecycle_publisher(String, OBSERVE_TARGET_TOPIC,
                                                           OBSERVE_TARGET_QOS)
        self.path_pub = node.create_lifecycle_publisher(Path, PLANNER_PATH_TOPIC,
                                                        PLANNER_PATH_QOS)
        self.markers_pub = node.create_lifecycle_publisher(MarkerArray, PLANNER_MARKERS_TOPIC,
                                                           PLANNER_MARKERS_QOS)
        # The diagnostics subscription comes last: once it is in the graph, the run exists.
        self.inputs = PlannerInputs(node, self.names, reject, self._now, self._check_outcome,
                                    self._on_diagnostics)
        self.timer = node.create_timer(1.0 / node.get_parameter('tick_hz').value, self._tick,
                                       clock=Clock(clock_type=ClockType.STEADY_TIME))
        # Decisions that may solve a window of the global DP run in a worker (docstring).
        self.worker, self.deciding, self.decided, self.solver = None, None, None, None
        if getattr(planner, 'approx', False):
            self.worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix='planner')
            self.decided = node.create_guard_condition(self._on_decided)
            self.solver = planner.window_solver = ProcessWindowSolver()

    def destroy(self) -> None:
        """Drop the publishers, subscriptions and timer (cleanup)."""
        if self.worker is not None:
            self.worker.shutdown(wait=True)  # a decision under way ends first
            self.node.destroy_guard_condition(self.decided)
            self.solver.close()
            self.planner.window_solver = solve_window
            self.worker, self.deciding, self.solver = None, None, None
        self.node.destroy_timer(self.timer)
        self.inputs.destroy()
        for pub in (self.goal_pub, self.observe_pub, self.path_pub, self.markers_pub):
            self.node.destroy_lifecycle_publisher(pub)

    # --- compatibility views -----------------------------------------------------------
    @property
    def goal(self) -> Optional[Action]:
        """Return the current view (rig pose), None before the first decision."""
        return self.state.goal

    @property
    def distance_m(self) -> float:
        """Return the length of the rig's path from its start through every observation."""
        robot = self.mission.robot
        start, _ = rig_from_base(robot.start, robot.start_yaw, self.mount)
        points = [start] + self.state.path
        return float(sum(np.linalg.norm(b - a) for a, b in zip(points[:-1], points[1:])))

    def _param(self, name: str):
        return self.node.get_parameter(name).value

    def _now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    # --- state file --------------------------------------------------------------------
    def save(self) -> None:
        """Write the state file (if any): called at every change of phase."""
        if self.state_file:
            saved_or_logged(lambda: planner_state.save(
                self.state_file, self.mission, self.planner, self.state,
                self.inputs.request_stamp, self.inputs.searched_at_request,
                self.inputs.estimate_stamps), self.node.get_logger())

    def restore(self) -> None:
        """Go on from the state file, if there is one it accepts (:mod:`.planner_state`)."""
        if not self.state_file:
            return
        log = self.node.get_logger()
        fields = restored_or_fresh(self.state_file, lambda: planner_state.load(
            self.state_file, self.mission, self.planner), log)
        if fields is None:
            return
        s = self.state
        s.phase, s.goal_base = fields['phase'], fields['goal_base']
        s.goal = self.planner.last
        s.goal_attempts, s.decisions = fields['goal_attempts'], fields['decisions']
        s.path = [row.copy() for row in fields['path']]
        s.outcomes = [bool(v) for v in fields['outcomes']]
        s.latencies = [float(v) for v in fields['latencies']]
        # Estimates older than the ones it had are refused; the latched ones are not older.
        self.inputs.estimate_stamps = [max(a, int(b)) for a, b in zip(
            self.inputs.estimate_stamps, fields['estimate_stamps'])]
        if s.phase == PlannerState.DRIVING:
            self.resume = True  # sent again once active with a robot pose
        elif s.phase == PlannerState.OBSERVING:
            self.inputs.start_observation(s.goal.target)
            self.inputs.request_stamp = fields['request_stamp']
            self.inputs.searched_at_request = fields['searched_at_request']
            self.observe_sent_at, self.requests = self._now(), 1
        elif s.phase == PlannerState.COMPLETE:
            self.done.set_result(self.planner.done_reason)
            self._publish_state(self.planner.done_reason)
        logs = self.planner.targets
        log.info(f'restored from {self.state_file}: {s.phase}, {s.decisions} decisions, '
                 f'{sum(t.measurements for t in logs)} measurements, '
                 f'{sum(t.misses for t in logs)} misses')

    # --- lifecycle ---------------------------------------------------------------------
    def activate(self) -> None:
        """Start (or resume) commanding: re-send a cancelled goal, or decide."""
        self.active = True
        self._last_block = ''
        self._resume_goal()  # else the next tick decides (WAITING) or goes on

    def _resume_goal(self) -> bool:
        """Re-send a goal cancelled (or restored) while driving; False while no pose."""
        if not self.resume or self.state.phase != PlannerState.DRIVING:
            return True
        if self.inputs.pose is None:
            return False
        self.resume = False
        self.state.goal_attempts = 0
        self._send_goal(self._now())
        return True

    def deactivate(self) -> None:
        """Pause: no new goal; cancel the current one with the robot's current base pose."""
        self.active = False
        pose = self.inputs.pose
        if self.state.phase == PlannerState.DRIVING:
            self.resume = True
            if pose is not None:
                self.goal_pub.publish(pose2d_to_pose_stamped(
                    pose.position, pose.yaw, self.node.get_clock().now().to_msg(), FRAME_ID))
                self.node.get_logger().info('deactivated: goal cancelled (the robot pose sent '
                                            'as the goal)')
        self._publish_state('deactivated')

    # --- events ------------------------------------------------------------------------
    def on_pose(self, pose) -> None:
        """Take a valid RobotPose (the node's RobotPoseInput callback)."""
        now = self._now()
        self.inputs.take_pose(pose, now)
        if self.state.decisions == 0 and self.state.phase == PlannerState.WAITING and \
                self.deciding is None:
            # Before the first decision: ready for it where the robot stands (a cached
            # tree makes this a look-up from the second pose in the same cell on).
            self.planner.prepare(self.inputs.pose.centre)
        self.arrival.pose(pose.position, pose.yaw, now, self._param('goal_tolerance_m'),
                          self._param('yaw_tolerance_rad'))

    def _on_diagnostics(self, msg) -> None:
        phase = self.state.phase
        if phase == PlannerState.DRIVING:
            self._note_abort(msg)
        if phase != PlannerState.OBSERVING or self.inputs.outcome is not None:
            return
        result = self.inputs.observation_result(msg, self.names[self.state.goal.target])
        if result == 'retry':
            self.retry_at = self._now() + RETRY_PERIOD_S  # not a miss: ask again
        elif result == 'error':
            self._finish_observation(False)  # refused: no picture, nothing for the kf
        elif result == 'outcome':
            self._check_outcome()

    def _note_abort(self, msg) -> None:
        """Flag robot_sim's goal_aborted, unless stamped before the current goal was sent."""
        if stamp_to_nanoseconds(msg.header.stamp) < self.goal_sent_ns:
            return  # about an older goal (robot_sim reports where it stopped, not the goal)
        for status in msg.status:
            if status.name == StatusName.ROBOT_SIM and \
                    status_values(status).get(StatusKey.EVENT) == RobotSimEvent.GOAL_ABORTED:
                self.aborted = True

    def _check_outcome(self) -> None:
        """Finish the observation once the kf's outcome and what it published are in."""
        if self.state.phase != PlannerState.OBSERVING:
            return
        measured = self.inputs.outcome_complete(self.state.goal.target)
        if measured is not None:
            self._finish_observation(measured)

    # --- state machine -----------------------------------------------------------------
    def _tick(self) -> None:
        phase = self.state.phase
        if phase == PlannerState.COMPLETE:
            return
        now = self._now()
        if phase == PlannerState.OBSERVING:
            self._tick_observing(now)
        elif not self.active:
            return
        elif phase == PlannerState.WAITING:
            self._try_decide(now)
        elif phase == PlannerState.DRIVING:
            self._tick_driving(now)

    def _tick_observing(self, now: float) -> None:
        if now - self.observe_sent_at > self._param('observe_timeout_s'):
            i = self.state.goal.target
            if self.active and self.inputs.outcome is None and not self.inputs.sensor_heard \
                    and self.requests < MAX_REQUESTS:
                # No word from the sensor at all: the request was lost (the sensor was down,
                # or this node restarted before sending it). Ask again.
                self.requests += 1
                self.observe_sent_at = now
                self.node.get_logger().warning(
                    f'observation of {self.names[i]}: no answer from the sensor; asking again '
                    f'(request {self.requests} of {MAX_REQUESTS})')
                self.observe_pub.publish(String(data=self.names[i]))
                return
            measured = self.inputs.timeout_outcome(i, self.observe_sent_at)
            self.node.get_logger().warning(
                f'observation of {self.names[i]}: no complete outcome in time (kf status '
                f'{"in" if self.inputs.outcome else "missing"}); counting a '
                f'{"measurement" if measured else "miss"}')
            self._finish_observation(measured)
        elif self.active and self.retry_at is not None and now >= self.retry_at:
            self.retry_at = None
            self.observe_pub.publish(String(data=self.names[self.state.goal.target]))

    def _tick_driving(self, now: float) -> None:
        if not self._resume_goal():
            return
        tol, ytol = self._param('goal_tolerance_m'), self._param('yaw_tolerance_rad')
        if self.arrival.arrived(tol, ytol, now):
            self._observe(now)
            return
        if now >= self.goal_deadline:
            self._unreachable(now, f'not reached within {self._timeout_text()}')
            return
        stale = self.inputs.stale(now, self._param('stale_timeout_s'))
        if stale:
            self._blocked(stale)
            return
        if not (self.aborted or self.arrival.stalled(tol, ytol, self._param('goal_stall_s'),
                                                     now)):
            return
        why = 'aborted' if self.aborted else 'stalled'
        name = self.names[self.state.goal.target]
        if self.state.goal_attempts < self._param('max_goal_attempts'):
            self.node.get_logger().info(
                f'goal for {name} {why} (send {self.state.goal_attempts}): sending it again')
            self._send_goal(now)
            return
        if self.planner.world is not None:
            self._unreachable(now, f'{why} after {self.state.goal_attempts} sends')
            return
        self.node.get_logger().warning(
            f'goal for {name} {why} after {self.state.goal_attempts} sends: observing from '
            f'where the robot stands')
        self._observe(now)

    def _timeout_text(self) -> str:
        return f'{self.goal_timeout:.3g} s'

    def _goal_timeout(self) -> float:
        """Return the current goal's timeout (s): the parameter's, or derived (docstring)."""
        timeout = self._param('goal_timeout_s')
        if timeout > 0.0:
            return timeout
        start = self.inputs.pose.position
        goal = self.state.goal_base[0]
        length = float(np.linalg.norm(np.asarray(goal) - start))
        world = self.planner.world
        if world is not None:
            on_map = float(world.travel(start, goal))
            if math.isfinite(on_map):
                length = on_map
        return GOAL_TIMEOUT_MARGIN_S + GOAL_TIMEOUT_FACTOR * length / \
            self.mission.robot.max_speed_mps

    def _unreachable(self, now: float, why: str) -> None:
        """Tell the planner the current goal cannot be reached, and decide again."""
        name = self.names[self.state.goal.target]
        self.node.get_logger().warning(
            f'goal for {name} unreachable ({why}): that view is not asked again for {name}')
        self.planner.report_unreachable()
        self.state.phase = PlannerState.WAITING
        self.goal_deadline = math.inf
        self.save()
        self._publish_state(PlannerReason.GOAL_UNREACHABLE)
        self._try_decide(now)

    def _blocked(self, reason: str) -> None:
        if reason != self._last_block:
            self._last_block = reason
            self._publish_state(reason)

    def _try_decide(self, now: float) -> None:
        if self.deciding is not None:
            return  # the worker is deciding
        if not self.active:
            self._blocked('inactive')
            return
        reason = self.inputs.not_ready(now, self._param('stale_timeout_s'))
        if reason:
            self._blocked(reason)
            return
        self._last_block = ''
        inputs = (self.inputs.pose.centre.copy(), list(self.inputs.estimates),
                  list(self.inputs.clouds))
        if self.worker is None:
            self._decided(*self._decide(*inputs), now)
            return
        self.deciding = self.worker.submit(self._decide, *inputs)
        self.deciding.add_done_callback(lambda _: self.decided.trigger())

    def _decide(self, position, estimates, clouds):
        """Return the planner's next action and the seconds it took."""
        tic = time.perf_counter()
        action = self.planner.next_action(position, estimates, clouds)
        return action, time.perf_counter() - tic

    def _on_decided(self) -> None:
        """Take the worker's decision (guard condition callback, in the executor)."""
        future, self.deciding = self.deciding, None
        if future is not None and self.worker is not None:
            self._decided(*future.result(), self._now())

    def _decided(self, action, seconds: float, now: float) -> None:
        """Act on a decision (taken in `seconds`): drive to its view, or end the mission."""
        self.state.latencies.append(seconds)
        self.state.decisions += 1
        if action is None:
            self.state.phase = PlannerState.COMPLETE
            self.save()
            self._publish_state(self.planner.done_reason)
            self._publish_markers()
            self.node.get_logger().info(f'mission complete: {self.planner.done_reason}')
            if not self.done.done():
                self.done.set_result(self.planner.done_reason)
            return
        self.state.goal = action
        self.state.goal_base = base_from_rig(action.position, action.heading, self.mount)
        self.state.goal_attempts = 0
        self.state.phase = PlannerState.DRIVING
        self.save()  # before the goal goes out: a restart sends it again
        if not self.active:  # deactivated while the worker decided: sent on activate
            self.resume = True
            return
        stamp = self._send_goal(now)
        self._publish_path(stamp)
        self._publish_markers()
        self._publish_state(action.note)
        # The goal is out: while the robot drives, grow what the decision there will read.
        self.planner.prepare(action.position)

    def _send_goal(self, now: float):
        """Publish the base goal (again); return its stamp."""
        position, yaw = self.state.goal_base
        pose = self.inputs.pose
        self.arrival.start(position, yaw, (pose.position, pose.yaw), now)
        if self.state.goal_attempts == 0:  # a new decision (or resumed): its deadline
            self.goal_timeout = self._goal_timeout()
            self.goal_deadline = now + self.goal_timeout
        self.aborted = False
        self.state.goal_attempts += 1
        now_msg = self.node.get_clock().now()
        self.goal_sent_ns = now_msg.nanoseconds
        stamp = now_msg.to_msg()
        self.goal_pub.publish(pose2d_to_pose_stamped(position, yaw, stamp, FRAME_ID))
        return stamp

    def _observe(self, now: float) -> None:
        self.state.path.append(self.inputs.pose.centre.copy())
        self.observe_sent_at = now
        self.retry_at = None
        self.requests = 1
        self.inputs.start_observation(self.state.goal.target)
        self.state.phase = PlannerState.OBSERVING
        self.save()  # before the request: a restart waits for its outcome or asks again
        self.observe_pub.publish(String(data=self.names[self.state.goal.target]))

    def _finish_observation(self, measured: bool) -> None:
        self.inputs.outcome = None
        self.planner.report(measured)
        self.state.outcomes.append(measured)
        self.state.phase = PlannerState.WAITING
        self.save()
        self._try_decide(self._now())

    # --- outputs -----------------------------------------------------------------------
    def _publish_state(self, reason: str = '') -> None:
        logs = self.planner.targets
        goal = self.state.goal
        target = self.names[goal.target] if goal is not None else ''
        stale = reason.startswith('robot_pose is stale')
        level = DiagnosticStatus.WARN if stale else DiagnosticStatus.OK
        self.status.publish(StatusName.PLANNER, level, self.state.phase, [
            (StatusKey.STATE, self.state.phase), (StatusKey.TARGET, target),
            ('step', getattr(self.planner, 'step', '')), ('decisions', self.state.decisions),
            ('measurements', sum(t.measurements for t in logs)),
            ('misses', sum(t.misses for t in logs)),
            ('failed', ','.join(n for n, t in zip(self.names, logs) if t.status == FAILED)),
            ('lifecycle', 'active' if self.active else 'inactive'),
            ('goal_attempts', self.state.goal_attempts), (StatusKey.REASON, reason),
            ('unreachable', sum(len(views) for views in self.planner.unreachable))])

    def _publish_path(self, stamp) -> None:
        msg = Path()
        msg.header.frame_id = FRAME_ID
        msg.header.stamp = stamp
        goal = self.state.goal
        target = self.inputs.estimates[goal.target][0]
        points = [goal.position] + self.planner.planned_path(self.inputs.estimates)[1:]
        for point in points:
            yaw = math.atan2(target[1] - point[1], target[0] - point[0])
            msg.poses.append(pose2d_to_pose_stamped(point, yaw, stamp, FRAME_ID))
        self.path_pub.publish(msg)

    def _publish_markers(self) -> None:
        stamp = self.node.get_clock().now().to_msg()
        self.markers_pub.publish(mission_markers(
            self.names, self.inputs.estimates, self.planner, self.state.goal, stamp, FRAME_ID))
