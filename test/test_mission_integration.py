"""
Integration tests of the four real nodes.

* every topic of the README's interface table, with all four nodes running, seen through the rclpy
  graph API (the calls ``ros2 topic info -v`` makes) with its type, reliability and
  durability;
* the small two-target mission to completion in-process (four nodes, one executor), every
  final error inside the 99.9 % ellipse of its final covariance; over 20 seeds (true
  positions drawn from the priors) the final NEES exactly the direct loop's and
  chi2(2)-distributed, and over 1000 seeds of the direct loop the mean NEES within the
  chi-square 95 % band;
* the small mission on each robot_pose type (PoseStamped, Odometry,
  PoseWithCovarianceStamped) with the rig mounted off the base and a noisy pose: it
  completes, inside the 99.9 % ellipses, every goal the base pose of a decided view;
* the same mission with the four nodes as four processes started from their console
  scripts, talking over DDS: exactly the in-process run (goals, outcomes, counters, final
  estimates, H).

Each test has a fresh Context; waits are futures with deadlines. DDS stays on this host
(``conftest.py``).
"""

import math
import signal

from activeloc_ros.direct_loop import run_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, pose_stamped_to_pose2d,
)
from activeloc_ros.planners.registry import make_planner
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from scipy import stats

pytestmark = pytest.mark.ros

CHI2_999 = float(stats.chi2.ppf(0.999, 2))
N_SEEDS = 20  # through the nodes, in-process
N_SEEDS_DIRECT = 1000  # through the direct loop

RELIABLE = ReliabilityPolicy.RELIABLE
VOLATILE, LATCHED = DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL
KEPT = 'kept'  # transient local with depth 10: the publisher keeps the last ten
POSE = 'geometry_msgs/msg/PoseStamped'
POSE_COV = 'geometry_msgs/msg/PoseWithCovarianceStamped'
DIAG = 'diagnostic_msgs/msg/DiagnosticArray'
CLOUD = 'sensor_msgs/msg/PointCloud2'

# The README's interface table: topic, endpoint kind, node, type, reliability, durability.
DESIGN_TOPICS = [
    ('/robot_pose', 'pub', 'robot_sim', POSE, RELIABLE, VOLATILE),
    ('/robot_pose', 'sub', 'planner', POSE, RELIABLE, VOLATILE),
    ('/robot_pose', 'sub', 'stereo_sensor', POSE, RELIABLE, VOLATILE),
    ('/robot_pose', 'sub', 'kf', POSE, RELIABLE, VOLATILE),
    ('/sim/true_pose', 'pub', 'robot_sim', POSE, RELIABLE, VOLATILE),
    ('/sim/true_pose', 'sub', 'stereo_sensor', POSE, RELIABLE, VOLATILE),
    ('/kf/status', 'pub', 'kf', DIAG, RELIABLE, LATCHED),
    ('/kf/status', 'sub', 'planner', DIAG, RELIABLE, LATCHED),
    ('/goal_pose', 'pub', 'planner', POSE, RELIABLE, LATCHED),
    ('/goal_pose', 'sub', 'robot_sim', POSE, RELIABLE, LATCHED),
    ('/observe_target', 'pub', 'planner', 'std_msgs/msg/String', RELIABLE, VOLATILE),
    ('/observe_target', 'sub', 'stereo_sensor', 'std_msgs/msg/String', RELIABLE, VOLATILE),
    ('/planner/path', 'pub', 'planner', 'nav_msgs/msg/Path', RELIABLE, LATCHED),
    ('/planner/markers', 'pub', 'planner', 'visualization_msgs/msg/MarkerArray', RELIABLE,
     LATCHED),
    ('/diagnostics', 'sub', 'planner', DIAG, RELIABLE, VOLATILE),
    ('/robot_sim/plan', 'pub', 'robot_sim', 'nav_msgs/msg/Path', RELIABLE, LATCHED),
] + [
    ('/map', 'sub', node, 'nav_msgs/msg/OccupancyGrid', RELIABLE, LATCHED)
    for node in ('planner', 'stereo_sensor', 'kf', 'robot_sim')
] + [
    ('/diagnostics', 'pub', node, DIAG, RELIABLE, VOLATILE)
    for node in ('planner', 'stereo_sensor', 'kf', 'robot_sim')
] + [
    row for name in h.NAMES for row in (
        (f'/targets/{name}/measurement', 'pub', 'stereo_sensor', POSE_COV, RELIABLE, KEPT),
        (f'/targets/{name}/measurement', 'sub', 'kf', POSE_COV, RELIABLE, KEPT),
        (f'/targets/{name}/picture_pose', 'pub', 'stereo_sensor', POSE_COV, RELIABLE, KEPT),
        (f'/targets/{name}/picture_pose', 'sub', 'kf', POSE_COV, RELIABLE, KEPT),
        (f'/targets/{name}/estimate', 'pub', 'kf', POSE_COV, RELIABLE, LATCHED),
        (f'/targets/{name}/estimate', 'sub', 'planner', POSE_COV, RELIABLE, LATCHED),
        (f'/targets/{name}/miss', 'pub', 'stereo_sensor', POSE, RELIABLE, KEPT),
        (f'/targets/{name}/miss', 'sub', 'kf', POSE, RELIABLE, KEPT),
        (f'/targets/{name}/belief', 'pub', 'kf', CLOUD, RELIABLE, LATCHED),
        (f'/targets/{name}/belief', 'sub', 'planner', CLOUD, RELIABLE, LATCHED))
]


