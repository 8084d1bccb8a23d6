"""
Robustness: bad inputs, faults and artifacts across the nodes and tools (issue 6).

Kalman-filter node: non-finite, malformed and outlying measurements, wrong frames, unknown
targets, stale and future stamps, the lock-out recovery, and a flood of 10,000
measurements. Planner: bad policy files (in-process, ``planner_node`` and ``activeloc
sim``), non-finite or stale inputs, refused parameter updates, a sensor without a pose.
System: SIGINT / SIGTERM to every node process and to ``activeloc sim``, sensor dropout,
the sensor process killed and restarted mid-mission, late-joining subscribers.

In every case the input is refused with a reason on ``diagnostics`` (or a clear error at
start), nothing is lost or changed that should not be, and nothing crashes. Each test has
a fresh Context; waits are futures with deadlines; child processes get their own
ROS_DOMAIN_ID. DDS stays on this host
(``conftest.py``).

Findings that are documented here but not fixed:

* Across processes nothing makes the planner wait until the sensor's measurement
  publisher has matched the filter's subscription: it starts the mission once it has the
  filter's latched estimates and a robot pose. A measurement published before that match
  reaches nobody (volatile QoS); the planner then waits ``observe_timeout_s`` and counts a
  miss (seen in 2 runs of 5 with the filter process started last).
  test_mission_integration therefore starts robot_sim last, and then requires the
  processes to reproduce the in-process run exactly. (The sensor takes each picture from
  the first robot_pose after the request, so it no longer measures from an older pose
  than the one the planner saw.)
* Fast DDS reports no ``message_lost`` event when a KEEP_LAST history overwrites unread
  measurements, so in the unpaced flood the number dropped by the QoS depth is inferred
  (sent - handled), not observed.
"""

import json
import math
import os
import pathlib
import signal
import threading
import time

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, pose_stamped_to_pose2d, seconds_to_stamp, stamp_to_seconds,
    status_values,
)
from activeloc_ros.nodes.kf_node import KalmanFilterNode
from activeloc_ros.nodes.planner_node import PlannerNode
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from activeloc_ros.solver.policy_file import PolicyFileError
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import mission_harness as h
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy import stats
from visualization_msgs.msg import MarkerArray
import yaml

pytestmark = pytest.mark.ros

NAN, INF = math.nan, math.inf
CHI2_999 = float(stats.chi2.ppf(0.999, 2))
PRIOR_A = (np.zeros(2), 4.0 * np.eye(2))  # target 'a' of the small mission
PLANNER_TOPICS = ('/goal_pose', '/observe_target', '/planner/path', '/planner/markers',
                  '/diagnostics')


@pytest.fixture
def mission_path(tmp_path):
    return h.write_mission(tmp_path)


def _measurement(x=(0.5, -0.5), cov=(1.0, 0.0, 0.0, 1.0), frame='map', stamp=None):
    """Build a measurement field by field, so non-finite values can be written."""
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x[0]), float(x[1])
    msg.pose.pose.orientation.w = 1.0
    covariance = [0.0] * 36
    covariance[0], covariance[1], covariance[6], covariance[7] = (float(c) for c in cov)
    msg.pose.covariance = covariance
    return msg


def _now_stamp(node, offset=0.0):
    return seconds_to_stamp(node.get_clock().now().nanoseconds * 1e-9 + offset)


class KfBench:
    """A kf node, a probe recording its outputs, and a measurement publisher per target."""

    def __init__(self, ctx, mission_path, kf_params=(), kf_class=KalmanFilterNode):
        self.kf = kf_class(context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path), *kf_params])
        self.probe = h.make_probe(ctx, latched_goal=False)
        self.pubs = {name: self.probe.create_publisher(
            PoseWithCovarianceStamped, interface.measurement_topic(name),
            interface.MEASUREMENT_QOS)
            for name in h.NAMES}

    def statuses(self, target='a'):
        return [v for _, v in self.probe.named('kf') if v['target'] == target]

    def send(self, executor, msg, target='a'):
        """Publish one measurement; return the kf status it produced."""
        count = len(self.statuses(target))
        self.pubs[target].publish(msg)
        assert h.wait_until(executor, self.probe,
                            lambda: len(self.statuses(target)) > count), 'no kf status'
        return self.statuses(target)[-1]

    def ready(self, executor):
        assert h.wait_until(executor, self.probe, lambda: all(
            self.probe.estimates[n] for n in h.NAMES) and all(
            p.get_subscription_count() >= 1 for p in self.pubs.values()))


def _state(kf, name='a'):
    f = kf.filters[name]
    return f.x.copy(), f.P.copy()


# --- kf: malformed measurements -------------------------------------------------------------
BAD_MEASUREMENTS = [
    ('nan_x', {'x': (NAN, 0.0)}, 'non_finite', 'position.x'),
    ('inf_y', {'x': (0.0, INF)}, 'non_finite', 'position.y'),
    ('nan_cov_xx', {'cov': (NAN, 0.0, 0.0, 1.0)}, 'non_finite', 'covariance[0]'),
    ('inf_cov_xy', {'cov': (1.0, INF, INF, 1.0)}, 'non_finite', 'covariance[1]'),
    ('minus_inf_cov_yy', {'cov': (1.0, 0.0, 0.0, -INF)}, 'non_finite', 'covariance[7]'),
    ('zero_cov', {'cov': (0.0, 0.0, 0.0, 0.0)}, 'covariance', 'positive definite'),
    ('negative_cov', {'cov': (-1.0, 0.0, 0.0, -1.0)}, 'covariance', 'positive definite'),
    ('one_negative_variance', {'cov': (1.0, 0.0, 0.0, -0.5)}, 'covariance',
     'positive definite'),
    ('asymmetric_cov', {'cov': (1.0, 0.5, 0.0, 1.0)}, 'covariance', 'symmetric'),
    ('non_pd_cov', {'cov': (1.0, 2.0, 2.0, 1.0)}, 'covariance', 'positive definite'),
    ('cov_1e308', {'cov': (1e308, 0.0, 0.0, 1e308)}, 'covariance', 'magnitude'),
    ('cov_1e13', {'cov': (1e13, 0.0, 0.0, 1e13)}, 'covariance', 'magnitude'),
    ('wrong_frame', {'frame': 'odom'}, 'frame_id', "got 'odom'"),
    ('empty_frame', {'frame': ''}, 'frame_id', "got ''"),
    ('outlier_far', {'x': (1000.0, 0.0)}, 'gate', 'outside gate'),
    # d^2 = 8.5^2 / (4 + 1) = 14.45, just above the 99.9 % gate 13.82.
    ('outlier_just_beyond_gate', {'x': (8.5, 0.0)}, 'gate', 'outside gate'),
]


