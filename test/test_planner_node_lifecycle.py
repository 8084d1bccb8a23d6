"""
The planner as a managed node, with real pose inputs and an imperfect robot.

Lifecycle: a client node in another Context (real DDS) drives the planner through its
``planner/get_state`` and ``planner/change_state`` services while the four nodes spin in a
background thread: configure with a bad policy file fails with the reason and the node
keeps answering; inactive publishes nothing; deactivate cancels the goal with the robot's
pose and pauses; activate re-sends the goal and the mission completes; cleanup drops the
mission's endpoints, configure again works, shutdown ends it. Navigation: times are the
node clock's (``use_sim_time`` with ``/clock``), a stalled or aborted goal is sent again
up to ``max_goal_attempts`` and the picture then taken where the robot stands, the goal is
the base pose that puts the rig (``camera_mount``) at the view, each ``robot_pose_type``
gives the same decision, and a mission with aborted goals and short stops completes.
"""

import math
import pathlib

from activeloc_ros.mission.config import load_mission
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    make_diagnostic_array, make_status, pose2d_to_pose_stamped, pose_stamped_to_pose2d,
    seconds_to_stamp, stamp_to_nanoseconds,
)
from activeloc_ros.nodes.planner_node import PlannerNode
from activeloc_ros.nodes.pose_input import robot_pose_message
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.planners.search import SearchPlanner
from activeloc_ros.solver.policy_file import load_policy, PolicyFileError
from diagnostic_msgs.msg import DiagnosticStatus
import mission_harness as h
import numpy as np
from planner_bench import good_pose, PlannerBench
import pytest
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

pytestmark = pytest.mark.ros

NO_AUTOSTART = Parameter('autostart', value=False)
START = np.array(h.SMALL_MISSION['robot']['start'])


def _first_action(mission_path, policy, position):
    """Return the plain-Python planner's first action from rig centre `position`."""
    mission = load_mission(mission_path)
    planner = make_planner('dp', mission, policy)
    planner.search = SearchPlanner(mission, 'gaussian', 0.0)
    priors = [(t.prior_mean, t.prior_cov) for t in mission.targets]
    return planner.next_action(np.asarray(position, dtype=float), priors, [None, None])


def _goal_xy(msg):
    return np.array([msg.pose.position.x, msg.pose.position.y])


# --- lifecycle through the services ----------------------------------------------------------
def test_a_bad_policy_file_fails_configure_and_the_node_keeps_answering(tmp_path):
    mission_path = h.write_mission(tmp_path)
    good = pathlib.Path(h.write_policy(mission_path))
    bad = tmp_path / 'truncated.npz'
    bad.write_bytes(good.read_bytes()[:200])
    with pytest.raises(PolicyFileError) as info:  # what the node must say
        load_policy(str(bad), expected=load_mission(mission_path))
    with h.claimed_domain() as domain, h.fresh_context(domain) as ctx_node, \
            h.fresh_context(domain) as ctx_client:
        plan = PlannerNode(context=ctx_node, parameter_overrides=[
            Parameter('mission', value=mission_path), Parameter('policy_file', value=str(bad)),
            NO_AUTOSTART])
        probe = h.make_probe(ctx_client)
        with h.spinning_in_thread(ctx_node, plan), h.spinning(ctx_client, probe) as executor:
            assert h.lifecycle_get(executor, probe, '/planner') == 'unconfigured'
            for _ in range(2):  # it fails again, and keeps answering
                assert not h.lifecycle_change(executor, probe, '/planner', 'configure')
                assert h.lifecycle_get(executor, probe, '/planner') == 'unconfigured'
            assert plan.configure_error == str(info.value)
            assert h.wait_until(executor, probe, lambda: [
                s for s, v in probe.named('planner') if s.level == DiagnosticStatus.ERROR
                and v['reason'] == str(info.value) and v['lifecycle'] == 'unconfigured'])
            assert not h.lifecycle_change(executor, probe, '/planner', 'activate')
            assert h.lifecycle_change(executor, probe, '/planner', 'shutdown')
            assert h.lifecycle_get(executor, probe, '/planner') == 'finalized'


