"""
The stereo sensor node (``nodes/stereo_sensor_node.py``): misses, and failing in a mission.

Every picture that measures nothing publishes its rig pose on ``targets/<name>/miss``
(before the ``miss`` status); a hit or a refused observation publishes none. With a 30 %
(or total) dropout the in-process mission still completes and reports honestly: a target
is ``localized`` only if the filter fused a measurement of it. With the
sensor process killed (SIGKILL) and restarted mid-mission, the four nodes as console
scripts in a ROS domain of their own finish the mission, the restarted sensor measuring
and the filter fusing what it measured; a probe in a fresh rclpy Context follows the
diagnostics and estimates; waits are futures with deadlines; DDS stays on this host
(``conftest.py``).
"""

import math
import signal

from activeloc_ros.estimation.stereo import heading_towards
from activeloc_ros.estimation.target_belief import belief_seed, TargetBelief
from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, pose_stamped_to_pose2d, seconds_to_stamp, stamp_to_seconds,
    status_values,
)
from activeloc_ros.nodes.stereo_sensor_node import StereoSensorNode
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_msgs.msg import String

pytestmark = pytest.mark.ros


@pytest.mark.parametrize('noise', ['gaussian', 'pixel'])
def test_every_picture_that_measures_nothing_publishes_its_rig_pose(small_mission, noise):
    """Not visible, dropout: a miss message each; a hit and the errors publish none."""
    truth_a = np.array(h.SMALL_MISSION['targets'][0]['true_position'])
    with h.fresh_context() as ctx:
        sensor = StereoSensorNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=small_mission), Parameter('noise_mode', value=noise),
            Parameter('fresh_pose_timeout_s', value=0.05)])
        probe = h.make_probe(ctx, latched_goal=False)
        misses = {name: [] for name in h.NAMES}
        for name in h.NAMES:
            probe.create_subscription(PoseStamped, interface.miss_topic(name),
                                      misses[name].append, interface.MISS_QOS)
        measurements = []
        probe.create_subscription(h.PoseWithCovarianceStamped, interface.measurement_topic('a'),
                                  measurements.append, interface.MEASUREMENT_QOS)
        pose_pub = probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                          interface.ROBOT_POSE_QOS)
        observe_pub = probe.create_publisher(String, interface.OBSERVE_TARGET_TOPIC,
                                             interface.OBSERVE_TARGET_QOS)
        with h.spinning(ctx, sensor, probe) as executor:
            assert h.wait_until(executor, probe, lambda: observe_pub.get_subscription_count()
                                and pose_pub.get_subscription_count())

            def results():
                return [v for _, v in probe.named('stereo_sensor')]

            def observe(name, count):
                observe_pub.publish(String(data=name))
                assert h.wait_until(executor, probe, lambda: len(results()) >= count)
                return results()[-1]

            # No pose yet: an error, no picture, no miss.
            assert observe('a', 1)['reason'] == 'no robot pose'
            # Facing away from a (not visible), then facing it from 8 m (a hit), then an
            # unknown name (an error).
            away = pose2d_to_pose_stamped([-8.0, 0.0], math.pi, seconds_to_stamp(5.25), 'map')
            away.pose.orientation.z *= 3.0  # not normalised: the miss keeps it as it came
            away.pose.orientation.w *= 3.0
            pose_pub.publish(away)
            h.spin_for(executor, probe, 0.1)
            status = observe('a', 2)
            assert (status['result'], status['reason']) == ('miss', 'not visible'), status
            assert h.wait_until(executor, probe, lambda: misses['a'])
            [miss] = misses['a']
            assert miss.header.frame_id == 'map' and miss.header.stamp == away.header.stamp
            assert float(status['stamp']) == stamp_to_seconds(miss.header.stamp)
            assert (miss.pose.position.x, miss.pose.position.y) == (-8.0, 0.0)
            assert miss.pose.orientation == away.pose.orientation
            assert pose_stamped_to_pose2d(miss)[1] == pose_stamped_to_pose2d(away)[1]
            facing = pose2d_to_pose_stamped([-8.0, 0.0], heading_towards([-8.0, 0.0], truth_a),
                                            seconds_to_stamp(6.5), 'map')
            pose_pub.publish(facing)
            h.spin_for(executor, probe, 0.1)
            status = observe('a', 3)
            assert status['result'] == 'hit', status
            assert observe('zz', 4)['reason'] == 'unknown target'
            # Dropout 1: visible, but nothing measured.
            assert sensor.set_parameters([Parameter('dropout', value=1.0)])[0].successful
            status = observe('a', 5)
            assert (status['result'], status['reason']) == ('miss', 'dropout'), status
            assert h.wait_until(executor, probe, lambda: len(misses['a']) == 2)
            assert misses['a'][1].header.stamp == facing.header.stamp
            h.spin_for(executor, probe, 0.2)
            assert len(misses['a']) == 2 and not misses['b'] and len(measurements) == 1


@pytest.mark.parametrize('dropout, seeds', [(0.3, range(5)), (1.0, [0])])
def test_sensor_dropout_mission_completes_and_reports_honestly(small, dropout, seeds):
    mission_path, policy = small
    mission = load_mission(mission_path)
    statuses = []
    for seed in seeds:
        result, _, fused = h.run_in_process(mission_path, policy, seed=seed, dropout=dropout)
        assert result.completed, seed
        for i, target in enumerate(result.targets):
            statuses.append(target.status)
            assert target.status in ('localized', 'failed', 'unobserved'), target
            prior = mission.targets[i]
            if target.status == 'localized':
                assert target.measurements >= 1 and fused[target.name] >= 1, target
                assert target.trace < np.trace(prior.prior_cov)
            if target.measurements == 0:
                assert target.status != 'localized'
            if dropout == 1.0:
                # Nothing is ever measured, so a miss says nothing (p_d = 0): the belief is
                # still the prior's samples, and after the first miss the search gives the
                # target up (no view could detect it).
                assert target.misses >= 1 and 'searched out' in target.reason, target
                prior_belief = TargetBelief(prior.prior_mean, prior.prior_cov, mission.sensor,
                                            'gaussian', seed=belief_seed(seed, i),
                                            dropout=1.0)
                np.testing.assert_allclose(target.final_estimate, prior_belief.x, rtol=0,
                                           atol=1e-12)  # the weights renormalised
    if dropout == 1.0:
        assert statuses == ['failed'] * len(h.NAMES)
    else:
        assert 'localized' in statuses


# Finding, documented but not fixed: across processes nothing makes the planner wait until
# the sensor's measurement publisher has matched the filter's subscription: it starts the
# mission once it has the filter's latched estimates and a robot pose. A measurement
# published before that match reaches nobody (volatile QoS); the planner then waits
# ``observe_timeout_s`` and counts a miss (seen in 2 runs of 5 with the filter process
# started last). test_mission_integration therefore starts robot_sim last, and then
# requires the processes to reproduce the in-process run exactly. (The sensor takes each
# picture from the first robot_pose after the request, so it no longer measures from an
# older pose than the one the planner saw.)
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
