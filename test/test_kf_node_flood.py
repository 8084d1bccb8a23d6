"""
The kf node (``nodes/kf_node.py``) under a flood of 10,000 measurements of one target.

Paced in bursts of the QoS depth, every measurement is fused in bounded memory and flat
time; unpaced, only what the KEEP_LAST history overwrites is lost, the rest is fused in
order and the state is the batch fusion of exactly those. The prior is tight, so the
target's belief is the world KF from the start, and one robot_pose, with the largest
``pose_tolerance_s`` (1 s), is the rig pose of every measurement (all stamped within
0.1 s). A subclass of the node records the wall time and stamp of each measurement it
handles; each test has a fresh rclpy Context and waits on futures with deadlines; DDS stays
on this host (``conftest.py``).
"""

import threading
import time

from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import seconds_to_stamp
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from kf_bench import rig_pose, TIGHT_A, tight_mission
import mission_harness as h
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter

pytestmark = pytest.mark.ros


def _rss_mb():
    with open('/proc/self/status', encoding='ascii') as fh:
        for line in fh:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    raise AssertionError('no VmRSS in /proc/self/status')


class TimedKf(KalmanFilterNode):
    """The kf node with the wall time and stamp (ns) of every measurement handled."""

    def __init__(self, **kwargs):
        self.seconds = []
        self.stamps = []
        super().__init__(**kwargs)

    def _on_measurement(self, name, msg):
        tic = time.perf_counter()
        super()._on_measurement(name, msg)
        self.seconds.append(time.perf_counter() - tic)
        self.stamps.append(msg.header.stamp.sec * 10 ** 9 + msg.header.stamp.nanosec)


N_FLOOD = 10_000
PRIOR = (np.zeros(2), np.array(TIGHT_A))  # target a's prior: tight, a filter from the start


def _flood_messages(node):
    """Return the measurements (stamps t0 + k 10 us) and the robot_pose they all match."""
    rng = np.random.default_rng(0)
    t0 = node.get_clock().now().nanoseconds * 1e-9 - 1.0
    pose = rig_pose('a', seconds_to_stamp(t0 + 0.05))
    return [h.measurement(x=rng.normal(0.0, 0.1, 2), stamp=seconds_to_stamp(t0 + k * 1e-5))
            for k in range(N_FLOOD)], pose


def _flood_kf(ctx, tmp_path):
    return TimedKf(context=ctx, parameter_overrides=[
        Parameter('mission', value=tight_mission(tmp_path)),
        Parameter('pose_tolerance_s', value=1.0)])


def _send_pose(executor, node, kf, pose):
    pub = node.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                interface.ROBOT_POSE_QOS)
    assert h.wait_until(executor, node, lambda: pub.get_subscription_count() >= 1)
    pub.publish(pose)
    assert h.wait_until(executor, node, lambda: kf.has_pose(pose.header.stamp))


def test_flood_within_the_qos_depth_is_fused_whole_in_bounded_memory_and_time(tmp_path):
    """10,000 measurements in bursts of the QoS depth (10): every one is fused."""
    with h.fresh_context() as ctx:
        kf = _flood_kf(ctx, tmp_path)
        sender = Node('flood_sender', context=ctx)
        pub = sender.create_publisher(PoseWithCovarianceStamped, interface.measurement_topic('a'),
                                      interface.MEASUREMENT_QOS)
        msgs, pose = _flood_messages(kf)
        with h.spinning(ctx, kf, sender) as executor:
            assert h.wait_until(executor, sender, lambda: pub.get_subscription_count() >= 1)
            _send_pose(executor, sender, kf, pose)
            rss_before = _rss_mb()
            depth = interface.MEASUREMENT_QOS.depth
            deadline = time.monotonic() + 60.0
            for k in range(0, N_FLOOD, depth):
                for msg in msgs[k:k + depth]:
                    pub.publish(msg)
                while len(kf.seconds) < k + depth:
                    assert time.monotonic() < deadline, f'{len(kf.seconds)} handled in 60 s'
                    executor.spin_once(timeout_sec=1.0)
            growth = _rss_mb() - rss_before
        assert len(kf.seconds) == N_FLOOD
        assert kf.fused_counts['a'] == N_FLOOD  # nothing rejected, nothing lost
        assert growth < 50.0, f'RSS grew by {growth:.1f} MB'
        first = float(np.median(kf.seconds[:1000]))
        last = float(np.median(kf.seconds[-1000:]))
        assert last <= 2.0 * first + 1e-4, (first, last)
        # 10,000 exact updates of N(0, 0.1^2) against Q = I: P = (P0^-1 + N I)^-1.
        np.testing.assert_allclose(kf.filters['a'].P, np.eye(2) / (1.0 / 1.5 + N_FLOOD),
                                   rtol=1e-9)