@pytest.mark.parametrize('fields, category, words',
                         [case[1:] for case in BAD_MEASUREMENTS],
                         ids=[case[0] for case in BAD_MEASUREMENTS])
def test_kf_rejects_bad_measurement_and_keeps_working(mission_path, fields, category, words):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, mission_path)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            before = _state(bench.kf)
            published = len(bench.probe.estimates['a'])
            status = bench.send(executor, _measurement(**fields))
            assert status['result'] == 'rejected' and status['category'] == category, status
            assert words in status['reason'], status
            assert (status['fused'], status['rejected']) == ('0', '1')
            assert status['last_reason'] == status['reason']
            after = _state(bench.kf)
            np.testing.assert_array_equal(after[0], before[0])
            np.testing.assert_array_equal(after[1], before[1])
            assert float(status['trace']) == float(np.trace(before[1]))
            # Nothing was published for it; the node keeps working: a valid one is fused.
            assert len(bench.probe.estimates['a']) == published
            status = bench.send(executor, _measurement())
            assert (status['result'], status['fused'], status['rejected']) == (
                'fused', '1', '1')
            assert h.wait_until(executor, bench.probe,
                                lambda: len(bench.probe.estimates['a']) == published + 1)
            assert float(status['trace']) < float(np.trace(before[1]))
            # The other target was never touched.
            np.testing.assert_array_equal(bench.kf.filters['b'].x, [30.0, 0.0])


def test_kf_rejects_stale_and_future_stamps(mission_path):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, mission_path)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            kf = bench.kf
            t = _now_stamp(kf, -100.0)
            assert bench.send(executor, _measurement(stamp=t))['result'] == 'fused'
            fused_state = _state(kf)
            # Older than the last fused one (by 1 s, and by 1 ns): rejected, state kept.
            for older in (Time(sec=t.sec - 1, nanosec=t.nanosec),
                          Time(sec=t.sec, nanosec=t.nanosec - 1) if t.nanosec else
                          Time(sec=t.sec - 1, nanosec=999_999_999)):
                status = bench.send(executor, _measurement(stamp=older))
                assert (status['result'], status['category']) == ('rejected', 'stamp')
                assert 'older than the last fused' in status['reason'], status
                np.testing.assert_array_equal(_state(kf)[1], fused_state[1])
            # The same stamp again is not older: fused.
            assert bench.send(executor, _measurement(stamp=t))['result'] == 'fused'
            # Far in the future (60 s > max_future_s = 10 s): rejected; 5 s ahead is fine.
            status = bench.send(executor, _measurement(stamp=_now_stamp(kf, 60.0)))
            assert (status['result'], status['category']) == ('rejected', 'stamp')
            assert 'in the future' in status['reason'] and 'max_future_s = 10' in \
                status['reason']
            status = bench.send(executor, _measurement(stamp=_now_stamp(kf, 5.0)))
            assert status['result'] == 'fused', status
            # max_future_s may change at run time.
            assert kf.set_parameters([Parameter('max_future_s', value=1.0)])[0].successful
            status = bench.send(executor, _measurement(stamp=_now_stamp(kf, 7.0)))
            assert (status['result'], status['category']) == ('rejected', 'stamp')
            assert (status['fused'], status['rejected']) == ('3', '4')
            # Stamps are per target: b has fused nothing, so an old stamp is fine there.
            status = bench.send(executor, _measurement(x=(30.0, 0.0),
                                                       stamp=seconds_to_stamp(1.0)), 'b')
            assert status['result'] == 'fused', status


def test_kf_subscribes_only_the_mission_targets(mission_path):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, mission_path)
        stray = bench.probe.create_publisher(PoseWithCovarianceStamped,
                                             interface.measurement_topic('zz'),
                                             interface.MEASUREMENT_QOS)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            subscribed = {s.topic_name for s in bench.kf.subscriptions}
            assert {t for t in subscribed if t.startswith('/targets/')} == {
                f'/targets/{n}/measurement' for n in h.NAMES}
            # A measurement for a name the mission does not have reaches nobody.
            h.spin_for(executor, bench.probe, 0.2)
            assert stray.get_subscription_count() == 0
            before = {n: _state(bench.kf, n) for n in h.NAMES}
            stray.publish(_measurement())
            h.spin_for(executor, bench.probe, 0.2)
            assert not bench.probe.named('kf')
            for n in h.NAMES:
                np.testing.assert_array_equal(_state(bench.kf, n)[1], before[n][1])


# --- kf: lock-out recovery -----------------------------------------------------------------
def test_kf_reinitialises_after_consecutive_gate_rejections(mission_path):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, mission_path)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            far = {'x': (100.0, 0.0), 'cov': (1.0, 0.0, 0.0, 1.0)}
            # A valid measurement in between resets the count.
            for _ in range(3):
                assert bench.send(executor, _measurement(**far))['category'] == 'gate'
            assert bench.send(executor, _measurement())['result'] == 'fused'
            for _ in range(4):
                assert bench.send(executor, _measurement(**far))['category'] == 'gate'
            published = len(bench.probe.estimates['a'])
            # The 5th in a row restarts the filter at the measurement, covariance 10 Q.
            status = bench.send(executor, _measurement(**far))
            assert (status['result'], status['category']) == ('fused', 'reinitialised'), status
            assert 'consecutive gate rejections' in status['reason']
            assert status['rejected'] == '7'
            assert h.wait_until(executor, bench.probe,
                                lambda: len(bench.probe.estimates['a']) == published + 1)
            x, P = h.estimate_of(bench.probe.estimates['a'][-1])
            np.testing.assert_array_equal(x, [100.0, 0.0])
            np.testing.assert_array_equal(P, 10.0 * np.eye(2))
            # No longer locked out: the next measurement near there is fused normally.
            status = bench.send(executor, _measurement(x=(100.5, 0.0)))
            assert (status['result'], status['category']) == ('fused', ''), status
            assert np.trace(bench.kf.filters['a'].P) < 20.0


