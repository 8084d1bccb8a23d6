"""
The stereo sensor node (``nodes/stereo_sensor_node.py``) failing during a mission.

With a 30 % (or total) dropout the in-process mission still completes and reports
honestly: a target is ``localized`` only if the filter fused a measurement of it. With the
sensor process killed (SIGKILL) and restarted mid-mission, the four nodes as console
scripts in a ROS domain of their own finish the mission, the restarted sensor measuring
and the filter fusing what it measured; a probe in a fresh rclpy Context follows the
diagnostics and estimates; waits are futures with deadlines; DDS stays on this host
(``conftest.py``).
"""

import signal

from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, stamp_to_seconds, status_values,
)
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
import mission_harness as h
import numpy as np
import pytest

pytestmark = pytest.mark.ros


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