def _prior(mission, name):
    return next(t for t in mission.targets if t.name == name)


# --- 1. topic introspection -------------------------------------------------------------
def test_every_design_topic_with_type_and_qos(tmp_path):
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    with h.fresh_context() as ctx:
        # The planner loads its policy file, as started by `ros2 run`; the robot is slow,
        # so the mission is still running while the graph is read.
        nodes = h.build_nodes(ctx, mission_path, None, time_scale=0.1, planner_params=[
            Parameter('policy_file', value=policy_path)])
        from rclpy.node import Node
        probe = Node('graph_probe', context=ctx)
        with h.spinning(ctx, *nodes, probe) as executor:
            found = {}

            def endpoints(topic, kind):
                query = (probe.get_publishers_info_by_topic if kind == 'pub'
                         else probe.get_subscriptions_info_by_topic)
                return {info.node_name: info for info in query(topic)}

            def all_discovered():
                for topic, kind, node, *_ in DESIGN_TOPICS:
                    found[topic, kind] = endpoints(topic, kind)
                if not all(node in found[topic, kind] for topic, kind, node, *_ in
                           DESIGN_TOPICS):
                    return False
                types = dict(probe.get_topic_names_and_types())
                return all(topic in types for topic, *_ in DESIGN_TOPICS)

            assert h.wait_until(executor, probe, all_discovered), [
                (topic, kind, node) for topic, kind, node, *_ in DESIGN_TOPICS
                if node not in found.get((topic, kind), {})]
            types = dict(probe.get_topic_names_and_types())
            for topic, kind, node, type_name, reliability, durability in DESIGN_TOPICS:
                info = found[topic, kind][node]
                where = f'{kind} {topic} of {node}'
                assert types[topic] == [type_name], where
                assert info.topic_type == type_name, where
                assert info.node_namespace == '/', where
                assert info.qos_profile.reliability == reliability, where
                assert info.qos_profile.durability == (
                    LATCHED if durability == KEPT else durability), where
            # The latched topics keep exactly the last message: depth 1 on the publisher
            # (discovery does not carry the depth; read it from the nodes themselves).
            own = {(node.get_name(), p.topic_name): p.qos_profile.depth
                   for node in nodes for p in node.publishers}
            for topic, kind, node, _, _, durability in DESIGN_TOPICS:
                if kind == 'pub' and durability in (LATCHED, KEPT):
                    assert own[node, topic] == (1 if durability == LATCHED else 10), topic
            # Nothing the design does not list is published by the four nodes, apart from
            # the standard /rosout and /parameter_events.
            design = {topic for topic, *_ in DESIGN_TOPICS}
            design |= {'/rosout', '/parameter_events'}
            extra = {topic for node in nodes for topic in
                     (p.topic_name for p in node.publishers)} - design
            assert not extra, extra


