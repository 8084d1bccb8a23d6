"""
Mission planner: node ``planner``.

Runs the cycle decide -> ``goal_pose`` -> wait until ``robot_pose`` reaches it ->
``observe_target`` -> wait for the observation's outcome -> decide again, with the
decision logic of :mod:`activeloc_ros.planners.dp` (the node only converts messages).
When the robot has reached the goal: :mod:`activeloc_ros.nodes.arrival` (a pose received
after the goal, within ``goal_tolerance_m``, and at the goal exactly, or standing still, or
there for 1 s), so a picture and the next decision start where the direct loop's do.

Every decision gets the targets' estimates (``targets/<name>/estimate``) and beliefs
(``targets/<name>/belief``: the sample cloud while a target is searched, None once the kf
handed it over to its filter); the planner's search phase (a
:class:`~activeloc_ros.planners.search.SearchPlanner` of the mission, ``noise_mode`` and
``dropout``) takes the next view of a searched target from its cloud. The node decides with
exactly the state the direct loop has: before its first decision it waits for every
target's estimate and cloud, and after each observation for the kf's update of that target.

Outcome of an observation of target i: the kf's status for target i (status ``kf`` on
``diagnostics``): ``fused`` is a measurement, ``negative`` (a miss fused: the sensor saw
nothing) or ``rejected`` a miss. After ``fused`` or ``negative`` the node waits until the
estimate stamped with the status's ``stamp`` has arrived and, if the cloud of target i was
not empty at the request or the status's ``phase`` is ``search`` (the kf re-opened the
search), the cloud with that stamp too (the three topics are separate, so they may arrive in
any order); then it decides. A rejection changes nothing the kf
publishes: the node decides at once. The stereo sensor's ``error`` (status
``stereo_sensor``) is a miss too (no picture was taken), and so is ``observe_timeout_s``
without an outcome (with a known outcome whose estimate or cloud is late, that outcome;
without the kf's status, a sensor hit followed by a new estimate is a measurement).
The sensor's error ``no robot pose`` (it started, or restarted, after the robot and has no
pose yet) says nothing about visibility: the request is repeated every 0.1 s instead,
within the same ``observe_timeout_s``.

Inputs are untrusted: a robot pose, estimate or belief cloud in the wrong frame, with
non-finite numbers, a non-positive-definite covariance, a malformed cloud (fields, sizes,
negative or all-zero weights), or an estimate or cloud stamped before the last one of its
target is rejected and counted on ``diagnostics`` (status ``planner/input``), the last
valid one kept; no goal is published while the robot pose is older than
``stale_timeout_s``.

Mission state is published on ``diagnostics`` as status ``planner`` with keys ``state``
(waiting | driving | observing | complete), ``target``, ``step``, ``decisions``,
``measurements``, ``misses``, ``failed``, ``reason``. When the policy stops, the node
publishes ``state`` = ``complete`` and stops commanding.

Topic names, QoS, status names and the values above are those of
:mod:`activeloc_ros.nodes.interface`, never spelled again here.
"""

import math
import time
from typing import Optional

from activeloc_ros.estimation.detection import MODES as NOISE_MODES
from activeloc_ros.estimation.kalman import check_cov, FilterInputError
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes.arrival import ArrivalCheck
from activeloc_ros.nodes.conversions import (
    cloud_to_numpy, pose2d_to_pose_stamped, pose_cov_to_numpy, pose_stamped_to_pose2d,
    stamp_to_nanoseconds, status_values, text_to_nanoseconds,
)
from activeloc_ros.nodes.diagnostics import StatusPublisher
from activeloc_ros.nodes.interface import (
    BELIEF_QOS, belief_topic, BeliefPhase, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, ESTIMATE_QOS,
    estimate_topic, FRAME_ID, GOAL_POSE_QOS, GOAL_POSE_TOPIC, KfResult, NodeName,
    OBSERVE_TARGET_QOS, OBSERVE_TARGET_TOPIC, PLANNER_MARKERS_QOS, PLANNER_MARKERS_TOPIC,
    PLANNER_PATH_QOS, PLANNER_PATH_TOPIC, PlannerState, ROBOT_POSE_QOS, ROBOT_POSE_TOPIC,
    SensorReason, SensorResult, StatusKey, StatusName,
)
from activeloc_ros.nodes.markers import mission_markers
from activeloc_ros.nodes.params import NodeParameters
from activeloc_ros.nodes.runner import run_node
from activeloc_ros.planners.base import FAILED
from activeloc_ros.planners.registry import make_planner, PLANNERS
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.policy_file import load_policy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.node import Node
from rclpy.task import Future
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

