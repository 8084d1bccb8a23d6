"""
The kf node (``nodes/kf_node.py``): sample beliefs, misses and the belief clouds.

A wide prior is a sample set: the kf publishes it on ``targets/<name>/belief`` (with its
moments as the estimate) at start and after every event while it lasts; a miss message is
fused as ``negative``; the detection that makes the samples tight hands the belief over to
the filter and publishes the empty cloud; after that misses and measurements go to the
filter and no cloud is published. Every cloud and estimate is compared bit for bit with a
:class:`~activeloc_ros.estimation.target_belief.TargetBelief` built and fed as the node
does. Malformed miss messages are refused with a status naming what is wrong, the belief
kept. Each test runs the node and a probe (``kf_bench``) in a fresh rclpy Context on one
executor and waits on futures with deadlines; DDS stays on this host (``conftest.py``).
"""

import math

from activeloc_ros.estimation.stereo import camera_to_world
from activeloc_ros.nodes.conversions import stamp_to_text
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from kf_bench import (
    decoded, KfBench, reference_beliefs, rig_pose, same_cloud, tight_mission,
)
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter

pytestmark = pytest.mark.ros

# A view of target a (prior N(0, 4 I)) from 11 m that sees part of its prior.
SIDE_VIEW = {'centre': (-8.0, -8.0), 'heading': math.pi / 4}


def _same_estimate(msg, belief):
    x, P = h.estimate_of(msg)
    return x.tobytes() == belief.x.tobytes() and P.tobytes() == belief.P.tobytes()


def _counts(bench, name='a'):
    return len(bench.clouds[name]), len(bench.probe.estimates[name])


# --- start ------------------------------------------------------------------------------------
@pytest.mark.parametrize('seed', [0, 3])
def test_kf_publishes_each_initial_cloud_and_estimate(tmp_path, small_mission, seed):
    """A wide prior's samples (seeded belief_seed(seed, i)); a tight prior's empty cloud."""
    for path, phase in ((small_mission, 'search'), (tight_mission(tmp_path), 'filter')):
        reference = reference_beliefs(path, seed=seed)
        with h.fresh_context() as ctx:
            bench = KfBench(ctx, path, kf_params=[Parameter('seed', value=seed)])
            with h.spinning(ctx, bench.kf, bench.probe) as executor:
                bench.ready(executor)
                h.spin_for(executor, bench.probe, 0.1)
                for name in h.NAMES:
                    assert _counts(bench, name) == (1, 1)
                    assert bench.kf.filters[name].phase == phase
                    assert same_cloud(bench.cloud(name), reference[name].cloud()), name
                    assert _same_estimate(bench.probe.estimates[name][0], reference[name])
                    cloud, estimate = bench.clouds[name][0], bench.probe.estimates[name][0]
                    assert cloud.header.stamp == estimate.header.stamp
                    assert cloud.header.frame_id == estimate.header.frame_id == 'map'
                    if phase == 'search':
                        assert cloud.width == 1000
                        assert np.trace(h.estimate_of(estimate)[1]) > 5.0  # honestly wide
                    else:
                        assert cloud.width == 0


# --- misses -----------------------------------------------------------------------------------
def test_a_miss_is_fused_as_negative_and_republishes_cloud_and_estimate(small_mission):
    reference = reference_beliefs(small_mission)
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, small_mission)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            initial = bench.cloud('a')
            stamp = bench.stamp()
            miss = rig_pose('a', stamp, **SIDE_VIEW)
            status = bench.send_miss(executor, miss)
            assert (status['result'], status['category'], status['reason']) == (
                'negative', '', ''), status
            assert (status['fused'], status['rejected'], status['negative']) == ('0', '0', '1')
            assert (status['stamp'], status['phase']) == (stamp_to_text(stamp), 'search')
            assert bench.probe.named('kf')[-1][0].level == DiagnosticStatus.OK
            reference['a'].miss(*decoded(miss))
            assert float(status['trace']) == float(np.trace(reference['a'].P))
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 2))
            cloud, estimate = bench.clouds['a'][-1], bench.probe.estimates['a'][-1]
            assert cloud.header.stamp == estimate.header.stamp == stamp
            assert same_cloud(bench.cloud('a'), reference['a'].cloud())
            assert not same_cloud(bench.cloud('a'), initial)  # the miss said something
            assert _same_estimate(estimate, reference['a'])
            # A second miss from the same view, then one of b: each target on its own.
            status = bench.send_miss(executor, rig_pose('a', bench.stamp(), **SIDE_VIEW))
            assert (status['result'], status['negative']) == ('negative', '2')
            reference['a'].miss(*decoded(rig_pose('a', Time(sec=1), **SIDE_VIEW)))
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (3, 3))
            assert same_cloud(bench.cloud('a'), reference['a'].cloud())
            status = bench.send_miss(executor, rig_pose('b', bench.stamp()), 'b')
            assert (status['target'], status['result'], status['negative']) == (
                'b', 'negative', '1')
            assert _counts(bench) == (3, 3)
            assert bench.kf.negative_counts == {'a': 2, 'b': 1}


