"""
Mission planner: node ``planner``.

Runs the cycle decide -> ``goal_pose`` -> wait until ``robot_pose`` reaches it ->
``observe_target`` -> wait for the observation's outcome -> decide again, with the
decision logic of :mod:`activeloc_ros.planners.dp` (the node only converts messages).

Outcome of an observation: a hit when a new ``targets/<name>/estimate`` arrives after the
request (the filter fused the measurement); a miss when the stereo sensor reports
``result`` = ``miss`` or ``error`` for that target on ``diagnostics`` (status name
``stereo_sensor``), when the filter reports ``result`` = ``rejected`` for it (status
``kf``), or when nothing arrives within ``observe_timeout_s``. The sensor's error
``no robot pose`` (it started, or restarted, after the robot and has no pose yet) says
nothing about visibility: the request is repeated every 0.1 s instead, within the same
``observe_timeout_s``.

Inputs are untrusted: a robot pose or estimate in the wrong frame, with non-finite
numbers, a non-positive-definite covariance, or an estimate stamped before the last one of
its target is rejected and counted on ``diagnostics`` (status ``planner/input``); no goal
is published while the robot pose is older than ``stale_timeout_s``.

Mission state is published on ``diagnostics`` as status ``planner`` with keys ``state``
(waiting | driving | observing | complete), ``target``, ``step``, ``decisions``,
``measurements``, ``misses``, ``failed``, ``reason``. When the policy stops, the node
publishes ``state`` = ``complete`` and stops commanding.

Topic names, QoS, status names and the values above are those of
:mod:`activeloc_ros.nodes.interface` (the planner reads the sensor's and the filter's
values from there, never spelled again here).
"""

import math
import time
from typing import Optional

from activeloc_ros.estimation.kalman import check_cov, FilterInputError
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, pose_cov_to_numpy, pose_stamped_to_pose2d, stamp_to_seconds,
    status_values,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, ESTIMATE_QOS, estimate_topic, FRAME_ID, GOAL_POSE_QOS,
    GOAL_POSE_TOPIC, KfResult, NodeName, OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC,
    PLANNER_MARKERS_QOS, PLANNER_MARKERS_TOPIC, PLANNER_PATH_QOS, PLANNER_PATH_TOPIC,
    PlannerState, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC, SensorReason, SensorResult, StatusKey,
    StatusName,
)
from activeloc_ros.nodes.markers import mission_markers
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.planners.base import FAILED
from activeloc_ros.planners.registry import make_planner, PLANNERS
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.policy_file import load_policy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.node import Node
from rclpy.task import Future
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

RETRY_PERIOD_S = 0.1
# Outcome statuses the planner reads, and the results among them that count as a miss.
OUTCOME_STATUS_NAMES = (StatusName.STEREO_SENSOR, StatusName.KF)
MISS_RESULTS = (SensorResult.MISS, SensorResult.ERROR, KfResult.REJECTED)