# Finding, documented but not fixed: Fast DDS reports no ``message_lost`` event when a
# KEEP_LAST history overwrites unread measurements, so in the unpaced flood the number
# dropped by the QoS depth is inferred (sent - handled), not observed.
def test_unpaced_flood_loses_only_to_the_qos_depth(tmp_path):
    """
    10,000 measurements as fast as one thread can publish them.

    Reliable KEEP_LAST(depth) on both ends: a sample is only ever dropped by being
    replaced by a newer one in a full history, so the last `depth` sent are always handled
    (nothing newer can replace them, and reliability repairs their delivery), and whatever
    is handled is handled in order, each once. How many older ones survive depends on the
    race between the publishing thread and the executor (it varies from run to run), so
    it is not asserted; what the filter did with them is: its state is the batch fusion of
    exactly the measurements it handled.
    """
    depth = interface.MEASUREMENT_QOS.depth
    with h.fresh_context() as ctx:
        kf = _flood_kf(ctx, tmp_path)
        bench_probe = h.make_probe(ctx, latched_goal=False)
        pub = bench_probe.create_publisher(PoseWithCovarianceStamped,
                                           interface.measurement_topic('a'),
                                           interface.MEASUREMENT_QOS)
        msgs, pose = _flood_messages(kf)
        with h.spinning(ctx, kf, bench_probe) as executor:
            assert h.wait_until(executor, bench_probe,
                                lambda: pub.get_subscription_count() >= 1)
            _send_pose(executor, bench_probe, kf, pose)
            rss_before = _rss_mb()
            sent = []

            def flood():
                for msg in msgs:
                    pub.publish(msg)
                    sent.append(msg)

            thread = threading.Thread(target=flood)
            thread.start()
            try:
                assert h.wait_until(executor, bench_probe, lambda: not thread.is_alive(),
                                    timeout=60.0)
            finally:
                thread.join(timeout=60.0)
            last_stamp = msgs[-1].header.stamp
            # The newest sample is never dropped by KEEP_LAST: wait for it to be fused.
            assert h.wait_until(executor, bench_probe, lambda: bench_probe.estimates['a'] and
                                bench_probe.estimates['a'][-1].header.stamp == last_stamp)
            growth = _rss_mb() - rss_before
            assert len(sent) == N_FLOOD
            index = {m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec: k
                     for k, m in enumerate(msgs)}
            assert len(index) == N_FLOOD
            handled = [index[stamp] for stamp in kf.stamps]
            # In order, each once, and the last `depth` sent all among them.
            assert all(b > a for a, b in zip(handled, handled[1:])), 'out of order'
            assert set(range(N_FLOOD - depth, N_FLOOD)) <= set(handled), handled[-depth:]
            assert depth <= len(handled) <= N_FLOOD
            # Every measurement handled was fused (in order: no stale-stamp rejections);
            # the rest (sent - handled) were replaced in the depth-10 KEEP_LAST history.
            assert kf.fused_counts['a'] == len(handled)
            # The state is the information-form batch fusion of exactly those: with prior
            # N(0, 1.5 I) and every Q = I, P = (P0^-1 + n I)^-1 and x = P (P0^-1 x0 + sum y).
            P0_inv = np.linalg.inv(PRIOR[1])
            ys = np.array([[msgs[k].pose.pose.position.x, msgs[k].pose.pose.position.y]
                           for k in handled])
            P = np.linalg.inv(P0_inv + len(handled) * np.eye(2))
            x = P @ (P0_inv @ PRIOR[0] + ys.sum(axis=0))
            np.testing.assert_allclose(kf.filters['a'].P, P, rtol=1e-9)
            np.testing.assert_allclose(kf.filters['a'].x, x, rtol=0, atol=1e-9)
            x_sent = np.linalg.inv(P0_inv + N_FLOOD * np.eye(2)) @ (
                P0_inv @ PRIOR[0] + np.sum(
                    [[m.pose.pose.position.x, m.pose.pose.position.y] for m in msgs], axis=0))
            if len(handled) < N_FLOOD:  # then the fusion of everything sent is not it
                assert not np.allclose(kf.filters['a'].x, x_sent, rtol=0, atol=1e-9)
            assert growth < 50.0, f'RSS grew by {growth:.1f} MB'
            # The kf's reported counters agree: its last status says `handled` fused and
            # none rejected.
            assert h.wait_until(executor, bench_probe, lambda: bench_probe.named('kf') and (
                bench_probe.named('kf')[-1][1]['fused'],
                bench_probe.named('kf')[-1][1]['rejected']) == (str(len(handled)), '0'))
            # Still responsive afterwards (a stamp within the tolerance of the pose).
            pub.publish(h.measurement(stamp=msgs[-1].header.stamp))
            assert h.wait_until(executor, bench_probe,
                                lambda: kf.fused_counts['a'] == len(handled) + 1)
