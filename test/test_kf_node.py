"""
The kf node (``nodes/kf_node.py``, world measurement model): measurement inputs and gate.

Malformed, non-finite and outlying measurements, wrong frames, zero, stale and future
stamps, unknown targets, and the lock-out recovery after consecutive gate rejections (alone
and in a whole mission): each input is refused with a reason on ``diagnostics``, the state
is left as it was, and the next valid measurement is fused. The priors here are tight, so
each target's belief is the world KF from the start (misses, clouds and the sample phase:
``test_kf_node_belief.py``). Each test runs the node and a probe in a fresh rclpy Context
(``mission_harness.fresh_context``) on one executor and waits on futures with deadlines;
DDS stays on this host (``conftest.py``).
"""

from activeloc_ros.nodes import interface
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from kf_bench import INF, KfBench, NAN, rig_pose, TIGHT_A, tight_mission
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter
from scipy import stats
import yaml

pytestmark = pytest.mark.ros

CHI2_999 = float(stats.chi2.ppf(0.999, 2))


@pytest.fixture
def tight(tmp_path):
    """Return the path of the small mission with tight priors (filters from the start)."""
    return tight_mission(tmp_path)


def _state(kf, name='a'):
    f = kf.filters[name]
    return f.x.copy(), f.P.copy()


# --- kf: malformed measurements --------------------------------------------------------------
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
    # d^2 = 5.9^2 / (1.5 + 1) = 13.92, just above the 99.9 % gate 13.82.
    ('outlier_just_beyond_gate', {'x': (5.9, 0.0)}, 'gate', 'outside gate'),
]


@pytest.mark.parametrize('fields, category, words',
                         [case[1:] for case in BAD_MEASUREMENTS],
                         ids=[case[0] for case in BAD_MEASUREMENTS])
def test_kf_rejects_bad_measurement_and_keeps_working(tight, fields, category, words):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            before = _state(bench.kf)
            published = len(bench.probe.estimates['a'])
            msg = h.measurement(**fields)
            status = bench.send(executor, msg)
            assert status['result'] == 'rejected' and status['category'] == category, status
            assert words in status['reason'], status
            assert (status['fused'], status['rejected'], status['negative']) == ('0', '1', '0')
            assert status['last_reason'] == status['reason']
            assert (status['stamp'], status['phase']) == (
                f'{msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}', 'filter')
            after = _state(bench.kf)
            np.testing.assert_array_equal(after[0], before[0])
            np.testing.assert_array_equal(after[1], before[1])
            assert float(status['trace']) == float(np.trace(before[1]))
            # Nothing was published for it; the node keeps working: a valid one is fused.
            assert len(bench.probe.estimates['a']) == published
            status = bench.send(executor, h.measurement())
            assert (status['result'], status['fused'], status['rejected']) == (
                'fused', '1', '1')
            assert h.wait_until(executor, bench.probe,
                                lambda: len(bench.probe.estimates['a']) == published + 1)
            assert float(status['trace']) < float(np.trace(before[1]))
            # The other target was never touched.
            np.testing.assert_array_equal(bench.kf.filters['b'].x, [30.0, 0.0])


def test_kf_rejects_a_measurement_without_a_pose(tight):
    """Zero stamp (no pose can be matched) or no pose near its stamp: 'pose', state kept."""
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            status = bench.send(executor, h.measurement(), pose=False)  # stamp zero
            assert (status['result'], status['category']) == ('rejected', 'pose'), status
            assert 'stamp is zero' in status['reason']
            stamp = bench.stamp()
            bench.publish_pose(executor, rig_pose('a', bench.stamp()))  # a later pose only
            status = bench.send(executor, h.measurement(stamp=stamp), pose=False)
            assert (status['result'], status['category']) == ('rejected', 'pose'), status
            assert 'no robot_pose within 0.001 s' in status['reason']
            np.testing.assert_array_equal(_state(bench.kf)[1], TIGHT_A)
            assert bench.send(executor, h.measurement())['result'] == 'fused'