def test_deactivate_pauses_activate_resumes_cleanup_and_configure_again(small):
    mission_path, policy = small
    with h.claimed_domain() as domain, h.fresh_context(domain) as ctx_nodes, \
            h.fresh_context(domain) as ctx_client:
        # A robot at 2 m/s of real time: the first view is 8 m away, 4 s of driving.
        nodes = h.build_nodes(ctx_nodes, mission_path, policy, seed=1, time_scale=1.0,
                              planner_params=[NO_AUTOSTART])
        robot, _, _, plan = nodes
        probe = h.make_probe(ctx_client)
        observed = []
        probe.create_subscription(String, interface.OBSERVE_TARGET_TOPIC,
                                  lambda msg: observed.append(msg.data),
                                  interface.OBSERVE_TARGET_QOS)
        with h.spinning_in_thread(ctx_nodes, *nodes), \
                h.spinning(ctx_client, probe) as executor:

            def change(transition, label):
                assert h.lifecycle_change(executor, probe, '/planner', transition), transition
                assert h.lifecycle_get(executor, probe, '/planner') == label

            def planner_writers(topic):
                return [i for i in probe.get_publishers_info_by_topic(topic)
                        if i.node_name == 'planner']

            assert h.lifecycle_get(executor, probe, '/planner') == 'unconfigured'
            change('configure', 'inactive')
            assert h.wait_until(executor, probe, lambda: probe.poses)
            h.spin_for(executor, probe, 0.5)
            assert not probe.goals and not observed, 'an inactive planner commanded'
            change('activate', 'active')
            assert h.wait_until(executor, probe, lambda: probe.goals)
            first = _goal_xy(probe.goals[0])
            assert h.wait_until(executor, probe, lambda: not np.array_equal(
                _goal_xy(probe.poses[-1]), START))  # it drives
            change('deactivate', 'inactive')
            assert h.wait_until(executor, probe, lambda: len(probe.goals) == 2)
            cancel = _goal_xy(probe.goals[1])
            # The cancel goal is a robot pose the planner received, bit for bit.
            assert any(np.array_equal(cancel, _goal_xy(p)) for p in probe.poses)
            assert np.linalg.norm(cancel - first) > 4.0
            assert plan.state == 'driving' and not observed
            h.spin_for(executor, probe, 0.6)
            assert len(probe.goals) == 2 and not observed, 'a paused planner commanded'
            np.testing.assert_array_equal(_goal_xy(probe.poses[-1]), cancel)  # it stopped
            robot.set_parameters([Parameter('time_scale', value=1000.0)])
            change('activate', 'active')
            assert h.wait_until(executor, probe, lambda: len(probe.goals) >= 3)
            np.testing.assert_array_equal(_goal_xy(probe.goals[2]), first)  # re-sent
            assert h.wait_until(executor, probe, plan.done.done, timeout=30.0)
            assert all(t.status != 'failed' for t in plan.planner.targets), \
                plan.planner.targets
            assert plan.path[0].tolist() == first.tolist()
            change('deactivate', 'inactive')
            change('cleanup', 'unconfigured')
            assert plan.run is None and plan.planner is None
            assert h.wait_until(executor, probe, lambda: not planner_writers('/goal_pose')
                                and not planner_writers('/planner/markers'))
            change('configure', 'inactive')
            assert plan.state == 'waiting' and not plan.path
            assert h.wait_until(executor, probe, lambda: planner_writers('/goal_pose'))
            change('shutdown', 'finalized')
            assert plan.run is None