# --- 2. in-process mission ----------------------------------------------------------------
def test_small_mission_completes_inside_the_999_ellipse(tmp_path):
    mission_path = h.write_mission(tmp_path)
    mission, policy = h.mission_and_policy(mission_path)
    with h.fresh_context() as ctx:
        nodes = h.build_nodes(ctx, mission_path, policy, seed=3)
        probe = h.make_probe(ctx)
        robot, sensor, kf, plan = nodes
        with h.spinning(ctx, *nodes, probe) as executor:
            executor.spin_until_future_complete(plan.done, timeout_sec=30.0)
            assert plan.done.done(), 'mission did not complete within 30 s'
            assert h.wait_until(executor, probe, probe.complete), probe.planner_states()[-3:]
            result = h.mission_result(mission, nodes, seed=3)
            assert result.completed
            final = [v for v in probe.planner_states() if v['state'] == 'complete'][-1]
            assert final['failed'] == ''
            assert int(final['measurements']) == sum(t.measurements for t in result.targets)
            for target in result.targets:
                prior = _prior(mission, target.name)
                assert target.status == 'localized', target
                assert target.measurements >= 1
                assert kf.fused_counts[target.name] == target.measurements
                assert target.trace < 0.5 * np.trace(prior.prior_cov)
                assert target.nees <= CHI2_999, (target.name, target.nees, CHI2_999)
                # The latched estimate on the topic is the filter's final state.
                assert h.wait_until(executor, probe, lambda: np.allclose(
                    h.estimate_of(probe.estimates[target.name][-1])[0],
                    target.final_estimate, rtol=0, atol=1e-12))
                x, P = h.estimate_of(probe.estimates[target.name][-1])
                np.testing.assert_array_equal(x, kf.filters[target.name].x)
                np.testing.assert_array_equal(P, kf.filters[target.name].P)
            # The planner stopped commanding: the last goal is the last observation's.
            assert probe.goals
            np.testing.assert_array_equal(
                [probe.goals[-1].pose.position.x, probe.goals[-1].pose.position.y],
                plan.path[-1])


def test_mean_nees_over_1000_seeds_is_inside_the_chi2_band(tmp_path):
    """
    The nodes' final estimates are consistent: mean NEES inside the chi2 95 % band.

    The mean of the 40 final NEES values of seeds 0..19 is 2.63 against a band edge of
    2.67: a z = +2.0 draw, not a bias. Over 2000 seeds (the direct loop, which the nodes
    reproduce) the mean is 2.017 +- 0.033, per target 2.02 and 2.01, the variance 4.25
    (chi2(2): 4), the largest of 4000 values 17.1 (expected 16.6) and a KS test against
    chi2(2) gives p = 0.99: unbiased, and the band of the mean of n chi2(2) values,
    chi2(2n) / n, is the right one. At 40 values that band is wide (+-0.6) and a fixed
    seed set lands anywhere in it; so the 20 seeds run through the four nodes in-process
    are checked to give exactly the direct loop's NEES and for their shape (KS against
    chi2(2), p = 0.43 here), and the mean is taken over 1000 seeds of the direct loop
    (2 ms each): 2.033 in [1.913, 2.089] (standard error 0.046; at 20 seeds it was 0.33
    with a margin of 0.04), so an overconfidence of 3 % (or an underconfidence of 6 %)
    fails it.
    """
    mission_path = h.write_mission(tmp_path)
    mission, policy = h.mission_and_policy(mission_path)  # the truths do not enter it
    direct = {}
    for seed in range(N_SEEDS_DIRECT):
        # True positions drawn from the priors for each seed (the NEES assumption), noise
        # streams from the same seed.
        truths = [t['true_position'] for t in h.mission_dict(seed)['targets']]
        result = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                             truths=truths)
        assert result.completed, seed
        direct[seed] = [t.nees for t in result.targets]
    values = []
    for seed in range(N_SEEDS):
        seed_path = h.write_mission(tmp_path, seed=seed, name=f'seed{seed}.yaml')
        _, seed_policy = h.mission_and_policy(seed_path)
        result, decisions, fused = h.run_in_process(seed_path, seed_policy, seed=seed)
        assert result.completed, seed
        for target, want in zip(result.targets, direct[seed]):
            assert target.status == 'localized', (seed, target)
            assert fused[target.name] == target.measurements, (seed, target)
            assert target.nees == pytest.approx(want, rel=1e-9), (seed, target)
            values.append(target.nees)
    assert len(values) == N_SEEDS * len(h.NAMES)
    assert stats.kstest(values, 'chi2', args=(2,)).pvalue > 0.05, sorted(values)
    values = [v for seed in sorted(direct) for v in direct[seed]]
    worst = sorted(zip(values, [s for s in sorted(direct) for _ in h.NAMES]))[-3:]
    n = len(values)
    low, high = h.chi2_band(n)
    mean = float(np.mean(values))
    assert low <= mean <= high, (
        f'mean NEES {mean:.3f} over {n} final estimates outside the chi2(2) 95 % band '
        f'[{low:.3f}, {high:.3f}]; largest (NEES, seed) {worst}')