def test_kf_without_recovery_stays_locked_out(mission_path):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, mission_path, kf_params=[
            Parameter('max_consecutive_rejections', value=0)])
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            for k in range(8):
                status = bench.send(executor, _measurement(x=(100.0, 0.0)))
                assert (status['category'], status['rejected']) == ('gate', str(k + 1))
            np.testing.assert_array_equal(bench.kf.filters['a'].x, PRIOR_A[0])


def _locked_out_mission(tmp_path):
    # Target a: a confident but wrong prior (sigma 0.5 m, truth 2.1 m away): every
    # measurement from the grid is far outside the gate.
    data = h.mission_dict()
    data['targets'][0]['prior_cov'] = [[0.25, 0.0], [0.0, 0.25]]
    data['targets'][0]['true_position'] = [1.5, 1.5]
    path = tmp_path / 'locked.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return str(path)


@pytest.mark.parametrize('max_rejections, status_a', [(5, 'localized'), (0, 'failed')])
def test_a_wrong_prior_never_locks_a_target_out(tmp_path, max_rejections, status_a):
    path = _locked_out_mission(tmp_path)
    mission, policy = h.mission_and_policy(path)
    result, _, _ = h.run_in_process(path, policy, seed=1, kf_params=[
        Parameter('max_consecutive_rejections', value=max_rejections)])
    a, b = result.targets
    assert result.completed
    assert b.status == 'localized'
    assert a.status == status_a, a
    if max_rejections:
        # The planner's 5 tries outlast the kf's 4 rejections: the 5th re-initialises.
        assert a.measurements >= 1 and a.nees <= CHI2_999
        assert np.linalg.norm(np.array(a.final_estimate) - [1.5, 1.5]) < 0.5
    else:
        assert a.measurements == 0
        np.testing.assert_array_equal(a.final_estimate, [0.0, 0.0])


# --- kf: flood ---------------------------------------------------------------------------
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


def _flood_messages(node):
    rng = np.random.default_rng(0)
    t0 = node.get_clock().now().nanoseconds * 1e-9 - 1.0
    return [_measurement(x=rng.normal(0.0, 0.1, 2), stamp=seconds_to_stamp(t0 + k * 1e-5))
            for k in range(N_FLOOD)]


def test_flood_within_the_qos_depth_is_fused_whole_in_bounded_memory_and_time(mission_path):
    """10,000 measurements in bursts of the QoS depth (10): every one is fused."""
    with h.fresh_context() as ctx:
        kf = TimedKf(context=ctx, parameter_overrides=[Parameter('mission', value=mission_path)])
        sender = Node('flood_sender', context=ctx)
        pub = sender.create_publisher(PoseWithCovarianceStamped, interface.measurement_topic('a'),
                                      interface.MEASUREMENT_QOS)
        msgs = _flood_messages(kf)
        with h.spinning(ctx, kf, sender) as executor:
            assert h.wait_until(executor, sender, lambda: pub.get_subscription_count() >= 1)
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
        assert kf.filters['a'].n_fused == N_FLOOD  # nothing rejected, nothing lost
        assert growth < 50.0, f'RSS grew by {growth:.1f} MB'
        first = float(np.median(kf.seconds[:1000]))
        last = float(np.median(kf.seconds[-1000:]))
        assert last <= 2.0 * first + 1e-4, (first, last)
        # 10,000 exact updates of N(0, 0.1^2) against Q = I: P = (P0^-1 + N I)^-1.
        np.testing.assert_allclose(kf.filters['a'].P, np.eye(2) / (0.25 + N_FLOOD),
                                   rtol=1e-9)


def test_unpaced_flood_loses_only_to_the_qos_depth(mission_path):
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
        kf = TimedKf(context=ctx, parameter_overrides=[Parameter('mission', value=mission_path)])
        bench_probe = h.make_probe(ctx, latched_goal=False)
        pub = bench_probe.create_publisher(PoseWithCovarianceStamped,
                                           interface.measurement_topic('a'),
                                           interface.MEASUREMENT_QOS)
        msgs = _flood_messages(kf)
        with h.spinning(ctx, kf, bench_probe) as executor:
            assert h.wait_until(executor, bench_probe,
                                lambda: pub.get_subscription_count() >= 1)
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
            assert kf.filters['a'].n_fused == len(handled)
            # The state is the information-form batch fusion of exactly those: with prior
            # N(0, 4 I) and every Q = I, P = (P0^-1 + n I)^-1 and x = P (P0^-1 x0 + sum y).
            P0_inv = np.linalg.inv(PRIOR_A[1])
            ys = np.array([[msgs[k].pose.pose.position.x, msgs[k].pose.pose.position.y]
                           for k in handled])
            P = np.linalg.inv(P0_inv + len(handled) * np.eye(2))
            x = P @ (P0_inv @ PRIOR_A[0] + ys.sum(axis=0))
            np.testing.assert_allclose(kf.filters['a'].P, P, rtol=1e-9)
            np.testing.assert_allclose(kf.filters['a'].x, x, rtol=0, atol=1e-9)
            x_sent = np.linalg.inv(P0_inv + N_FLOOD * np.eye(2)) @ (
                P0_inv @ PRIOR_A[0] + np.sum([[m.pose.pose.position.x, m.pose.pose.position.y]
                                              for m in msgs], axis=0))
            if len(handled) < N_FLOOD:  # then the fusion of everything sent is not it
                assert not np.allclose(kf.filters['a'].x, x_sent, rtol=0, atol=1e-9)
            assert growth < 50.0, f'RSS grew by {growth:.1f} MB'
            # The kf's reported counters agree: its last status says `handled` fused and
            # none rejected.
            assert h.wait_until(executor, bench_probe, lambda: bench_probe.named('kf') and (
                bench_probe.named('kf')[-1][1]['fused'],
                bench_probe.named('kf')[-1][1]['rejected']) == (str(len(handled)), '0'))
            # Still responsive afterwards.
            pub.publish(_measurement(stamp=_now_stamp(kf)))
            assert h.wait_until(executor, bench_probe,
                                lambda: kf.filters['a'].n_fused == len(handled) + 1)