# --- times on the node clock -----------------------------------------------------------------
def test_with_use_sim_time_the_observe_timeout_counts_clock_time(small):
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, *small, planner_params=[
            Parameter('use_sim_time', value=True), Parameter('observe_timeout_s', value=0.5)])
        clock_pub = bench.probe.create_publisher(Clock, '/clock', 10)
        sim = {'t': 100.0}
        bench.probe.create_timer(0.01, lambda: clock_pub.publish(
            Clock(clock=seconds_to_stamp(sim['t']))))
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            assert h.wait_until(executor, bench.probe, lambda: math.isclose(
                bench.planner.get_clock().now().nanoseconds * 1e-9, 100.0))
            bench.pose = good_pose()
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            position, yaw = pose_stamped_to_pose2d(bench.probe.goals[0])
            bench.pose = pose2d_to_pose_stamped(position, yaw, None, 'map')
            assert h.wait_until(executor, bench.probe, lambda: bench.observed)
            h.spin_for(executor, bench.probe, 1.5)  # three timeouts of wall time: no outcome
            assert bench.planner.outcomes == []
            sim['t'] = 100.4
            h.spin_for(executor, bench.probe, 0.3)
            assert bench.planner.outcomes == []
            sim['t'] = 100.6  # now 0.5 s of /clock time have passed: no answer, ask again
            assert h.wait_until(executor, bench.probe, lambda: len(bench.observed) == 2)
            assert bench.planner.outcomes == []
            sim['t'] = 101.2  # the second request timed out: the third and last
            assert h.wait_until(executor, bench.probe, lambda: len(bench.observed) == 3)
            h.spin_for(executor, bench.probe, 0.3)
            assert bench.planner.outcomes == []
            sim['t'] = 101.8  # the last timed out too: a miss
            assert h.wait_until(executor, bench.probe, lambda: bench.planner.outcomes)
            assert bench.planner.outcomes == [False]
            assert len(bench.observed) == 3


# --- goals given up --------------------------------------------------------------------------
def test_a_robot_that_never_moves_gets_the_goal_again_then_is_observed_where_it_stands(small):
    mission_path, policy = small
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, mission_path, policy, planner_params=[
            Parameter('goal_stall_s', value=0.2), Parameter('max_goal_attempts', value=3)])
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            sent = bench.planner.get_clock().now().nanoseconds * 1e-9
            assert h.wait_until(executor, bench.probe, lambda: bench.observed)
            took = bench.planner.get_clock().now().nanoseconds * 1e-9 - sent
            assert len(bench.probe.goals) == 3
            for msg in bench.probe.goals[1:]:  # the same goal each time
                assert _goal_xy(msg).tolist() == _goal_xy(bench.probe.goals[0]).tolist()
            assert took >= 3 * 0.2  # three stalls of goal_stall_s each
            # The picture is taken, and recorded, where the robot stands.
            np.testing.assert_array_equal(bench.planner.path, [START])
            assert bench.planner.state == 'observing'


def test_a_goal_aborted_event_sends_the_goal_again_at_once(small):
    mission_path, policy = small
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, mission_path, policy, planner_params=[
            Parameter('goal_stall_s', value=600.0), Parameter('max_goal_attempts', value=2)])
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = good_pose()
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            goal = _goal_xy(bench.probe.goals[0])

            def abort(offset_s):
                """Publish robot_sim's goal_aborted stamped `offset_s` after the goal was sent."""
                sent = stamp_to_nanoseconds(bench.probe.goals[-1].header.stamp) * 1e-9
                bench.status_pub.publish(make_diagnostic_array([make_status(
                    'robot_sim', DiagnosticStatus.WARN, 'goal aborted',
                    [('event', 'goal_aborted'), ('x', goal[0] - 3.0), ('y', goal[1])])],
                    seconds_to_stamp(sent + offset_s)))

            abort(-0.01)  # published before the goal was sent: another goal's
            h.spin_for(executor, bench.probe, 0.3)
            assert len(bench.probe.goals) == 1
            abort(0.01)
            assert h.wait_until(executor, bench.probe, lambda: len(bench.probe.goals) == 2)
            assert _goal_xy(bench.probe.goals[1]).tolist() == goal.tolist()
            assert not bench.observed
            abort(0.01)  # after the last send: observe from here
            assert h.wait_until(executor, bench.probe, lambda: bench.observed)
            assert len(bench.probe.goals) == 2


