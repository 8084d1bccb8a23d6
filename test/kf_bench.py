"""
A kf node under test and a probe that feeds it (not a test module).

The probe publishes robot poses, measurements and misses per target and records the kf's
estimates, belief clouds and ``kf`` statuses. Every measurement needs the rig pose of its
picture (the robot_pose with its stamp): :meth:`KfBench.send` publishes that pose first and
waits until the kf holds it, so the measurement is matched whatever order DDS delivers the
two topics in.
"""

import math

from activeloc_ros.estimation.kalman import chi2_gate
from activeloc_ros.estimation.target_belief import belief_seed, TargetBelief
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    cloud_to_numpy, pose2d_to_pose_stamped, pose_stamped_to_pose2d, stamp_is_zero,
)
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import mission_harness as h
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2
import yaml

# Rig poses (centre, heading) that face each target of the small mission from 10 m.
RIG = {'a': ((-10.0, 0.0), 0.0), 'b': ((20.0, 0.0), 0.0)}
TIGHT_A = [[1.5, 0.0], [0.0, 1.5]]  # trace 3 < 4: handed over to the filter from the start


def tight_mission(folder, name='tight.yaml'):
    """Write the small mission with tight priors (filters from the start); return its path."""
    data = h.mission_dict()
    data['targets'][0]['prior_cov'] = TIGHT_A
    data['targets'][1]['prior_cov'] = [[1.5, 0.2], [0.2, 1.2]]
    path = folder / name
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return str(path)


def reference_beliefs(mission_path, noise='gaussian', model='world', seed=0, dropout=0.0,
                      gate_probability=0.999):
    """Return {name: TargetBelief} as the kf node builds them (for exact comparisons)."""
    mission = load_mission(mission_path)
    return {t.name: TargetBelief(t.prior_mean, t.prior_cov, mission.sensor, noise, model,
                                 chi2_gate(gate_probability), seed=belief_seed(seed, i),
                                 dropout=dropout)
            for i, t in enumerate(mission.targets)}


def rig_pose(target, stamp, centre=None, heading=None):
    """Return the PoseStamped of `target`'s rig (or the one given) at `stamp`."""
    default_centre, default_heading = RIG[target]
    return pose2d_to_pose_stamped(default_centre if centre is None else centre,
                                  default_heading if heading is None else heading, stamp, 'map')


def decoded(pose_msg):
    """Return (centre, heading) as the kf reads them from a pose message."""
    return pose_stamped_to_pose2d(pose_msg)


class KfBench:
    """A kf node, a probe recording its outputs, and publishers of its inputs per target."""

    def __init__(self, ctx, mission_path, kf_params=(), kf_class=KalmanFilterNode):
        self.kf = kf_class(context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path), *kf_params])
        self.probe = h.make_probe(ctx, latched_goal=False)
        self.clouds = {name: [] for name in h.NAMES}
        for name in h.NAMES:
            self.probe.create_subscription(PointCloud2, interface.belief_topic(name),
                                           self.clouds[name].append, interface.BELIEF_QOS)
        self.pubs = {name: self.probe.create_publisher(
            PoseWithCovarianceStamped, interface.measurement_topic(name),
            interface.MEASUREMENT_QOS) for name in h.NAMES}
        self.miss_pubs = {name: self.probe.create_publisher(
            PoseStamped, interface.miss_topic(name), interface.MISS_QOS) for name in h.NAMES}
        self.pose_pub = self.probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                                    interface.ROBOT_POSE_QOS)
        self._offset = -50.0

    def statuses(self, target='a'):
        return [v for _, v in self.probe.named('kf') if v['target'] == target]

    def stamp(self):
        """Return a fresh stamp, later than every one before (the node clock, in the past)."""
        self._offset += 0.01
        return h.now_stamp(self.kf, self._offset)

    def publish_pose(self, executor, pose_msg):
        """Publish a robot pose and wait until the kf holds it."""
        self.pose_pub.publish(pose_msg)
        assert h.wait_until(executor, self.probe,
                            lambda: self.kf.has_pose(pose_msg.header.stamp)), 'pose not held'

    def _wait_status(self, executor, target, count):
        assert h.wait_until(executor, self.probe,
                            lambda: len(self.statuses(target)) > count), 'no kf status'
        return self.statuses(target)[-1]

    def send(self, executor, msg, target='a', pose=True, centre=None, heading=None):
        """
        Publish one measurement after the rig pose with its stamp; return its kf status.

        A zero stamp is replaced by a fresh one, unless `pose` is False (then no pose is
        published and the message is sent as it is).
        """
        if pose:
            if stamp_is_zero(msg.header.stamp):
                msg.header.stamp = self.stamp()
            self.publish_pose(executor, rig_pose(target, msg.header.stamp, centre, heading))
        count = len(self.statuses(target))
        self.pubs[target].publish(msg)
        return self._wait_status(executor, target, count)

    def send_miss(self, executor, msg, target='a'):
        """Publish one miss message (a PoseStamped); return the kf status it produced."""
        count = len(self.statuses(target))
        self.miss_pubs[target].publish(msg)
        return self._wait_status(executor, target, count)

    def ready(self, executor):
        publishers = [*self.pubs.values(), *self.miss_pubs.values(), self.pose_pub]
        assert h.wait_until(executor, self.probe, lambda: all(
            self.probe.estimates[n] and self.clouds[n] for n in h.NAMES) and all(
            p.get_subscription_count() >= 1 for p in publishers))

    def cloud(self, target='a', index=-1):
        return cloud_to_numpy(self.clouds[target][index])


def same_cloud(got, want):
    """Return True if two clouds (or None) are equal bit for bit."""
    if got is None or want is None:
        return got is None and want is None
    return got[0].tobytes() == want[0].tobytes() and got[1].tobytes() == want[1].tobytes()


NAN, INF = math.nan, math.inf