def test_hand_over_publishes_the_empty_cloud_then_the_filter_takes_everything(small_mission):
    reference = reference_beliefs(small_mission)['a']
    Q = (0.01, 0.0, 0.0, 0.01)
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, small_mission)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            # A close, precise detection makes the samples tight: hand-over.
            stamp = bench.stamp()
            status = bench.send(executor, h.measurement(x=(0.3, -0.2), cov=Q, stamp=stamp))
            assert (status['result'], status['category'], status['phase']) == (
                'fused', '', 'filter'), status
            update = reference.detect([0.3, -0.2], np.diag([0.01, 0.01]),
                                      *decoded(rig_pose('a', stamp)))
            assert update.handed_over and reference.phase == 'filter'
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 2))
            empty = bench.clouds['a'][-1]
            assert (empty.width, len(empty.data), empty.header.stamp) == (0, 0, stamp)
            assert bench.cloud('a') is None
            assert _same_estimate(bench.probe.estimates['a'][-1], reference)
            assert bench.kf.filters['a'].phase == 'filter'
            # A measurement now: the world KF, gated; the estimate only, no cloud.
            stamp = bench.stamp()
            status = bench.send(executor, h.measurement(x=(0.32, -0.21), cov=Q, stamp=stamp))
            assert (status['result'], status['phase']) == ('fused', 'filter'), status
            assert status['mahalanobis2'] != ''
            reference.detect([0.32, -0.21], np.diag([0.01, 0.01]),
                             *decoded(rig_pose('a', stamp)))
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 3))
            assert _same_estimate(bench.probe.estimates['a'][-1], reference)
            # A miss facing away: fused by the filter (its moment match), the estimate only.
            stamp = bench.stamp()
            miss = rig_pose('a', stamp, heading=math.pi)
            status = bench.send_miss(executor, miss)
            assert (status['result'], status['category'], status['phase'],
                    status['negative']) == ('negative', '', 'filter', '1'), status
            reference.miss(*decoded(miss))
            assert reference.phase == 'filter'
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 4))
            assert _same_estimate(bench.probe.estimates['a'][-1], reference)
            assert bench.probe.estimates['a'][-1].header.stamp == stamp
            h.spin_for(executor, bench.probe, 0.2)
            assert _counts(bench) == (2, 4)  # no cloud while the filter holds the belief
            # A miss of a view that would have seen it: the filter is contradicted, the
            # search re-opens, and its new samples are published.
            stamp = bench.stamp()
            miss = rig_pose('a', stamp, **SIDE_VIEW)
            status = bench.send_miss(executor, miss)
            assert (status['result'], status['category'], status['phase']) == (
                'negative', 'reinitialised', 'search'), status
            assert 'search re-opened' in status['reason']
            reference.miss(*decoded(miss))
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (3, 5))
            assert bench.clouds['a'][-1].header.stamp == stamp
            assert same_cloud(bench.cloud('a'), reference.cloud())
            assert _same_estimate(bench.probe.estimates['a'][-1], reference)


# --- malformed misses ---------------------------------------------------------------------------
def _with(**changes):
    def build(bench):
        msg = rig_pose('a', bench.stamp(), **SIDE_VIEW)
        for name, value in changes.items():
            obj, attr = name.split('__')
            target = msg.header if obj == 'header' else getattr(msg.pose, obj)
            setattr(target, attr, value)
        return msg
    return build


