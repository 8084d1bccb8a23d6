"""
What the planner node hears: robot pose, estimates, belief clouds, observation outcomes.

Every decision gets the targets' estimates (``targets/<name>/estimate``) and beliefs
(``targets/<name>/belief``: the sample cloud while a target is searched, None once the kf
handed it over to its filter). The planner decides with exactly the state the direct loop
has: before its first decision it waits for every target's estimate and cloud, and after
each observation for the kf's update of that target (:mod:`.planner_mission`).

Inputs are untrusted: an estimate or belief cloud in the wrong frame, with non-finite
numbers, a non-positive-definite covariance, a malformed cloud (fields, sizes, negative or
all-zero weights), or stamped before the last one of its target is rejected and counted on
``diagnostics`` (status ``planner/input``), the last valid one kept (the robot pose is
checked by :class:`~activeloc_ros.nodes.pose_input.RobotPoseInput` the same way). No goal
is published while the robot pose is older than ``stale_timeout_s`` (node clock).
Everything here is re-learnt from latched topics after a restart: it is not mission state.
"""

import math
from typing import Callable, Optional

from activeloc_ros.estimation.kalman import check_cov, FilterInputError
from activeloc_ros.nodes.conversions import (
    cloud_to_numpy, pose_cov_to_numpy, stamp_to_nanoseconds, status_values,
    text_to_nanoseconds,
)
from activeloc_ros.nodes.interface import (
    BELIEF_QOS, belief_topic, BeliefPhase, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, ESTIMATE_QOS,
    estimate_topic, FRAME_ID, KF_STATUS_QOS, KF_STATUS_TOPIC, KfResult, SensorReason,
    SensorResult, StatusKey, StatusName,
)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from sensor_msgs.msg import PointCloud2

# The kf's results of an event, and whether each is a measurement.
KF_OUTCOMES = {KfResult.FUSED: True, KfResult.NEGATIVE: False, KfResult.REJECTED: False}