def test_kf_rejects_stale_and_future_stamps(tight):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            kf = bench.kf
            t = h.now_stamp(kf, -100.0)
            assert bench.send(executor, h.measurement(stamp=t))['result'] == 'fused'
            fused_state = _state(kf)
            # Older than the last event (by 1 s, and by 1 ns): rejected, state kept.
            for older in (Time(sec=t.sec - 1, nanosec=t.nanosec),
                          Time(sec=t.sec, nanosec=t.nanosec - 1) if t.nanosec else
                          Time(sec=t.sec - 1, nanosec=999_999_999)):
                status = bench.send(executor, h.measurement(stamp=older))
                assert (status['result'], status['category']) == ('rejected', 'stamp')
                assert 'older than the last event' in status['reason'], status
                np.testing.assert_array_equal(_state(kf)[1], fused_state[1])
            # The same stamp again is the same picture (one pose per picture): a message the
            # kf processed before is skipped, with no status and nothing changed. (After a
            # restart, the transient-local topic delivers such messages again.)
            count = len(bench.statuses('a'))
            bench.pubs['a'].publish(h.measurement(stamp=t))
            h.spin_for(executor, bench.probe, 0.3)
            assert len(bench.statuses('a')) == count
            np.testing.assert_array_equal(_state(kf)[1], fused_state[1])
            assert kf.fused_counts['a'] == 1
            # Far in the future (60 s > max_future_s = 10 s): rejected; 5 s ahead is fine.
            status = bench.send(executor, h.measurement(stamp=h.now_stamp(kf, 60.0)))
            assert (status['result'], status['category']) == ('rejected', 'stamp')
            assert 'in the future' in status['reason'] and 'max_future_s = 10' in \
                status['reason']
            status = bench.send(executor, h.measurement(stamp=h.now_stamp(kf, 5.0)))
            assert status['result'] == 'fused', status
            # max_future_s may change at run time.
            assert kf.set_parameters([Parameter('max_future_s', value=1.0)])[0].successful
            status = bench.send(executor, h.measurement(stamp=h.now_stamp(kf, 7.0)))
            assert (status['result'], status['category']) == ('rejected', 'stamp')
            assert (status['fused'], status['rejected']) == ('2', '4')
            # Stamps are per target: b has fused nothing, so an old stamp is fine there.
            status = bench.send(executor, h.measurement(x=(30.0, 0.0), stamp=Time(sec=1)), 'b')
            assert status['result'] == 'fused', status


def test_kf_subscribes_only_the_mission_targets(tight):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight)
        stray = bench.probe.create_publisher(PoseWithCovarianceStamped,
                                             interface.measurement_topic('zz'),
                                             interface.MEASUREMENT_QOS)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            subscribed = {s.topic_name for s in bench.kf.subscriptions}
            assert {t for t in subscribed if t.startswith('/targets/')} == {
                f'/targets/{n}/{kind}' for n in h.NAMES
                for kind in ('measurement', 'miss', 'picture_pose')}
            assert '/robot_pose' in subscribed  # every measurement needs its rig pose
            # A measurement for a name the mission does not have reaches nobody.
            h.spin_for(executor, bench.probe, 0.2)
            assert stray.get_subscription_count() == 0
            before = {n: _state(bench.kf, n) for n in h.NAMES}
            stray.publish(h.measurement(stamp=bench.stamp()))
            h.spin_for(executor, bench.probe, 0.2)
            assert not bench.probe.named('kf')
            for n in h.NAMES:
                np.testing.assert_array_equal(_state(bench.kf, n)[1], before[n][1])