class PlannerNode(Node):
    """
    Execute a precomputed policy (or a baseline planner) against live estimates.

    :param policy: an already loaded Policy (in-process simulation); by default the
        ``policy_file`` parameter is loaded and validated against ``mission``.
    :param kwargs: forwarded to :class:`rclpy.node.Node`.
    :raises PolicyFileError, MissionError: at start, before anything is published.
    """

    def __init__(self, policy: Optional[Policy] = None, **kwargs):
        super().__init__(NodeName.PLANNER.value, **kwargs)
        try:
            p = NodeParameters(self).declare
            mission_arg = p('mission', 'hex10', 'Mission preset name or YAML path; must '
                            'match the policy file.', read_only=True)
            policy_file = p('policy_file', '', 'Policy .npz from `activeloc precompute`; '
                            'empty: solve at start.', read_only=True)
            kind = p('planner', 'dp', f'Planner: one of {", ".join(PLANNERS)}.',
                     choices=PLANNERS, read_only=True)
            seed = p('seed', 0, 'Seed of randomised planners (the random baseline).',
                     bounds=(0, 2 ** 31 - 1), read_only=True)
            p('goal_tolerance_m', 0.05, 'Distance at which the robot counts as arrived at '
              'the goal.', bounds=(1e-4, 10.0))
            p('observe_timeout_s', 5.0, 'Wall seconds to wait for an observation outcome '
              'before a miss.', bounds=(0.01, 600.0))
            p('stale_timeout_s', 5.0, 'A robot pose older than this (wall seconds) blocks '
              'new goals.', bounds=(0.01, 3600.0))
            p('tick_hz', 50.0, 'Rate of the state-machine timer.', bounds=(1.0, 1000.0),
              read_only=True)
            mission = load_mission(mission_arg)
            if policy is None and kind == 'dp' or policy_file:
                policy = self._load_policy(policy_file, mission)
            self.planner = make_planner(kind, mission, policy, seed=seed)
        except BaseException:
            # Refused at start: leave nothing in the graph (this half-built node's
            # parameter services and /rosout, /parameter_events publishers).
            self.destroy_node()
            raise
        self.mission = mission
        self.names = [t.name for t in mission.targets]

        self.state = PlannerState.WAITING
        self.pose = None  # (position (2,), yaw, wall time received)
        self.estimates = [None] * len(self.names)  # (x, P) per target
        self.estimate_stamps = [-math.inf] * len(self.names)
        self.estimate_arrivals = [-math.inf] * len(self.names)
        self.goal = None  # Action
        self.goal_sent_at = 0.0
        self.observe_sent_at = 0.0
        self.retry_at = None  # when to repeat a request the sensor could not serve yet
        self.decisions = 0
        self.rejected = 0
        self.path = []  # robot positions at each observation
        self.outcomes = []  # True (hit) / False (miss) per observation
        self.latencies = []  # seconds per decision
        self.done = Future()
        self._last_block = ''

        self.goal_pub = self.create_publisher(PoseStamped, GOAL_POSE_TOPIC, GOAL_POSE_QOS)
        self.observe_pub = self.create_publisher(String, OBSERVE_TARGET_TOPIC,
                                                 OBSERVE_TARGET_QOS)
        self.path_pub = self.create_publisher(Path, PLANNER_PATH_TOPIC, PLANNER_PATH_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, PLANNER_MARKERS_TOPIC,
                                                 PLANNER_MARKERS_QOS)
        self.status = StatusPublisher(self)
        self.create_subscription(PoseStamped, ROBOT_POSE_TOPIC, self._on_pose, ROBOT_POSE_QOS)
        for i, name in enumerate(self.names):
            self.create_subscription(
                PoseWithCovarianceStamped, estimate_topic(name),
                lambda msg, i=i: self._on_estimate(i, msg), ESTIMATE_QOS)
        self.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diagnostics,
                                 DIAGNOSTICS_QOS)
        self.timer = self.create_timer(1.0 / self.get_parameter('tick_hz').value, self._tick)
        self.get_logger().info(
            f'planner {self.planner.name!r} ready for mission {mission.name!r} '
            f'({len(self.names)} targets)')

    # --- start-up -------------------------------------------------------------------------
    def _load_policy(self, path: str, mission) -> Policy:
        if path:
            return load_policy(path, expected=mission)
        from activeloc_ros.solver.precompute import precompute
        self.get_logger().info('no policy_file given: solving the mission now')
        return precompute(mission)

    # --- inputs ---------------------------------------------------------------------------
    def _reject(self, what: str, reason: str) -> None:
        self.rejected += 1
        self.get_logger().warning(f'{what} rejected: {reason}', throttle_duration_sec=5.0)
        self.status.publish(StatusName.PLANNER_INPUT, DiagnosticStatus.WARN, f'{what} rejected',
                            [('input', what), (StatusKey.REASON, reason),
                             ('rejected_total', self.rejected)])

    def _on_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id != FRAME_ID:
            self._reject('robot_pose', f'frame_id must be {FRAME_ID!r}, got '
                                       f'{msg.header.frame_id!r}')
            return
        try:
            position, yaw = pose_stamped_to_pose2d(msg)
        except ValueError as exc:
            self._reject('robot_pose', str(exc))
            return
        self.pose = (position, yaw, time.monotonic())

    def _on_estimate(self, i: int, msg: PoseWithCovarianceStamped) -> None:
        name = self.names[i]
        if msg.header.frame_id != FRAME_ID:
            self._reject(f'estimate of {name}', f'frame_id must be {FRAME_ID!r}, got '
                                                f'{msg.header.frame_id!r}')
            return
        try:
            x, cov = pose_cov_to_numpy(msg)
            cov = check_cov('estimate covariance', cov)
        except (ValueError, FilterInputError) as exc:
            self._reject(f'estimate of {name}', str(exc))
            return
        stamp = stamp_to_seconds(msg.header.stamp)
        if stamp < self.estimate_stamps[i]:
            self._reject(f'estimate of {name}', f'stamp {stamp:.9f} is older than the last '
                                                f'one ({self.estimate_stamps[i]:.9f})')
            return
        self.estimates[i] = (x, cov)
        self.estimate_stamps[i] = stamp
        self.estimate_arrivals[i] = time.monotonic()
        if self.state == PlannerState.OBSERVING and self.goal.target == i:
            self._finish_observation(True)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if self.state != PlannerState.OBSERVING:
            return
        for status in msg.status:
            if status.name not in OUTCOME_STATUS_NAMES:
                continue
            values = status_values(status)
            if values.get(StatusKey.TARGET) != self.names[self.goal.target]:
                continue
            result = values.get(StatusKey.RESULT)
            if status.name == StatusName.STEREO_SENSOR and result == SensorResult.ERROR and \
                    values.get(StatusKey.REASON) == SensorReason.NO_ROBOT_POSE:
                self.retry_at = time.monotonic() + RETRY_PERIOD_S  # not a miss: ask again
                continue
            # The sensor saw nothing, or the filter refused what it saw (e.g. the gate).
            if result in MISS_RESULTS:
                self._finish_observation(False)
                return

    # --- state machine --------------------------------------------------------------------
    def _tick(self) -> None:
        if self.state == PlannerState.COMPLETE:
            return
        now = time.monotonic()
        if self.state == PlannerState.WAITING:
            self._try_decide(now)
        elif self.state == PlannerState.DRIVING:
            position = self.pose[0] if self.pose else None
            tol = self.get_parameter('goal_tolerance_m').value
            if position is not None and self.pose[2] >= self.goal_sent_at and \
                    float(np.linalg.norm(position - self.goal.position)) <= tol:
                self._observe(now)
        elif self.state == PlannerState.OBSERVING:
            if now - self.observe_sent_at > self.get_parameter('observe_timeout_s').value:
                self.get_logger().warning(
                    f'no outcome for observation of {self.names[self.goal.target]}; '
                    'counting a miss')
                self._finish_observation(False)
            elif self.retry_at is not None and now >= self.retry_at:
                self.retry_at = None
                self.observe_pub.publish(String(data=self.names[self.goal.target]))

    def _blocked(self, reason: str) -> None:
        if reason != self._last_block:
            self._last_block = reason
            self._publish_state(reason)

    def _try_decide(self, now: float) -> None:
        if self.pose is None:
            self._blocked('waiting for robot_pose')
            return
        if now - self.pose[2] > self.get_parameter('stale_timeout_s').value:
            self._blocked(f'robot_pose is stale ({now - self.pose[2]:.1f} s old)')
            return
        missing = [n for n, e in zip(self.names, self.estimates) if e is None]
        if missing:
            self._blocked(f'waiting for estimates of {", ".join(missing)}')
            return
        self._last_block = ''
        tic = time.perf_counter()
        action = self.planner.next_action(self.pose[0], self.estimates)
        self.latencies.append(time.perf_counter() - tic)
        self.decisions += 1
        if action is None:
            self.state = PlannerState.COMPLETE
            self._publish_state(self.planner.done_reason)
            self._publish_markers()
            self.get_logger().info(f'mission complete: {self.planner.done_reason}')
            if not self.done.done():
                self.done.set_result(self.planner.done_reason)
            return
        self.goal = action
        self.goal_sent_at = time.monotonic()
        stamp = self.get_clock().now().to_msg()
        self.goal_pub.publish(pose2d_to_pose_stamped(action.position, action.heading, stamp,
                                                     FRAME_ID))
        self.state = PlannerState.DRIVING
        self._publish_path(stamp)
        self._publish_markers()
        self._publish_state(action.note)

    def _observe(self, now: float) -> None:
        self.path.append(self.pose[0].copy())
        self.observe_sent_at = now
        self.retry_at = None
        self.state = PlannerState.OBSERVING
        self.observe_pub.publish(String(data=self.names[self.goal.target]))

    def _finish_observation(self, measured: bool) -> None:
        self.planner.report(measured)
        self.outcomes.append(measured)
        self.state = PlannerState.WAITING
        self._try_decide(time.monotonic())

    # --- outputs --------------------------------------------------------------------------
    def _publish_state(self, reason: str = '') -> None:
        logs = self.planner.targets
        target = self.names[self.goal.target] if self.goal is not None else ''
        stale = self.state == PlannerState.WAITING and reason.startswith('robot_pose is stale')
        level = DiagnosticStatus.WARN if stale else DiagnosticStatus.OK
        self.status.publish(StatusName.PLANNER, level, self.state, [
            (StatusKey.STATE, self.state), (StatusKey.TARGET, target),
            ('step', getattr(self.planner, 'step', '')), ('decisions', self.decisions),
            ('measurements', sum(t.measurements for t in logs)),
            ('misses', sum(t.misses for t in logs)),
            ('failed', ','.join(n for n, t in zip(self.names, logs) if t.status == FAILED)),
            (StatusKey.REASON, reason)])

    def _publish_path(self, stamp) -> None:
        msg = Path()
        msg.header.frame_id = FRAME_ID
        msg.header.stamp = stamp
        target = self.estimates[self.goal.target][0] if self.goal is not None else None
        points = [self.goal.position] + self.planner.planned_path(self.estimates)[1:]
        for point in points:
            yaw = math.atan2(target[1] - point[1], target[0] - point[0])
            msg.poses.append(pose2d_to_pose_stamped(point, yaw, stamp, FRAME_ID))
        self.path_pub.publish(msg)

    def _publish_markers(self) -> None:
        stamp = self.get_clock().now().to_msg()
        self.markers_pub.publish(mission_markers(
            self.names, self.estimates, self.planner, self.goal, stamp, FRAME_ID))

    # --- results --------------------------------------------------------------------------
    @property
    def distance_m(self) -> float:
        """Return the length of the path through every observation position."""
        start = np.asarray(self.mission.robot.start, dtype=float)
        points = [start] + self.path
        return float(sum(np.linalg.norm(b - a) for a, b in zip(points[:-1], points[1:])))


def main(args=None):
    """Run the planner node until the mission completes or shutdown."""
    run_node(PlannerNode, NodeName.PLANNER.value, args)


if __name__ == '__main__':
    main()