# --- planner: policy files ------------------------------------------------------------------
def _npz(path):
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _save_npz(path, arrays):
    with open(path, 'wb') as fh:
        np.savez(fh, **arrays)
    return path


def _bad_missing(tmp, good, arrays):
    return tmp / 'does_not_exist.npz'


def _bad_empty(tmp, good, arrays):
    path = tmp / 'empty.npz'
    path.write_bytes(b'')
    return path


def _bad_truncated(tmp, good, arrays):
    data = pathlib.Path(good).read_bytes()
    path = tmp / 'truncated.npz'
    path.write_bytes(data[:len(data) // 2])
    return path


def _bad_random(tmp, good, arrays):
    path = tmp / 'random.npz'
    path.write_bytes(np.random.default_rng(6).bytes(4096))
    return path


def _bad_pickle(tmp, good, arrays):
    arrays = dict(arrays, views=np.array([{'evil': 'pickle'}], dtype=object))
    return _save_npz(tmp / 'pickle.npz', arrays)


def _bad_version(tmp, good, arrays):
    return _save_npz(tmp / 'version.npz', dict(arrays, format_version=np.array(2)))


def _bad_hash(tmp, good, arrays):
    other = h.write_mission(tmp, name='other.yaml',
                            planner=dict(h.SMALL_MISSION['planner'], rho=0.05))
    return pathlib.Path(h.write_policy(other, str(tmp / 'other_mission.npz')))


def _bad_shape(tmp, good, arrays):
    views = arrays['views']
    return _save_npz(tmp / 'shape.npz', dict(arrays, views=np.concatenate(
        [views, views[:, :1]], axis=1)))


def _bad_nan(tmp, good, arrays):
    value = arrays['local_value'].copy()
    value[0, 3, 2] = np.nan
    return _save_npz(tmp / 'nan.npz', dict(arrays, local_value=value))


def _bad_index(tmp, good, arrays):
    policy = arrays['local_policy'].copy()
    policy[0, 0, 0] = policy.shape[1]  # one past the last view
    return _save_npz(tmp / 'index.npz', dict(arrays, local_policy=policy))


BAD_POLICIES = {
    'missing': (_bad_missing, 'policy file not found'),
    'empty': (_bad_empty, 'policy file is empty'),
    'truncated': (_bad_truncated, 'not an .npz policy file'),
    'random_bytes': (_bad_random, 'not an .npz policy file'),
    'object_array_pickle': (_bad_pickle, 'object (pickled) arrays'),
    'wrong_format_version': (_bad_version, 'format_version is 2'),
    'wrong_mission_hash': (_bad_hash, 'policy was computed for mission sha256'),
    'wrong_shape': (_bad_shape, 'views has shape'),
    'nan_valued': (_bad_nan, 'local_value contains non-finite values'),
    'out_of_range_index': (_bad_index, 'local_policy has values in'),
}


def _make_bad_policy(tmp_path, case):
    mission_path = h.write_mission(tmp_path)
    good = h.write_policy(mission_path)
    build, words = BAD_POLICIES[case]
    return mission_path, str(build(tmp_path, good, _npz(good))), words


def _planner_error(mission_path, policy_path):
    """Return the message of the error PlannerNode raises for this policy file."""
    with h.fresh_context() as ctx:
        probe = Node('graph_probe', context=ctx)
        try:
            with pytest.raises(PolicyFileError) as info:
                PlannerNode(context=ctx, parameter_overrides=[
                    Parameter('mission', value=mission_path),
                    Parameter('policy_file', value=policy_path)])
            with h.spinning(ctx, probe) as executor:
                h.spin_for(executor, probe, 0.2)
                assert 'planner' not in probe.get_node_names()
                for topic in PLANNER_TOPICS:
                    assert not probe.get_publishers_info_by_topic(topic), topic
        finally:
            probe.destroy_node()
    return str(info.value)


@pytest.mark.parametrize('case', sorted(BAD_POLICIES))
def test_planner_node_refuses_bad_policy_file_before_publishing(tmp_path, case):
    mission_path, policy_path, words = _make_bad_policy(tmp_path, case)
    message = _planner_error(mission_path, policy_path)
    assert isinstance(PolicyFileError(message), ValueError)
    assert policy_path in message and words in message, message


@pytest.mark.parametrize('case', sorted(BAD_POLICIES))
def test_activeloc_sim_refuses_bad_policy_file(tmp_path, case):
    mission_path, policy_path, words = _make_bad_policy(tmp_path, case)
    message = _planner_error(mission_path, policy_path)
    out = tmp_path / 'out'
    with h.claimed_domain() as domain, h.children() as procs:
        child = h.Child('activeloc', ['sim', mission_path, '--policy', policy_path, '--out',
                                      str(out), '--quiet'], domain, tmp_path)
        procs.append(child)
        code = child.process.wait(timeout=60.0)
    stderr = child.stderr()
    assert code == 2, (code, stderr)
    assert f'error: {message}\n' in stderr, (message, stderr)
    assert words in stderr
    assert 'Traceback' not in stderr
    assert not (out / 'summary.json').exists()


def test_planner_console_script_refuses_every_bad_policy_file(tmp_path):
    cases = {}
    for case in sorted(BAD_POLICIES):
        folder = tmp_path / case
        folder.mkdir()
        cases[case] = _make_bad_policy(folder, case)
    with h.claimed_domain() as domain, h.children() as procs:
        for case, (mission_path, policy_path, _) in cases.items():
            procs.append(h.Child('planner_node', h.ros_args(
                mission=mission_path, policy_file=policy_path), domain, tmp_path, tag=case))
        codes = {child.tag: child.process.wait(timeout=90.0) for child in procs}
    for child in procs:
        _, policy_path, words = cases[child.tag]
        stderr = child.stderr()
        assert codes[child.tag] == 2, (child.tag, codes[child.tag], stderr)
        assert words in stderr and policy_path in stderr, (child.tag, stderr)
        assert 'Traceback' not in stderr, (child.tag, stderr)


# --- planner: untrusted inputs -----------------------------------------------------------
class PlannerBench:
    """A planner node fed by a probe that plays robot_sim (poses) and kf (estimates)."""

    def __init__(self, ctx, mission_path, policy, planner_params=()):
        self.planner = PlannerNode(policy=policy, context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path), *planner_params])
        self.probe = h.make_probe(ctx)
        self.pose_pub = self.probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                                    interface.ROBOT_POSE_QOS)
        self.estimate_pubs = {n: self.probe.create_publisher(
            PoseWithCovarianceStamped, interface.estimate_topic(n), interface.ESTIMATE_QOS)
            for n in h.NAMES}
        self.pose = None  # the message the 50 Hz pose timer publishes (None: nothing)
        self.probe.create_timer(0.02, self._publish_pose)

    def _publish_pose(self):
        if self.pose is not None:
            self.pose_pub.publish(self.pose)

    def send_estimate(self, name, x, P, sec=1):
        msg = _measurement(x=x, cov=np.asarray(P, dtype=float).ravel(),
                           stamp=seconds_to_stamp(sec))
        self.estimate_pubs[name].publish(msg)

    def send_priors(self, sec=1, skip=()):
        for t in h.SMALL_MISSION['targets']:
            if t['name'] not in skip:
                self.send_estimate(t['name'], t['prior_mean'], t['prior_cov'], sec)

    def inputs(self):
        return [v for _, v in self.probe.named('planner/input')]

    def reasons(self):
        return [v['reason'] for v in self.probe.planner_states()]