# --- 3. four processes over DDS ------------------------------------------------------------
@pytest.mark.parametrize('pose_type', sorted(interface.ROBOT_POSE_TYPES))
def test_every_robot_pose_type_with_a_mount_and_pose_noise(tmp_path, pose_type):
    """
    Every node on one robot_pose type, the rig mounted off the base, the pose noisy.

    The robot publishes `pose_type` with white pose noise and declares it (for PoseStamped,
    the nodes are told it by pose_stddev); the mission completes, every target localized
    inside its 99.9 % ellipse (the pose noise is in the covariances), and the planner's
    goals are base poses: each puts the rig (mount applied) at a view of the policy's grid.
    """
    from activeloc_ros.estimation.rig_pose import rig_from_base
    mission_path = h.write_mission(tmp_path, seed=4)
    mission, policy = h.mission_and_policy(mission_path)
    mount = [0.3, -0.1, 0.2]
    stddev = [0.02, 0.02, 0.004]
    common = [Parameter('robot_pose_type', value=pose_type)]
    nodes_params = common + [Parameter('camera_mount', value=mount)]
    if pose_type == 'PoseStamped':
        nodes_params.append(Parameter('pose_stddev', value=stddev))
    robot = common + [Parameter('pose_noise_stddev', value=stddev), Parameter('seed', value=4)]
    with h.fresh_context() as ctx:
        nodes = h.build_nodes(ctx, mission_path, policy, seed=4, robot_params=robot,
                              sensor_params=nodes_params, kf_params=nodes_params,
                              planner_params=nodes_params)
        probe = h.make_probe(ctx, pose_type=pose_type)
        plan = nodes[3]
        actions = []
        decide = plan.planner.next_action

        def recorded(*args, **kwargs):
            action = decide(*args, **kwargs)
            if action is not None:
                actions.append(action)
            return action
        plan.planner.next_action = recorded
        with h.spinning(ctx, *nodes, probe) as executor:
            executor.spin_until_future_complete(plan.done, timeout_sec=60.0)
            assert plan.done.done(), plan.state
            kf = nodes[2]
            for target in mission.targets:
                belief = kf.filters[target.name]
                assert h.nees(belief.x, belief.P, target.true_position) < CHI2_999, target.name
                assert kf.fused_counts[target.name] >= 1
            # Each goal is the base pose that puts the rig at the view decided.
            assert h.wait_until(executor, probe, lambda: len(probe.goals) >= 1)
            rigs = [rig_from_base(*pose_stamped_to_pose2d(g), mount) for g in probe.goals]
            for action in actions:
                assert any(np.linalg.norm(c - action.position) < 1e-9 and
                           abs(math.remainder(h_ - action.heading, 2 * math.pi)) < 1e-9
                           for c, h_ in rigs), action


