"""
A planner node under test and a probe that plays robot_sim and kf for it (not a test module).

The probe publishes robot poses (a 50 Hz timer repeats ``pose``), estimates, belief clouds
and the kf's statuses, and records goals, planner statuses and observe_target requests.
"""

from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    make_diagnostic_array, make_status, numpy_to_cloud, pose2d_to_pose_stamped,
    seconds_to_stamp, stamp_to_text,
)
from activeloc_ros.nodes.planner_node import PlannerNode
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
import mission_harness as h
import numpy as np
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import String


class PlannerBench:
    """A planner node fed by a probe that plays robot_sim (poses) and kf (estimates, clouds)."""

    def __init__(self, ctx, mission_path, policy, planner_params=(), pose_type='PoseStamped'):
        self.planner = PlannerNode(policy=policy, context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path),
            Parameter('robot_pose_type', value=pose_type), *planner_params])
        self.probe = h.make_probe(ctx, pose_type=pose_type)
        self.pose_pub = self.probe.create_publisher(interface.ROBOT_POSE_TYPES[pose_type],
                                                    interface.ROBOT_POSE_TOPIC,
                                                    interface.ROBOT_POSE_QOS)
        self.estimate_pubs = {n: self.probe.create_publisher(
            PoseWithCovarianceStamped, interface.estimate_topic(n), interface.ESTIMATE_QOS)
            for n in h.NAMES}
        self.cloud_pubs = {n: self.probe.create_publisher(
            PointCloud2, interface.belief_topic(n), interface.BELIEF_QOS) for n in h.NAMES}
        self.status_pub = self.probe.create_publisher(
            DiagnosticArray, interface.DIAGNOSTICS_TOPIC, interface.DIAGNOSTICS_QOS)
        self.observed = []
        self.probe.create_subscription(String, interface.OBSERVE_TARGET_TOPIC,
                                       lambda msg: self.observed.append(msg.data),
                                       interface.OBSERVE_TARGET_QOS)
        self.pose = None  # the message the 50 Hz pose timer publishes (None: nothing)
        self.probe.create_timer(0.02, self._publish_pose)

    def _publish_pose(self):
        if self.pose is not None:
            self.pose_pub.publish(self.pose)

    def send_estimate(self, name, x, P, sec=1):
        msg = h.measurement(x=x, cov=np.asarray(P, dtype=float).ravel(),
                            stamp=seconds_to_stamp(sec))
        self.estimate_pubs[name].publish(msg)

    def send_cloud(self, name, cloud=None, sec=1):
        """Publish a belief cloud (None: the empty cloud) or a PointCloud2 as it is."""
        msg = cloud if isinstance(cloud, PointCloud2) else numpy_to_cloud(
            cloud, seconds_to_stamp(sec))
        self.cloud_pubs[name].publish(msg)

    def send_priors(self, sec=1, skip=(), clouds=True):
        for t in h.SMALL_MISSION['targets']:
            if t['name'] not in skip:
                self.send_estimate(t['name'], t['prior_mean'], t['prior_cov'], sec)
                if clouds:
                    self.send_cloud(t['name'], None, sec)

    def send_kf_status(self, name, result, stamp, phase='filter'):
        """Publish the kf's status of an event of target `name` stamped `stamp`."""
        self.send_status('kf', name, result, stamp_to_text(stamp), phase=phase)

    def send_status(self, status_name, target, result, stamp_text='', reason='', phase=''):
        """Publish a status with keys target, result, reason, stamp and phase."""
        self.status_pub.publish(make_diagnostic_array([make_status(
            status_name, DiagnosticStatus.OK, result, [
                ('target', target), ('result', result), ('reason', reason),
                ('stamp', stamp_text), ('phase', phase)])]))

    def inputs(self):
        return [v for _, v in self.probe.named('planner/input')]

    def reasons(self):
        return [v['reason'] for v in self.probe.planner_states()]


def good_pose():
    """Return the robot's start pose of the small mission (frame map, no stamp)."""
    return pose2d_to_pose_stamped(h.SMALL_MISSION['robot']['start'], 0.0, None, 'map')