# --- kf: lock-out recovery -------------------------------------------------------------------
def test_kf_reinitialises_after_consecutive_gate_rejections(tight):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            far = {'x': (100.0, 0.0), 'cov': (1.0, 0.0, 0.0, 1.0)}
            # A valid measurement in between resets the count.
            for _ in range(3):
                assert bench.send(executor, h.measurement(**far))['category'] == 'gate'
            assert bench.send(executor, h.measurement())['result'] == 'fused'
            for _ in range(4):
                assert bench.send(executor, h.measurement(**far))['category'] == 'gate'
            published = len(bench.probe.estimates['a'])
            # The 5th in a row restarts the filter at the measurement, covariance 10 Q.
            status = bench.send(executor, h.measurement(**far))
            assert (status['result'], status['category']) == ('fused', 'reinitialised'), status
            assert 'consecutive gate rejections' in status['reason']
            assert status['rejected'] == '7'
            assert h.wait_until(executor, bench.probe,
                                lambda: len(bench.probe.estimates['a']) == published + 1)
            x, P = h.estimate_of(bench.probe.estimates['a'][-1])
            np.testing.assert_array_equal(x, [100.0, 0.0])
            np.testing.assert_array_equal(P, 10.0 * np.eye(2))
            # No longer locked out: the next measurement near there is fused normally.
            status = bench.send(executor, h.measurement(x=(100.5, 0.0)))
            assert (status['result'], status['category']) == ('fused', ''), status
            assert np.trace(bench.kf.filters['a'].P) < 20.0


def test_kf_without_recovery_stays_locked_out(tight):
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight, kf_params=[
            Parameter('max_consecutive_rejections', value=0)])
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            for k in range(8):
                status = bench.send(executor, h.measurement(x=(100.0, 0.0)))
                assert (status['category'], status['rejected']) == ('gate', str(k + 1))
            np.testing.assert_array_equal(bench.kf.filters['a'].x, [0.0, 0.0])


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
        # The planner's tries outlast the kf's 4 rejections: the 5th re-initialises.
        assert a.measurements >= 1 and a.nees <= CHI2_999
        assert np.linalg.norm(np.array(a.final_estimate) - [1.5, 1.5]) < 0.5
    else:
        assert a.measurements == 0
        np.testing.assert_array_equal(a.final_estimate, [0.0, 0.0])


# --- kf: a batch of bad measurements ---------------------------------------------------------
def test_kf_rejects_a_burst_of_bad_measurements_and_keeps_working(tight):
    """Six bad measurements back to back: six rejections in order, then a fusion."""
    with h.fresh_context() as ctx:
        bench = KfBench(ctx, tight)
        with h.spinning(ctx, bench.kf, bench.probe) as executor:
            bench.ready(executor)
            bad = [({'x': (NAN, 0.0)}, 'non_finite'), ({'cov': (1.0, 2.0, 2.0, 1.0)},
                                                       'covariance'),
                   ({'cov': (1.0, 0.0, 0.0, INF)}, 'non_finite'),
                   ({'cov': (1.0, 0.5, 0.0, 1.0)}, 'covariance'), ({'frame': 'odom'},
                                                                   'frame_id'),
                   ({'x': (1000.0, 0.0)}, 'gate')]
            stamp = bench.stamp()
            bench.publish_pose(executor, rig_pose('a', stamp))
            for fields, _ in bad:
                bench.pubs['a'].publish(h.measurement(stamp=stamp, **fields))
            assert h.wait_until(executor, bench.probe,
                                lambda: len(bench.probe.named('kf')) >= len(bad))
            for k, ((status, values), (_, category)) in enumerate(zip(bench.probe.named('kf'),
                                                                      bad)):
                assert status.level == DiagnosticStatus.WARN
                assert values['result'] == 'rejected' and values['category'] == category, values
                assert values['rejected'] == str(k + 1) and values['fused'] == '0'
                assert values['reason'] and values['last_reason'] == values['reason']
                assert float(values['trace']) == 3.0
            assert len(bench.probe.estimates['a']) == 1, 'a rejection must not publish'
            status = bench.send(executor, h.measurement(stamp=stamp), pose=False)
            assert (status['result'], status['fused'], status['rejected']) == ('fused', '1', '6')
            assert status['last_reason'].startswith('outside gate')
            assert bench.probe.named('kf')[-1][0].level == DiagnosticStatus.OK