def _good_pose():
    return pose2d_to_pose_stamped(h.SMALL_MISSION['robot']['start'], 0.0, None, 'map')


def _pose_with(**fields):
    msg = _good_pose()
    for name, value in fields.items():
        obj, attr = name.split('__')
        setattr(getattr(msg.pose, obj), attr, value)
    return msg


BAD_POSES = [
    ('nan_x', _pose_with(position__x=NAN), 'position.x must be finite'),
    ('inf_y', _pose_with(position__y=-INF), 'position.y must be finite'),
    ('nan_quaternion', _pose_with(orientation__z=NAN), 'quaternion.z must be finite'),
    ('zero_quaternion', _pose_with(orientation__w=0.0, orientation__z=0.0), 'non-zero'),
    ('wrong_frame', pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'odom'),
     "frame_id must be 'map', got 'odom'"),
]


@pytest.fixture
def small(tmp_path):
    mission_path = h.write_mission(tmp_path)
    return mission_path, h.mission_and_policy(mission_path)[1]


@pytest.mark.parametrize('msg, words', [c[1:] for c in BAD_POSES],
                         ids=[c[0] for c in BAD_POSES])
def test_planner_publishes_no_goal_for_a_bad_robot_pose(small, msg, words):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.send_priors()
            bench.pose = msg
            assert h.wait_until(executor, bench.probe, lambda: any(
                words in v['reason'] for v in bench.inputs())), bench.inputs()[-1:]
            h.spin_for(executor, bench.probe, 0.3)
            assert not bench.probe.goals
            assert bench.planner.pose is None
            values = bench.inputs()[-1]
            assert values['input'] == 'robot_pose' and int(values['rejected_total']) >= 1
            assert bench.reasons()[-1] == 'waiting for robot_pose'
            # A valid pose unblocks it: the refusal was the input's fault.
            bench.pose = _good_pose()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)


def test_planner_publishes_no_goal_while_the_robot_pose_is_stale(small):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small, planner_params=[
            Parameter('stale_timeout_s', value=0.3)])
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = _good_pose()
            assert h.wait_until(executor, bench.probe, lambda: bench.planner.pose is not None)
            bench.pose = None  # the robot goes silent
            h.spin_for(executor, bench.probe, 0.5)
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: any(
                r.startswith('robot_pose is stale') for r in bench.reasons())), bench.reasons()
            stale = [(s, v) for s, v in bench.probe.named('planner')
                     if v['reason'].startswith('robot_pose is stale')]
            assert stale[-1][0].level == DiagnosticStatus.WARN
            h.spin_for(executor, bench.probe, 0.2)
            assert not bench.probe.goals
            bench.pose = _good_pose()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)


BAD_ESTIMATES = [
    ('nan_x', {'x': (NAN, 0.0), 'P': 4.0 * np.eye(2)}, 'position.x must be finite'),
    ('inf_covariance', {'x': (0.0, 0.0), 'P': [[INF, 0.0], [0.0, 4.0]]},
     'covariance[0] (xx) must be finite'),
    ('non_pd_covariance', {'x': (0.0, 0.0), 'P': [[1.0, 2.0], [2.0, 1.0]]},
     'must be positive definite'),
    ('zero_covariance', {'x': (0.0, 0.0), 'P': np.zeros((2, 2))}, 'must be positive definite'),
]


@pytest.mark.parametrize('fields, words', [c[1:] for c in BAD_ESTIMATES],
                         ids=[c[0] for c in BAD_ESTIMATES])
def test_planner_publishes_no_goal_for_a_bad_estimate(small, fields, words):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = _good_pose()
            bench.send_priors(skip=('a',))
            bench.send_estimate('a', **fields)
            assert h.wait_until(executor, bench.probe, lambda: any(
                words in v['reason'] for v in bench.inputs())), bench.inputs()[-1:]
            assert bench.inputs()[-1]['input'] == 'estimate of a'
            h.spin_for(executor, bench.probe, 0.3)
            assert not bench.probe.goals
            assert bench.planner.estimates[0] is None
            assert 'waiting for estimates of a' in bench.reasons()
            bench.send_estimate('a', (0.0, 0.0), 4.0 * np.eye(2), sec=2)
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)


def test_planner_refuses_an_estimate_older_than_the_last_one(small):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small)
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.send_estimate('a', (0.5, 0.5), 4.0 * np.eye(2), sec=100)
            assert h.wait_until(executor, bench.probe,
                                lambda: bench.planner.estimates[0] is not None)
            bench.send_estimate('a', (9.0, 9.0), np.eye(2), sec=50)
            assert h.wait_until(executor, bench.probe, lambda: any(
                'older than the last one' in v['reason'] for v in bench.inputs()))
            np.testing.assert_array_equal(bench.planner.estimates[0][0], [0.5, 0.5])
            assert not bench.probe.goals


def _refused(node, name, value):
    before = node.get_parameter(name).value
    [result] = node.set_parameters([Parameter(name, value=value)])
    assert not result.successful, f'{name} = {value!r} was accepted'
    assert result.reason
    after = node.get_parameter(name).value
    assert after == before or (isinstance(before, float) and math.isnan(before)
                               and math.isnan(after))
    return result.reason