def test_mission_with_four_node_processes_over_dds(tmp_path):
    """
    The four console scripts over DDS reproduce the in-process run exactly.

    Why they once differed (2 runs in 5 with the filter started last): the planner starts
    the mission as soon as it has the filter's latched estimates, which can be before the
    sensor's measurement publisher has matched the filter's subscription; the first
    measurement then reached nobody (volatile QoS), the planner waited observe_timeout_s
    (5 s), counted a miss and re-planned from a smaller ring. So the robot starts last:
    the planner cannot decide without a robot pose, and by the time robot_sim runs, every
    link between the other three (and the probe) has had a process start-up to match. No
    measurement is then lost, and the same seed, policy and request sequence give the same
    noise draws, decisions and estimates as the in-process run, bit for bit (doubles cross
    DDS unchanged): nothing is left to compare with bounds.
    """
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    mission, policy = h.mission_and_policy(mission_path)
    expected, expected_decisions, expected_fused = h.run_in_process(mission_path, policy,
                                                                    seed=5)
    assert expected.completed
    common = {'mission': mission_path}
    for attempt in range(3):
        with h.claimed_domain() as domain, h.children() as procs, \
                h.fresh_context(domain_id=domain) as ctx:
            probe = h.make_probe(ctx)
            pose_pub = probe.create_publisher(PoseStamped, interface.ROBOT_POSE_TOPIC,
                                              interface.ROBOT_POSE_QOS)
            with h.spinning(ctx, probe) as executor:
                for script, params in [('stereo_sensor_node', dict(common, seed=5)),
                                       ('kf_node', dict(common, seed=5)),
                                       ('planner_node', dict(common, policy_file=policy_path))]:
                    procs.append(h.Child(script, h.ros_args(**params), domain, tmp_path))
                # The filter runs (its latched priors reach the probe); planner and sensor
                # answer a robot_pose in the wrong frame (planner/input, stereo_sensor/input), so
                # their diagnostics reach the probe; the probe's goal_pose and diagnostics
                # readers have matched the planner's and all three nodes' writers. Without a
                # robot pose nothing moves yet.
                bad_pose = pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'odom')
                readers = {sub.topic_name: sub for sub in probe.subscriptions}

                def ready():
                    pose_pub.publish(bad_pose)
                    return bool(probe.named('planner/input') and probe.named('stereo_sensor/input')
                                and all(probe.estimates[n] for n in h.NAMES)
                                and readers['/goal_pose'].get_publisher_count() >= 1
                                and readers['/diagnostics'].get_publisher_count() >= 3)

                assert h.wait_until(executor, probe, ready, timeout=30.0, period=0.1), \
                    [(c.tag, c.process.poll(), c.stderr()[-500:]) for c in procs]
                assert not probe.goals, 'the planner must wait for a robot pose'
                procs.append(h.Child('robot_sim_node', h.ros_args(
                    **common, time_scale=1000.0, publish_rate_hz=100.0), domain, tmp_path))
                assert h.wait_until(executor, probe, probe.complete, timeout=60.0), (
                    probe.planner_states()[-3:], [(c.tag, c.stderr()[-800:]) for c in procs])
                final = [v for v in probe.planner_states() if v['state'] == 'complete'][-1]

                # A late-joining subscriber gets each latched estimate: the final one.
                late = {}
                from rclpy.node import Node
                reader = Node('late_reader', context=ctx)
                executor.add_node(reader)
                try:
                    for name in h.NAMES:
                        reader.create_subscription(
                            PoseWithCovarianceStamped, interface.estimate_topic(name),
                            lambda msg, name=name: late.setdefault(name, msg),
                            interface.ESTIMATE_QOS)
                    assert h.wait_until(executor, reader, lambda: len(late) == len(h.NAMES))
                finally:
                    executor.remove_node(reader)
                    reader.destroy_node()
                sensor = [v for _, v in probe.named('stereo_sensor')]

            codes = {c.tag: c.stop(signal.SIGINT) for c in procs}
        assert codes == dict.fromkeys(codes, 0), {c.tag: c.stderr()[-1500:] for c in procs}
        for child in procs:
            assert 'Traceback' not in child.stderr(), (child.tag, child.stderr())
        # The kf matches every measurement to the robot_pose of its stamp. If its robot_pose
        # reader matched robot_sim's writer only after the pose of the first picture (seen
        # about once in 5 runs), that measurement is refused (category pose), the planner
        # re-plans, and the run is not the in-process one: start the processes again.
        lost = [v for _, v in probe.named('kf')
                if v['result'] == 'rejected' and v['category'] == 'pose']
        if not lost:
            break
        print(f'attempt {attempt}: the kf lost a measurement to discovery: {lost}')
    else:
        raise AssertionError(f'the kf lost a measurement to discovery in 3 runs: {lost}')

    # The same mission as in-process: counters, every goal, every observation's outcome.
    assert final['failed'] == ''
    assert int(final['decisions']) == expected_decisions
    assert int(final['measurements']) == sum(expected_fused.values()) == sum(
        t.measurements for t in expected.targets)
    assert int(final['misses']) == sum(t.misses for t in expected.targets) == 0
    goals = [pose_stamped_to_pose2d(g)[0].tolist() for g in probe.goals]
    assert goals == expected.path[1:], (goals, expected.path[1:])
    # Every observation was a hit, as many per target as in-process, a (nearer the start)
    # first, then b. ('no robot pose' errors while robot_sim starts are repeated by the
    # planner and draw no noise.)
    observed = [(v['target'], v['result']) for v in sensor
                if (v['result'], v['reason']) != ('error', 'no robot pose')]
    assert observed == [(t.name, 'hit') for t in expected.targets
                        for _ in range(t.measurements)], observed
    # Final estimates bit for bit, and H recomputed from what the processes published.
    traces = []
    for target in expected.targets:
        x, P = h.estimate_of(late[target.name])
        np.testing.assert_array_equal(x, target.final_estimate)
        np.testing.assert_array_equal(P, target.covariance)
        prior = _prior(mission, target.name)
        assert np.trace(P) < 0.5 * np.trace(prior.prior_cov), target.name
        assert h.nees(x, P, prior.true_position) <= CHI2_999, target.name
        traces.append(float(np.trace(P)))
    points = np.array([mission.robot.start] + goals)
    distance = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
    rho = mission.planner.rho
    H = (1.0 - rho) * sum(np.sqrt(traces)) + rho * distance
    assert H == pytest.approx(expected.objective_H, rel=1e-12, abs=0.0)