class PlannerInputs:
    """
    Subscribe and check the planner's per-target inputs; keep the latest valid ones.

    :param node: the node.
    :param names: target names (M,).
    :param reject: reject(what, reason): count and report a refused input.
    :param now: the node clock's time in seconds.
    :param on_update: called after each new estimate or cloud.
    :param on_diagnostics: called with each DiagnosticArray.
    """

    def __init__(self, node, names, reject: Callable[[str, str], None],
                 now: Callable[[], float], on_update: Callable[[], None],
                 on_diagnostics: Callable[[DiagnosticArray], None]):
        self.node, self.names, self._reject, self._now = node, list(names), reject, now
        self._on_update = on_update
        n = len(self.names)
        self.pose = None  # the latest RobotPose
        self.pose_at = -math.inf  # node-clock seconds it was received
        self.estimates = [None] * n  # (x (2,), P (2, 2)) per target
        self.estimate_stamps = [-1] * n  # ns
        self.estimate_arrivals = [-math.inf] * n  # node-clock seconds
        self.clouds = [None] * n  # (samples (N, 2), weights (N,)) or None, per target
        self.cloud_stamps = [-1] * n  # ns; -1: no cloud received yet
        self.searched_at_request = False  # the observed target's cloud was not empty
        self.outcome = None  # (measured, event stamp ns or None, cloud due) of the kf
        self.sensor_hit = False  # the sensor reported a hit for the current observation
        self.sensor_heard = False  # the sensor answered the current observation at all
        # The estimate stamp of the observed target at the request: a kf event of the
        # observation is newer (a restored or repeated status of an older one is not).
        self.request_stamp = -1
        self.subscriptions = []
        for i, name in enumerate(self.names):
            self.subscriptions.append(node.create_subscription(
                PoseWithCovarianceStamped, estimate_topic(name),
                lambda msg, i=i: self._on_estimate(i, msg), ESTIMATE_QOS))
            self.subscriptions.append(node.create_subscription(
                PointCloud2, belief_topic(name), lambda msg, i=i: self._on_belief(i, msg),
                BELIEF_QOS))
        self.subscriptions.append(node.create_subscription(
            DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics, DIAGNOSTICS_QOS))
        # The kf's latched last events: an outcome published while this node was down.
        self.subscriptions.append(node.create_subscription(
            DiagnosticArray, KF_STATUS_TOPIC, on_diagnostics, KF_STATUS_QOS))

    def destroy(self) -> None:
        """Destroy the subscriptions."""
        for sub in self.subscriptions:
            self.node.destroy_subscription(sub)
        self.subscriptions = []

    # --- robot pose ----------------------------------------------------------------------
    def take_pose(self, pose, now: float) -> None:
        """Keep a valid RobotPose received at `now`."""
        self.pose, self.pose_at = pose, now

    def stale(self, now: float, timeout: float) -> str:
        """Return why the robot pose cannot be used ('' if it can)."""
        if self.pose is None:
            return 'waiting for robot_pose'
        if now - self.pose_at > timeout:
            return f'robot_pose is stale ({now - self.pose_at:.1f} s old)'
        return ''

    def not_ready(self, now: float, timeout: float) -> str:
        """Return what a decision still waits for ('' if nothing)."""
        reason = self.stale(now, timeout)
        if reason:
            return reason
        missing = [n for n, e in zip(self.names, self.estimates) if e is None]
        if missing:
            return f'waiting for estimates of {", ".join(missing)}'
        missing = [n for n, s in zip(self.names, self.cloud_stamps) if s < 0]
        if missing:
            return f'waiting for beliefs of {", ".join(missing)}'
        return ''

    # --- estimates and clouds ------------------------------------------------------------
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
        self.estimate_arrivals[i] = self._now()
        self._on_update()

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
        self._on_update()

    # --- observation outcomes ------------------------------------------------------------
    def start_observation(self, i: int) -> None:
        """Forget the last observation's outcome; note whether target i is searched."""
        self.outcome, self.sensor_hit, self.sensor_heard = None, False, False
        self.searched_at_request = self.clouds[i] is not None
        self.request_stamp = self.estimate_stamps[i]

    def observation_result(self, msg: DiagnosticArray, target: str) -> str:
        """
        Read the statuses of `msg` about an observation of `target`.

        :return: 'outcome' (the kf's; :attr:`outcome` is set), 'error' (the sensor refused:
            a miss), 'retry' (the sensor has no robot pose yet) or '' (nothing decisive).
        """
        for status in msg.status:
            if status.name not in (StatusName.STEREO_SENSOR, StatusName.KF):
                continue
            values = status_values(status)
            if values.get(StatusKey.TARGET) != target:
                continue
            result = values.get(StatusKey.RESULT)
            if status.name == StatusName.STEREO_SENSOR:
                self.sensor_heard = True
                if result != SensorResult.ERROR:  # the kf's status says what it did with it
                    self.sensor_hit = self.sensor_hit or result == SensorResult.HIT
                    continue
                if values.get(StatusKey.REASON) == SensorReason.NO_ROBOT_POSE:
                    return 'retry'
                return 'error'
            if result not in KF_OUTCOMES:
                continue
            try:
                stamp = text_to_nanoseconds(values.get(StatusKey.STAMP))
            except ValueError as exc:
                stamp = None
                self.node.get_logger().warning(
                    f'kf status without a usable stamp ({exc}): deciding without waiting '
                    f'for its estimate')
            if stamp is not None and stamp <= self.request_stamp:
                continue  # an event from before the request (kf/status, a restart)
            if result == KfResult.REJECTED:
                stamp = None  # a rejection changes nothing: decide at once
            # The kf publishes the cloud of an event if the belief was, or is, a sample set.
            cloud = self.searched_at_request or \
                values.get(StatusKey.PHASE) == BeliefPhase.SEARCH
            self.outcome = (KF_OUTCOMES[result], stamp, cloud)
            return 'outcome'
        return ''

    def outcome_complete(self, i: int) -> Optional[bool]:
        """Return whether the outcome is a measurement, once it and its data are in (else None)."""
        if self.outcome is None:
            return None
        measured, stamp, cloud = self.outcome
        if stamp is not None:
            if self.estimate_stamps[i] < stamp:
                return None  # the estimate of this event is still on its way
            if cloud and self.cloud_stamps[i] < stamp:
                return None  # so is its cloud
        return measured

    def timeout_outcome(self, i: int, sent_at: float) -> bool:
        """Return what an observation of target i sent at `sent_at` counts as, timed out."""
        if self.outcome is not None:
            return self.outcome[0]
        # Without the kf's status: a hit whose estimate came (a rejection publishes none)
        # is a measurement; anything else a miss.
        return self.sensor_hit and self.estimate_arrivals[i] > sent_at