PLANNER_REFUSED = [
    ('goal_tolerance_m', 0.0), ('goal_tolerance_m', -1.0), ('goal_tolerance_m', 11.0),
    ('goal_tolerance_m', NAN), ('goal_tolerance_m', INF), ('goal_tolerance_m', 'far'),
    ('observe_timeout_s', 0.0), ('observe_timeout_s', 601.0), ('observe_timeout_s', NAN),
    ('observe_timeout_s', -INF), ('stale_timeout_s', 0.0), ('stale_timeout_s', NAN),
    ('stale_timeout_s', 4000.0), ('mission', 'hex10'), ('policy_file', 'other.npz'),
    ('planner', 'greedy'), ('seed', 3), ('tick_hz', 10.0),
]
KF_REFUSED = [
    ('max_future_s', -1.0), ('max_future_s', NAN), ('max_future_s', 2e6),
    ('max_consecutive_rejections', 3), ('gate_probability', NAN),
]


def test_planner_and_kf_refuse_bad_parameter_updates(small):
    mission_path, policy = small
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, mission_path, policy)
        kf = KalmanFilterNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=mission_path)])
        try:
            for name, value in PLANNER_REFUSED:
                reason = _refused(bench.planner, name, value)
                if name in ('mission', 'policy_file', 'planner', 'seed', 'tick_hz'):
                    assert 'read-only' in reason, (name, reason)
            for name, value in KF_REFUSED:
                _refused(kf, name, value)
            # Valid updates go through.
            for node, name, value in [(bench.planner, 'goal_tolerance_m', 0.1),
                                      (bench.planner, 'observe_timeout_s', 2.0),
                                      (kf, 'max_future_s', 0.5)]:
                assert node.set_parameters([Parameter(name, value=value)])[0].successful
                assert node.get_parameter(name).value == value
        finally:
            kf.destroy_node()
            bench.probe.destroy_node()
            bench.planner.destroy_node()


# --- planner: a sensor that has no robot pose yet --------------------------------------------
def test_a_sensor_without_a_robot_pose_costs_no_misses(small):
    """The sensor answers 'no robot pose' at first: the planner asks again, no miss."""
    mission_path, policy = small
    expected, expected_decisions, _ = h.run_in_process(mission_path, policy, seed=2)
    with h.fresh_context() as ctx:
        mission = Parameter('mission', value=mission_path)
        plan = PlannerNode(policy=policy, context=ctx, parameter_overrides=[mission],
                           cli_args=['--ros-args', '-r', 'robot_pose:=planner_pose'])
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            mission, Parameter('seed', value=2)],
            cli_args=['--ros-args', '-r', 'robot_pose:=sensor_pose'])
        kf = KalmanFilterNode(context=ctx, parameter_overrides=[mission])
        probe = h.make_probe(ctx)
        to_planner = probe.create_publisher(PoseStamped, 'planner_pose', interface.ROBOT_POSE_QOS)
        to_sensor = probe.create_publisher(PoseStamped, 'sensor_pose', interface.ROBOT_POSE_QOS)
        start = h.SMALL_MISSION['robot']['start']
        state = {'pose': pose2d_to_pose_stamped(start, 0.0, None, 'map'), 'sensor': False}

        def errors():
            return [v for _, v in probe.named('stereo_sensor') if v['reason'] == 'no robot pose']

        def robot():
            # An ideal robot: at each goal at once. The sensor gets poses only after it has
            # refused twice, and then always before the planner does.
            if probe.goals:
                position, yaw = pose_stamped_to_pose2d(probe.goals[-1])
                state['pose'] = pose2d_to_pose_stamped(position, yaw, _now_stamp(probe), 'map')
            state['sensor'] = state['sensor'] or len(errors()) >= 2
            if state['sensor']:
                to_sensor.publish(state['pose'])
            to_planner.publish(state['pose'])

        probe.create_timer(0.01, robot)
        with h.spinning(ctx, plan, sensor, kf, probe) as executor:
            executor.spin_until_future_complete(plan.done, timeout_sec=30.0)
            assert plan.done.done()
            assert len(errors()) >= 2
            result = h.mission_result(load_mission(mission_path), [None, sensor, kf, plan],
                                      seed=2)
        assert sum(t.misses for t in result.targets) == sum(
            t.misses for t in expected.targets)
        assert plan.decisions == expected_decisions
        for got, want in zip(result.targets, expected.targets):
            assert got.status == want.status == 'localized'
            np.testing.assert_allclose(got.final_estimate, want.final_estimate, rtol=0,
                                       atol=1e-12)


# --- system: signals -------------------------------------------------------------------------
SIGNALLED = ['planner_node', 'stereo_sensor_node', 'kf_node', 'robot_sim_node', 'activeloc']
# An endpoint each node creates last in its constructor: once it is in the graph, the node
# runs. (The node's name appears as soon as its constructor starts.)
LAST_ENDPOINT = {
    'planner_node': ('sub', '/diagnostics', 'planner'),
    'stereo_sensor_node': ('sub', '/observe_target', 'stereo_sensor'),
    'kf_node': ('sub', '/targets/b/measurement', 'kf'),
    'robot_sim_node': ('sub', '/goal_pose', 'robot_sim'),
}


def _has_endpoint(probe, kind, topic, node):
    query = (probe.get_publishers_info_by_topic if kind == 'pub'
             else probe.get_subscriptions_info_by_topic)
    return any(info.node_name == node for info in query(topic))