def _future(bench):
    return rig_pose('a', h.now_stamp(bench.kf, 60.0), **SIDE_VIEW)


BAD_MISSES = [
    ('wrong_frame', _with(header__frame_id='odom'), 'frame_id', "got 'odom'"),
    ('zero_stamp', _with(header__stamp=Time()), 'stamp', 'stamp is zero'),
    ('future_stamp', _future, 'stamp', 'in the future'),
    ('nan_x', _with(position__x=math.nan), 'pose', 'position.x must be finite'),
    ('inf_quaternion', _with(orientation__w=math.inf), 'pose', 'quaternion.w must be finite'),
    ('zero_quaternion', _with(orientation__z=0.0, orientation__w=0.0), 'pose', 'non-zero'),
]


@pytest.mark.parametrize('build, category, words', [c[1:] for c in BAD_MISSES],
                         ids=[c[0] for c in BAD_MISSES])
def test_a_malformed_miss_is_refused_and_the_node_keeps_working(
        small_mission, build, category, words):
    reference = reference_beliefs(small_mission)['a']
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, small_mission)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            status = bench.send_miss(executor, build(bench))
            assert (status['result'], status['category']) == ('rejected', category), status
            assert words in status['reason'] and 'miss' in status['reason'], status
            assert (status['rejected'], status['negative']) == ('1', '0')
            assert bench.probe.named('kf')[-1][0].level == DiagnosticStatus.WARN
            h.spin_for(executor, bench.probe, 0.2)
            assert _counts(bench) == (1, 1)  # nothing published, the belief kept
            assert same_cloud(bench.kf.filters['a'].cloud(), reference.cloud())
            # The next valid miss is fused.
            miss = rig_pose('a', bench.stamp(), **SIDE_VIEW)
            status = bench.send_miss(executor, miss)
            assert (status['result'], status['rejected'], status['negative']) == (
                'negative', '1', '1')
            reference.miss(*decoded(miss))
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 2))
            assert same_cloud(bench.cloud('a'), reference.cloud())


def test_a_miss_older_than_the_last_event_is_refused(small_mission):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, small_mission)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            old, new = bench.stamp(), bench.stamp()
            assert bench.send_miss(executor, rig_pose('a', new))['result'] == 'negative'
            status = bench.send_miss(executor, rig_pose('a', old))
            assert (status['result'], status['category']) == ('rejected', 'stamp'), status
            assert 'older than the last event' in status['reason']


# --- measurements the samples cannot explain ---------------------------------------------------
def test_a_measurement_impossible_under_the_samples_restarts_the_belief(small_mission):
    """Nowhere the samples put the target (1 km away): the belief restarts from it."""
    reference = reference_beliefs(small_mission)['a']
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, small_mission)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            stamp = bench.stamp()
            status = bench.send(executor, h.measurement(x=(1000.0, 0.0), stamp=stamp))
            assert (status['result'], status['category'], status['phase']) == (
                'fused', 'reinitialised', 'search'), status
            assert 'restarted from the measurement' in status['reason']
            update = reference.detect([1000.0, 0.0], np.eye(2), *decoded(rig_pose('a', stamp)))
            assert update.reinitialised
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 2))
            assert same_cloud(bench.cloud('a'), reference.cloud())
            assert _same_estimate(bench.probe.estimates['a'][-1], reference)


def test_pixel_noise_samples_refuse_a_point_behind_the_camera(small_mission):
    """noise_mode pixel: a point behind its rig is 'pose'; a miss uses the pixel p_d."""
    reference = reference_beliefs(small_mission, noise='pixel')['a']
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, small_mission, kf_params=[Parameter('noise_mode', value='pixel')])
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            behind = camera_to_world([0.0, -2.0], *decoded(rig_pose('a', Time(sec=1))))
            status = bench.send(executor, h.measurement(x=behind))
            assert (status['result'], status['category']) == ('rejected', 'pose'), status
            assert 'behind the camera' in status['reason']
            miss = rig_pose('a', bench.stamp(), **SIDE_VIEW)
            assert bench.send_miss(executor, miss)['result'] == 'negative'
            reference.miss(*decoded(miss))
            assert h.wait_until(executor, bench.probe, lambda: _counts(bench) == (2, 2))
            assert same_cloud(bench.cloud('a'), reference.cloud())