RETRY_PERIOD_S = 0.1
# The kf's results of an event, and whether each is a measurement.
KF_OUTCOMES = {KfResult.FUSED: True, KfResult.NEGATIVE: False, KfResult.REJECTED: False}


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
            noise = p('noise_mode', 'gaussian', "The sensor's noise mode (its detection model) "
                      'for the search views.', choices=NOISE_MODES, read_only=True)
            dropout = p('dropout', 0.0, "The sensor's dropout, for the search views.",
                        bounds=(0.0, 1.0), read_only=True)
            mission = load_mission(mission_arg)
            if policy is None and kind == 'dp' or policy_file:
                policy = self._load_policy(policy_file, mission)
            self.planner = make_planner(kind, mission, policy, seed=seed)
            if self.planner.search is None:
                self.planner.search = SearchPlanner(mission, noise, dropout)
        except BaseException:
            # Refused at start: leave nothing in the graph (this half-built node's
            # parameter services and /rosout, /parameter_events publishers).
            self.destroy_node()
            raise
        self.mission = mission
        self.names = [t.name for t in mission.targets]

        self.state = PlannerState.WAITING
        self.pose = None  # (position (2,), yaw, wall time received)
        n = len(self.names)
        self.estimates = [None] * n  # (x, P) per target
        self.estimate_stamps = [-1] * n  # ns
        self.estimate_arrivals = [-math.inf] * n
        self.clouds = [None] * n  # (samples (N, 2), weights (N,)) or None, per target
        self.cloud_stamps = [-1] * n  # ns; -1: no cloud received yet
        self.searched_at_request = False  # the observed target's cloud was not empty
        self.outcome = None  # (measured, event stamp ns or None, cloud due) of the kf
        self.sensor_hit = False  # the sensor reported a hit for the current observation
        self.goal = None  # Action
        self.arrival = ArrivalCheck()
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
            self.create_subscription(PointCloud2, belief_topic(name),
                                     lambda msg, i=i: self._on_belief(i, msg), BELIEF_QOS)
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
        self.arrival.pose(position, yaw)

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
        stamp = self._stamp_not_older(f'estimate of {name}', msg, self.estimate_stamps[i])
        if stamp is None:
            return
        self.estimates[i] = (x, cov)
        self.estimate_stamps[i] = stamp
        self.estimate_arrivals[i] = time.monotonic()
        self._check_outcome()

    def _stamp_not_older(self, what: str, msg, last: int) -> Optional[int]:
        """Return msg's stamp (ns), or None (rejected, counted) if it is older than `last`."""
        stamp = stamp_to_nanoseconds(msg.header.stamp)
        if stamp < last:
            self._reject(what, f'stamp {stamp * 1e-9:.9f} is older than the last one '
                               f'({last * 1e-9:.9f})')
            return None
        return stamp

    def _on_belief(self, i: int, msg: PointCloud2) -> None:
        name = self.names[i]
        try:
            cloud = cloud_to_numpy(msg, FRAME_ID)
        except ValueError as exc:
            self._reject(f'belief of {name}', str(exc))
            return
        stamp = self._stamp_not_older(f'belief of {name}', msg, self.cloud_stamps[i])
        if stamp is None:
            return
        self.clouds[i] = cloud
        self.cloud_stamps[i] = stamp
        self._check_outcome()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        if self.state != PlannerState.OBSERVING or self.outcome is not None:
            return
        for status in msg.status:
            if status.name not in (StatusName.STEREO_SENSOR, StatusName.KF):
                continue
            values = status_values(status)
            if values.get(StatusKey.TARGET) != self.names[self.goal.target]:
                continue
            result = values.get(StatusKey.RESULT)
            if status.name == StatusName.STEREO_SENSOR:
                if result != SensorResult.ERROR:  # the kf's status says what it did with it
                    self.sensor_hit = self.sensor_hit or result == SensorResult.HIT
                    continue
                if values.get(StatusKey.REASON) == SensorReason.NO_ROBOT_POSE:
                    self.retry_at = time.monotonic() + RETRY_PERIOD_S  # not a miss: ask again
                    continue
                self._finish_observation(False)  # refused: no picture, nothing for the kf
                return
            if result not in KF_OUTCOMES:
                continue
            stamp = None  # a rejection changes nothing: decide at once
            if result != KfResult.REJECTED:
                try:
                    stamp = text_to_nanoseconds(values.get(StatusKey.STAMP))
                except ValueError as exc:
                    self.get_logger().warning(f'kf status without a usable stamp ({exc}): '
                                              'deciding without waiting for its estimate')
            # The kf publishes the cloud of an event if the belief was, or is, a sample set.
            cloud = self.searched_at_request or \
                values.get(StatusKey.PHASE) == BeliefPhase.SEARCH
            self.outcome = (KF_OUTCOMES[result], stamp, cloud)
            self._check_outcome()
            return

    def _check_outcome(self) -> None:
        """Finish the observation once the kf's outcome and what it published are in."""
        if self.state != PlannerState.OBSERVING or self.outcome is None:
            return
        measured, stamp, cloud = self.outcome
        if stamp is not None:
            i = self.goal.target
            if self.estimate_stamps[i] < stamp:
                return  # the estimate of this event is still on its way
            if cloud and self.cloud_stamps[i] < stamp:
                return  # so is its cloud
        self._finish_observation(measured)

    # --- state machine --------------------------------------------------------------------
    def _tick(self) -> None:
        if self.state == PlannerState.COMPLETE:
            return
        now = time.monotonic()
        if self.state == PlannerState.WAITING:
            self._try_decide(now)
        elif self.state == PlannerState.DRIVING:
            if self.arrival.arrived(self.get_parameter('goal_tolerance_m').value, now):
                self._observe(now)
        elif self.state == PlannerState.OBSERVING:
            if now - self.observe_sent_at > self.get_parameter('observe_timeout_s').value:
                i = self.goal.target
                # Without the kf's status: a hit whose estimate came (a rejection publishes
                # none) is a measurement; anything else a miss.
                measured = self.outcome[0] if self.outcome is not None else \
                    self.sensor_hit and self.estimate_arrivals[i] > self.observe_sent_at
                self.get_logger().warning(
                    f'observation of {self.names[i]}: no complete outcome in time (kf status '
                    f'{"in" if self.outcome else "missing"}); counting a '
                    f'{"measurement" if measured else "miss"}')
                self._finish_observation(measured)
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
        missing = [n for n, s in zip(self.names, self.cloud_stamps) if s < 0]
        if missing:
            self._blocked(f'waiting for beliefs of {", ".join(missing)}')
            return
        self._last_block = ''
        tic = time.perf_counter()
        action = self.planner.next_action(self.pose[0], self.estimates, self.clouds)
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
        self.arrival.start(action.position, action.heading, self.pose[:2])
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
        self.outcome, self.sensor_hit = None, False
        self.searched_at_request = self.clouds[self.goal.target] is not None
        self.state = PlannerState.OBSERVING
        self.observe_pub.publish(String(data=self.names[self.goal.target]))

    def _finish_observation(self, measured: bool) -> None:
        self.outcome = None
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