@pytest.mark.parametrize('phase', ['starting', 'running'])
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
@pytest.mark.parametrize('script', SIGNALLED)
def test_signal_ends_every_process_with_exit_0(tmp_path, script, signum, phase):
    """
    Signal each process group while it starts (its first node is in the graph) or runs.

    'running' for activeloc sim means mid-mission: the planner has sent its first goal.
    """
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    out = tmp_path / 'out'
    if script == 'activeloc':
        # A slow robot: the mission is still running when the signal comes.
        args = ['sim', mission_path, '--policy', policy_path, '--out', str(out), '--quiet',
                '--time-scale', '0.1']
        first = 'robot_sim'
    else:
        params = {'mission': mission_path}
        if script == 'planner_node':
            params['policy_file'] = policy_path
        args = h.ros_args(**params)
        first = h.NODE_NAMES[script]
    with h.claimed_domain() as domain, h.children() as procs, \
            h.fresh_context(domain_id=domain) as ctx:
        probe = Node('signal_probe', context=ctx)
        goals = []
        probe.create_subscription(PoseStamped, interface.GOAL_POSE_TOPIC, goals.append,
                                  interface.GOAL_POSE_QOS)
        with h.spinning(ctx, probe) as executor:
            child = h.Child(script, args, domain, tmp_path)
            procs.append(child)
            if phase == 'starting':
                started = (lambda: first in probe.get_node_names())
            elif script == 'activeloc':
                started = (lambda: goals)
            else:
                started = (lambda: _has_endpoint(probe, *LAST_ENDPOINT[script]))
            assert h.wait_until(executor, probe, started, timeout=30.0, period=0.002), (
                child.process.poll(), child.stderr())
        code = child.stop(signum, timeout=20.0)
    stderr = child.stderr()
    assert code == 0, (code, stderr)
    assert 'Traceback' not in stderr, stderr
    if script == 'activeloc':
        summary = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
        assert summary['completed'] is False
        assert summary['interrupted_by'] == signal.Signals(signum).name
        assert summary['done_reason'] == f'interrupted by {signal.Signals(signum).name}'
        assert [t['name'] for t in summary['targets']] == h.NAMES
        assert (out / 'mission.png').is_file()


BAD_STARTS = [
    ('planner_node', {'policy_file': 'no_such_policy.npz'}, 'policy file not found'),
    ('planner_node', {'planner': 'psychic'}, 'parameter planner must be one of'),
    ('kf_node', {'gate_probability': 1.5}, 'gate_probability'),
    ('robot_sim_node', {'start': '[0.0, .nan, 0.0]'}, 'parameter start must be 3 finite'),
    ('robot_sim_node', {'time_scale': 0.0}, 'time_scale'),
    ('stereo_sensor_node', {'noise_mode': 'sobel'}, 'noise_mode'),
] + [(script, {'mission': 'no/such/mission.yaml'}, 'no/such/mission.yaml: file does not exist')
     for script in ('planner_node', 'kf_node', 'robot_sim_node', 'stereo_sensor_node')]


def test_nodes_refuse_bad_start_parameters_with_one_clear_line(tmp_path):
    """A bad mission or parameter at start: exit 2, the reason on stderr, no traceback."""
    mission_path = h.write_mission(tmp_path)
    with h.claimed_domain() as domain, h.children() as procs:
        for k, (script, params, _) in enumerate(BAD_STARTS):
            procs.append(h.Child(script, h.ros_args(**dict({'mission': mission_path},
                                                           **params)),
                                 domain, tmp_path, tag=f'{k}_{script}'))
        codes = [child.process.wait(timeout=90.0) for child in procs]
    for child, code, (script, params, words) in zip(procs, codes, BAD_STARTS):
        stderr = child.stderr()
        assert code == 2, (script, params, code, stderr)
        assert words in stderr, (script, params, stderr)
        assert 'Traceback' not in stderr, (script, params, stderr)


# --- system: sensor faults ---------------------------------------------------------------------
@pytest.mark.parametrize('dropout, seeds', [(0.3, range(5)), (1.0, [0])])
def test_sensor_dropout_mission_completes_and_reports_honestly(small, dropout, seeds):
    mission_path, policy = small
    statuses = []
    for seed in seeds:
        result, _, fused = h.run_in_process(mission_path, policy, seed=seed, dropout=dropout)
        assert result.completed, seed
        for target in result.targets:
            statuses.append(target.status)
            assert target.status in ('localized', 'failed', 'unobserved'), target
            prior = next(t for t in h.SMALL_MISSION['targets'] if t['name'] == target.name)
            if target.status == 'localized':
                assert target.measurements >= 1 and fused[target.name] >= 1, target
                assert target.trace < np.trace(prior['prior_cov'])
            if target.measurements == 0:
                assert target.status != 'localized'
                np.testing.assert_array_equal(target.final_estimate, prior['prior_mean'])
    if dropout == 1.0:
        assert statuses == ['failed'] * len(h.NAMES)
    else:
        assert 'localized' in statuses