# --- rig and base poses ----------------------------------------------------------------------
@pytest.mark.parametrize('pose_type', sorted(interface.ROBOT_POSE_TYPES))
def test_the_goal_is_the_base_pose_that_puts_the_rig_at_the_view(small, pose_type):
    """The decision from the rig centre, the goal its base pose: by hand, every pose type."""
    mission_path, policy = small
    mount = [0.4, -0.15, 0.3]
    base_yaw = 0.7
    c, s = math.cos(base_yaw), math.sin(base_yaw)
    centre = START + [c * mount[0] - s * mount[1], s * mount[0] + c * mount[1]]
    want = _first_action(mission_path, policy, centre)
    with h.fresh_context() as ctx:
        bench = PlannerBench(ctx, mission_path, policy, pose_type=pose_type, planner_params=[
            Parameter('camera_mount', value=mount)])
        with h.spinning(ctx, bench.planner, bench.probe) as executor:
            bench.pose = robot_pose_message(pose_type, START, base_yaw, 0.01 * np.eye(3))
            bench.send_priors()
            assert h.wait_until(executor, bench.probe, lambda: bench.probe.goals)
            np.testing.assert_array_equal(bench.planner.pose.centre, centre)
            position, yaw = pose_stamped_to_pose2d(bench.probe.goals[0])
            # The rig of the base goal is the view: c = p + Rz(yaw) m_xy, h = yaw + m_yaw.
            assert math.isclose(yaw + mount[2], want.heading, abs_tol=1e-9)
            c, s = math.cos(yaw), math.sin(yaw)
            rig = position + [c * mount[0] - s * mount[1], s * mount[0] + c * mount[1]]
            np.testing.assert_allclose(rig, want.position, rtol=0, atol=1e-9)
            # Arrival is judged on the base pose: the rig at the view is not enough.
            bench.pose = robot_pose_message(pose_type, want.position, want.heading)
            h.spin_for(executor, bench.probe, 0.3)
            assert not bench.observed
            bench.pose = robot_pose_message(pose_type, position, yaw)
            assert h.wait_until(executor, bench.probe, lambda: bench.observed)
            np.testing.assert_allclose(bench.planner.path[0], want.position, rtol=0,
                                       atol=1e-9)


# --- an imperfect robot ----------------------------------------------------------------------
def test_missions_complete_with_aborted_goals_and_short_stops(small):
    """abort_probability 0.1, stop_short_m 0.25 (robot_sim's draws seeded): all complete."""
    mission_path, policy = small
    mission = load_mission(mission_path)
    events, off_view = [], 0
    for seed in range(4):
        robot_params = [Parameter('stop_short_m', value=0.25),
                        Parameter('abort_probability', value=0.1),
                        Parameter('seed', value=seed)]
        with h.fresh_context() as ctx:
            nodes = h.build_nodes(ctx, mission_path, policy, seed=seed,
                                  robot_params=robot_params,
                                  planner_params=[Parameter('goal_stall_s', value=0.3)])
            robot, _, kf, plan = nodes
            probe = h.make_probe(ctx)
            with h.spinning(ctx, *nodes, probe) as executor:
                assert robot.get_parameter('abort_probability').value == 0.1
                executor.spin_until_future_complete(plan.done, timeout_sec=60.0)
                assert plan.done.done(), (seed, plan.planner.targets)
                assert h.wait_until(executor, probe, probe.complete)
                events += [v['event'] for _, v in probe.named('robot_sim')]
                result = h.mission_result(mission, nodes, seed=seed)
            for target in result.targets:
                assert target.status == 'localized', (seed, target)
                assert kf.fused_counts[target.name] == target.measurements
            goals = [np.array([g.pose.position.x, g.pose.position.y]) for g in probe.goals]
            off_view += sum(not any(np.array_equal(p, g) for g in goals) for p in plan.path)
    # The robot was imperfect: goals were aborted, and pictures taken short of their view.
    assert events.count('goal_aborted') >= 1, events
    assert off_view >= 1


def test_a_missing_mission_file_fails_configure_with_its_name(tmp_path):
    with h.fresh_context() as ctx:
        plan = PlannerNode(context=ctx, parameter_overrides=[
            Parameter('mission', value=str(tmp_path / 'no/such/mission.yaml'))])
        try:
            assert h.lifecycle_label(plan) == 'unconfigured' and plan.run is None
            assert 'no/such/mission.yaml: file does not exist' in plan.configure_error
        finally:
            plan.destroy_node()