def test_sensor_process_killed_and_restarted_mid_mission(tmp_path):
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    common = {'mission': mission_path}
    sensor_args = h.ros_args(**common, seed=4)
    with h.claimed_domain() as domain, h.children() as procs, \
            h.fresh_context(domain_id=domain) as ctx:
        probe = h.make_probe(ctx)
        pose_pub = probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                          interface.ROBOT_POSE_QOS)
        sensor_statuses = []  # (stamp of the DiagnosticArray, status) of 'stereo_sensor'
        probe.create_subscription(DiagnosticArray, interface.DIAGNOSTICS_TOPIC, lambda msg: (
            sensor_statuses.extend((stamp_to_seconds(msg.header.stamp), s) for s in msg.status
                                   if s.name == 'stereo_sensor')), interface.DIAGNOSTICS_QOS)
        with h.spinning(ctx, probe) as executor:
            # A slower robot (10 m/s simulated), so the mission lasts several seconds and
            # cannot end before the probe, starved for a moment on a loaded machine, sees
            # the first fusion (at 40 m/s it once did, in CI); the filter starts last,
            # once planner and sensor answer (as in test_mission_integration).
            for script, params in [
                    ('robot_sim_node', dict(common, time_scale=5.0, publish_rate_hz=100.0)),
                    ('planner_node', dict(common, policy_file=policy_path,
                                          observe_timeout_s=2.0))]:
                procs.append(h.Child(script, h.ros_args(**params), domain, tmp_path))
            procs.append(h.Child('stereo_sensor_node', sensor_args, domain, tmp_path,
                                 tag='sensor1'))
            bad_pose = pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'odom')

            def both_answer():
                pose_pub.publish(bad_pose)
                return probe.named('planner/input') and probe.named('stereo_sensor/input')

            assert h.wait_until(executor, probe, both_answer, timeout=30.0, period=0.1), \
                [(c.tag, c.process.poll(), c.stderr()[-500:]) for c in procs]
            procs.append(h.Child('kf_node', h.ros_args(**common), domain, tmp_path))
            sensor1 = procs[2]

            def fused():
                return [v for _, v in probe.named('kf') if v['result'] == 'fused']

            assert h.wait_until(executor, probe, fused, timeout=60.0), (
                probe.planner_states()[-3:], probe.named('stereo_sensor')[-3:],
                [(c.tag, c.stderr()[-500:]) for c in procs])
            assert not probe.complete(), 'the mission ended before the fault'
            sensor1.send(signal.SIGKILL)
            assert sensor1.process.wait(timeout=10.0) == -signal.SIGKILL
            # The statuses the killed sensor published are all stamped before this (one
            # clock, the host's): any stamped after it are the restarted sensor's.
            killed_at = probe.get_clock().now().nanoseconds * 1e-9
            restarted = h.Child('stereo_sensor_node', sensor_args, domain, tmp_path,
                                tag='sensor2')
            procs.append(restarted)
            assert h.wait_until(executor, probe, probe.complete, timeout=90.0), (
                probe.planner_states()[-3:], restarted.stderr()[-800:])
            final = [v for v in probe.planner_states() if v['state'] == 'complete'][-1]
            # The restarted sensor served the rest of the mission: measurements, not just
            # any status. (Its first statuses can precede its match with the probe, so its
            # observation count need not start at 1 here; it counts up, one process.)
            second = [status_values(s) for stamp, s in sensor_statuses if stamp > killed_at]
            observations = [int(v['observation']) for v in second]
            assert observations == sorted(set(observations)), second
            hits = [v for v in second if v['result'] == 'hit']
            assert hits, ('the restarted sensor measured nothing', second[-3:])
            for v in hits:
                assert (v['reason'], v['detail']) == ('', 'noise_mode gaussian'), v
            # Its other answers are outcomes this mission can have, never a refusal of a
            # known target with a pose.
            assert all((v['result'], v['reason']) in {('error', 'no robot pose'),
                                                      ('miss', 'not visible')}
                       for v in second if v['result'] != 'hit'), second
            # ... and the filter fused what it measured: an estimate stamped with the pose
            # of one of its hits (a measurement is stamped with the pose it was taken from).
            estimated = {n: {stamp_to_seconds(m.header.stamp) for m in probe.estimates[n]}
                         for n in h.NAMES}
            assert [v for v in hits if float(v['stamp']) in estimated[v['target']]], (
                hits, estimated)
            # Every target not given up was fused at least once: its final (latched)
            # estimate is tighter than its prior. (Not read from the kf's statuses: the
            # filter starts last and the first of them can precede its match with the
            # probe, which once left target a without any.)
            failed = set(filter(None, final['failed'].split(',')))

            def tighter(target):
                P = h.estimate_of(probe.estimates[target['name']][-1])[1]
                return np.trace(P) < np.trace(target['prior_cov'])

            for target in h.SMALL_MISSION['targets']:
                if target['name'] not in failed:
                    assert h.wait_until(executor, probe, lambda: tighter(target)), target
        codes = {c.tag: c.stop(signal.SIGINT) for c in procs if c.tag != 'sensor1'}
    assert codes == dict.fromkeys(codes, 0), {c.tag: c.stderr()[-1500:] for c in procs}
    for child in procs:
        assert 'Traceback' not in child.stderr(), (child.tag, child.stderr())


# --- system: late joiners ------------------------------------------------------------------
def test_late_joining_subscriber_gets_latched_goal_and_estimates(small):
    mission_path, policy = small
    with h.fresh_context() as ctx:
        nodes = h.build_nodes(ctx, mission_path, policy, seed=1)
        _, _, kf, plan = nodes
        with h.spinning(ctx, *nodes) as executor:
            executor.spin_until_future_complete(plan.done, timeout_sec=30.0)
            assert plan.done.done()
            late = h.make_probe(ctx, name='late_joiner')
            paths, markers = [], []
            late.create_subscription(Path, interface.PLANNER_PATH_TOPIC, paths.append,
                                     interface.PLANNER_PATH_QOS)
            late.create_subscription(MarkerArray, interface.PLANNER_MARKERS_TOPIC, markers.append,
                                     interface.PLANNER_MARKERS_QOS)
            executor.add_node(late)
            try:
                assert h.wait_until(executor, late, lambda: late.goals and paths and markers
                                    and all(late.estimates[n] for n in h.NAMES))
                # Exactly the latest of each (depth 1), not the history.
                assert len(late.goals) == 1
                position, yaw = pose_stamped_to_pose2d(late.goals[0])
                np.testing.assert_array_equal(position, plan.goal.position)
                assert math.isclose(yaw, plan.goal.heading, abs_tol=1e-12)
                for name in h.NAMES:
                    assert len(late.estimates[name]) == 1
                    x, P = h.estimate_of(late.estimates[name][0])
                    np.testing.assert_array_equal(x, kf.filters[name].x)
                    np.testing.assert_array_equal(P, kf.filters[name].P)
                assert markers[0].markers
            finally:
                executor.remove_node(late)
                late.destroy_node()


@pytest.mark.ros
def test_sim_stopped_while_it_solves_still_writes_an_incomplete_summary(tmp_path, monkeypatch):
    from activeloc_ros import in_process, offline
    mission_path = h.write_mission(tmp_path)

    def solve_then_get_signalled(mission, log=print):
        os.kill(os.getpid(), signal.SIGTERM)  # arrives while the policy is being solved
        raise AssertionError('the signal should have stopped the solve')

    monkeypatch.setattr(offline, 'cached_policy', solve_then_get_signalled)
    before = signal.getsignal(signal.SIGTERM)
    with h.claimed_domain() as domain:
        # run_sim reads the domain from the environment: one claimed for this test.
        monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
        summary = in_process.run_sim(mission_path, None, str(tmp_path / 'out'), progress=False)
    assert summary['completed'] is False
    assert summary['interrupted_by'] == 'SIGTERM'
    assert summary['steps'] == 0
    written = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert written['completed'] is False and written['done_reason'] == 'interrupted by SIGTERM'
    assert [t['status'] for t in written['targets']] == ['unobserved'] * len(h.NAMES)
    assert signal.getsignal(signal.SIGTERM) is before  # the caller's handler is back
