"""
The robot simulator node (``nodes/robot_sim_node.py``): goals, pose types, noise, navigation.

A goal in another frame or with a non-finite position is rejected with a reason on
``diagnostics`` and the robot holds the last valid goal. robot_pose is published as each of
the three pose types and parses back (``pose_input.parse_robot_pose``) to the true pose and
the declared covariance; with pose noise the offsets robot_pose - sim/true_pose (paired by
stamp) have the mean and covariance of the bias plus the white noise (chi-square bounds);
the bias drawn per run is N(0, diag(s^2)) over seeds and constant within a run; stop_short
and abort_probability end or abort goals on the segment of the drive, reproducibly for one
seed. The nodes and a recorder run in a fresh rclpy Context on one executor; waits are
futures with deadlines (no sleeps); DDS stays on this host (``conftest.py``). Its topics,
QoS and parameters: ``test_node_interface.py``.
"""

import math

from activeloc_ros.estimation.rig_pose import NO_MOUNT
from activeloc_ros.nodes import interface
from activeloc_ros.nodes.conversions import (
    pose2d_to_pose_stamped, pose_stamped_to_pose2d, stamp_to_seconds, status_values,
)
from activeloc_ros.nodes.pose_input import parse_robot_pose
from activeloc_ros.nodes.robot_sim_node import RobotSimNode
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
import mission_harness as h
import numpy as np
import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from scipy import stats

pytestmark = pytest.mark.ros

LEVEL = 0.999  # confidence of every statistical bound below
FALLBACK_STDDEV = [9.0, 8.0, 0.7]  # what parse_robot_pose uses where a message has none


def _topic(ns, name):
    return f'{ns}/{name}' if ns else name


class Recorder(Node):
    """Test node: records robot_pose, sim/true_pose and robot_sim statuses; sends goals."""

    def __init__(self, ctx, pose_type='PoseStamped', namespaces=('',)):
        super().__init__('recorder', context=ctx)
        self.poses = {ns: [] for ns in namespaces}
        self.truths = {ns: [] for ns in namespaces}
        self.statuses = {ns: [] for ns in namespaces}
        self.goal_pubs = {}
        for ns in namespaces:
            self.create_subscription(interface.ROBOT_POSE_TYPES[pose_type],
                                     _topic(ns, interface.ROBOT_POSE_TOPIC),
                                     self.poses[ns].append, interface.ROBOT_POSE_QOS)
            self.create_subscription(PoseStamped, _topic(ns, interface.TRUE_POSE_TOPIC),
                                     self.truths[ns].append, interface.TRUE_POSE_QOS)
            self.create_subscription(DiagnosticArray, _topic(ns, interface.DIAGNOSTICS_TOPIC),
                                     lambda msg, ns=ns: self.statuses[ns].extend(msg.status),
                                     interface.DIAGNOSTICS_QOS)
            self.goal_pubs[ns] = self.create_publisher(
                PoseStamped, _topic(ns, interface.GOAL_POSE_TOPIC), interface.GOAL_POSE_QOS)

    def events(self, ns=''):
        """Return the robot_sim statuses of `ns` as (level, values dict) pairs."""
        return [(s.level, status_values(s)) for s in self.statuses[ns] if s.name == 'robot_sim']

    def pairs(self, ns=''):
        """Return [(robot_pose, true pose)] of equal stamps (every robot_pose has one)."""
        truths = {(t.header.stamp.sec, t.header.stamp.nanosec): t for t in self.truths[ns]}
        return [(m, truths[(m.header.stamp.sec, m.header.stamp.nanosec)])
                for m in self.poses[ns]
                if (m.header.stamp.sec, m.header.stamp.nanosec) in truths]

    def send(self, ns, position, yaw):
        self.goal_pubs[ns].publish(pose2d_to_pose_stamped(position, yaw, None, 'map'))


def _robot(context, mission, ns=None, **params):
    overrides = [Parameter('mission', value=mission)]
    overrides += [Parameter(k, value=v) for k, v in params.items()]
    return RobotSimNode(context=context, namespace=ns, parameter_overrides=overrides)


def _offsets(pairs):
    """Return (n, 3) robot_pose - true pose over (x, y, yaw), yaw wrapped to [-pi, pi)."""
    out = []
    for msg, truth in pairs:
        pose = parse_robot_pose(msg, NO_MOUNT, FALLBACK_STDDEV)
        t_xy, t_yaw = pose_stamped_to_pose2d(truth)
        d_yaw = (pose.yaw - t_yaw + math.pi) % (2.0 * math.pi) - math.pi
        out.append([*(pose.position - t_xy), d_yaw])
    return np.array(out)


def _pose_of(values):
    return np.array([float(values['x']), float(values['y'])]), float(values['yaw'])


# --- goals ---------------------------------------------------------------------------------
def test_robot_sim_rejects_bad_goals_and_keeps_the_old_one(context, basic_mission, basic_probe):
    robot = RobotSimNode(context=context, parameter_overrides=[
        Parameter('mission', value=basic_mission), Parameter('time_scale', value=1000.0),
        Parameter('publish_rate_hz', value=50.0)])
    probe = basic_probe(context)
    with h.spinning(context, robot, probe) as executor:
        goal = np.array([4.0, -3.0])
        probe.goal_pub.publish(pose2d_to_pose_stamped(goal, 0.5, None, 'map'))

        def events():
            return [v for _, v in probe.named('robot_sim')]

        assert probe.wait_until(executor, lambda: len(events()) >= 2)
        assert [e['event'] for e in events()] == ['goal_accepted', 'goal_reached']
        # goal_pose keeps only the latest goal (depth 1): send one at a time.
        probe.goal_pub.publish(pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'odom'))
        assert probe.wait_until(executor, lambda: len(events()) >= 3)
        non_finite = pose2d_to_pose_stamped([0.0, 0.0], 0.0, None, 'map')
        non_finite.pose.position.x = float('nan')
        probe.goal_pub.publish(non_finite)
        assert probe.wait_until(executor, lambda: len(events()) >= 4)
        rejected = events()[2:]
        assert [e['event'] for e in rejected] == ['goal_rejected', 'goal_rejected']
        assert 'odom' in rejected[0]['reason'] and rejected[0]['frame_id'] == 'odom'
        assert 'position.x must be finite' in rejected[1]['reason']
        count = len(probe.poses)
        assert probe.wait_until(executor, lambda: len(probe.poses) >= count + 3)
        for msg in probe.poses[count:]:
            position, yaw = pose_stamped_to_pose2d(msg)
            np.testing.assert_array_equal(position, goal)
            assert math.isclose(yaw, 0.5, rel_tol=1e-12)
            assert msg.header.frame_id == 'map'


# --- pose types ----------------------------------------------------------------------------
@pytest.mark.parametrize('pose_type', sorted(interface.ROBOT_POSE_TYPES))
def test_each_pose_type_parses_back_to_the_truth_and_declared_covariance(
        context, basic_mission, pose_type):
    declared = [0.3, 0.2, 0.05]
    robot = _robot(context, basic_mission, robot_pose_type=pose_type, publish_rate_hz=100.0,
                   time_scale=1000.0, declared_pose_stddev=declared)
    recorder = Recorder(context, pose_type)
    with h.spinning(context, robot, recorder) as executor:
        # A goal first, so the poses compared are not only the start pose.
        recorder.send('', [4.0, -3.0], 0.5)
        assert h.wait_until(executor, recorder, lambda: any(
            v['event'] == 'goal_reached' for _, v in recorder.events()))
        assert h.wait_until(executor, recorder, lambda: len(recorder.pairs()) >= 5)
        pairs = recorder.pairs()
        # The truth is published just before the robot_pose of its stamp: each has its pair.
        assert len(pairs) >= len(recorder.poses['']) - 1
        moved = False
        for msg, truth in pairs:
            assert type(msg) is interface.ROBOT_POSE_TYPES[pose_type]
            assert msg.header.frame_id == truth.header.frame_id == 'map'
            pose = parse_robot_pose(msg, NO_MOUNT, FALLBACK_STDDEV)
            t_xy, t_yaw = pose_stamped_to_pose2d(truth)
            # No noise: the truth bit for bit.
            np.testing.assert_array_equal(pose.position, t_xy)
            assert pose.yaw == t_yaw
            moved = moved or not np.array_equal(t_xy, [10.0, 0.0])
            expected = FALLBACK_STDDEV if pose_type == 'PoseStamped' else declared
            np.testing.assert_allclose(pose.cov, np.diag(np.square(expected)), rtol=1e-12,
                                       atol=0.0)
            if pose_type == 'Odometry':
                assert msg.child_frame_id == 'base_link'
        assert moved


def test_odometry_twist_is_the_commanded_velocity_in_the_base_frame(context, basic_mission):
    # Real time (time_scale 1) so the speed can be checked against the stamps.
    robot = _robot(context, basic_mission, robot_pose_type='Odometry', publish_rate_hz=50.0,
                   time_scale=1.0)
    recorder = Recorder(context, 'Odometry')
    speed = robot.get_parameter('max_speed_mps').value
    with h.spinning(context, robot, recorder) as executor:
        assert h.wait_until(executor, recorder, lambda: len(recorder.pairs()) >= 2)
        at_rest = recorder.pairs()
        recorder.send('', [10.0, 100.0], 0.0)  # north, far: still driving at the end
        assert h.wait_until(executor, recorder, lambda: any(
            v['event'] == 'goal_accepted' for _, v in recorder.events()))
        count = len(recorder.poses[''])
        assert h.wait_until(executor, recorder, lambda: len(recorder.poses['']) >= count + 25)
        driving = recorder.pairs()[-20:]
    for msg, _ in at_rest:
        assert msg.twist.twist.linear.x == 0.0
    for msg, truth in driving:
        twist = msg.twist.twist
        assert math.isclose(twist.linear.x, speed, rel_tol=1e-12)
        assert (twist.linear.y, twist.linear.z, twist.angular.z) == (0.0, 0.0, 0.0)
    # Independently: the true displacement over the stamps, expressed in the base frame.
    (_, first), (_, last) = driving[0], driving[-1]
    p0, _ = pose_stamped_to_pose2d(first)
    p1, yaw = pose_stamped_to_pose2d(last)
    elapsed = stamp_to_seconds(last.header.stamp) - stamp_to_seconds(first.header.stamp)
    c, s = math.cos(yaw), math.sin(yaw)
    forward, left = np.array([[c, s], [-s, c]]) @ (p1 - p0) / elapsed  # R(yaw)^T v
    assert abs(forward - speed) < 0.1 * speed, forward
    assert abs(left) < 1e-9


# --- pose noise ----------------------------------------------------------------------------
def test_white_noise_and_bias_have_the_stated_mean_and_covariance(context, basic_mission):
    s = np.array([0.2, 0.1, 0.03])
    bias = np.array([0.5, -0.3, 0.02])
    n = 400
    robot = _robot(context, basic_mission, robot_pose_type='PoseWithCovarianceStamped',
                   publish_rate_hz=500.0, time_scale=1000.0, seed=11,
                   pose_noise_stddev=s.tolist(), pose_bias=bias.tolist())
    recorder = Recorder(context, 'PoseWithCovarianceStamped')
    with h.spinning(context, robot, recorder) as executor:
        recorder.send('', [4.0, -3.0], 0.5)  # the truth moves during the sample
        assert h.wait_until(executor, recorder, lambda: len(recorder.pairs()) >= n)
        pairs = recorder.pairs()[:n]
    d = _offsets(pairs)
    # declared_pose_stddev defaults to pose_noise_stddev
    cov = parse_robot_pose(pairs[0][0], NO_MOUNT, FALLBACK_STDDEV).cov
    np.testing.assert_allclose(cov, np.diag(s ** 2), rtol=1e-12, atol=0.0)
    # Mean: n (m - b)^T diag(s^2)^-1 (m - b) ~ chi2(3).
    m = d.mean(axis=0)
    mean_chi2 = n * float(np.sum(((m - bias) / s) ** 2))
    assert mean_chi2 < stats.chi2.ppf(LEVEL, 3), (m, bias)
    # Variances: (n - 1) S_ii / s_i^2 ~ chi2(n - 1), two-sided.
    S = np.cov(d, rowvar=False)
    low, high = stats.chi2.ppf([(1 - LEVEL) / 2, (1 + LEVEL) / 2], n - 1)
    for i in range(3):
        assert low < (n - 1) * S[i, i] / s[i] ** 2 < high, (i, S[i, i], s[i] ** 2)
    # Independent components and white in time: Fisher z of each correlation ~ N(0, 1).
    z_bound = stats.norm.ppf((1 + LEVEL) / 2)
    r = np.corrcoef(d, rowvar=False)
    for i, j in ((0, 1), (0, 2), (1, 2)):
        assert abs(np.arctanh(r[i, j])) * math.sqrt(n - 3) < z_bound, (i, j, r[i, j])
    for i in range(3):
        lag1 = np.corrcoef(d[:-1, i], d[1:, i])[0, 1]
        assert abs(np.arctanh(lag1)) * math.sqrt(n - 4) < z_bound, (i, lag1)


def test_bias_is_drawn_once_per_run_from_its_stddev_with_the_seed(context, basic_mission):
    sb = np.array([0.5, 0.4, 0.05])
    seeds = list(range(10))
    explicit = np.array([1.0, -2.0, 0.1])
    names = [f'/r{seed}' for seed in seeds] + ['/again', '/explicit']
    robots = [_robot(context, basic_mission, ns=ns, seed=seed, pose_bias_stddev=sb.tolist(),
                     publish_rate_hz=100.0)
              for ns, seed in zip(names, seeds)]
    # seed 3 again; and seed 3 with an explicit bias on top
    robots.append(_robot(context, basic_mission, ns='/again', seed=3,
                         pose_bias_stddev=sb.tolist(), publish_rate_hz=100.0))
    robots.append(_robot(context, basic_mission, ns='/explicit', seed=3,
                         pose_bias_stddev=sb.tolist(), pose_bias=explicit.tolist(),
                         publish_rate_hz=100.0))
    recorder = Recorder(context, namespaces=names)
    with h.spinning(context, *robots, recorder) as executor:
        assert h.wait_until(executor, recorder, lambda: all(
            len(recorder.pairs(ns)) >= 4 for ns in names))
        offsets = {ns: _offsets(recorder.pairs(ns)) for ns in names}
    for ns, d in offsets.items():  # constant within a run (no white noise)
        np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), rtol=0.0, atol=1e-12,
                                   err_msg=ns)
    B = np.array([offsets[f'/r{seed}'][0] for seed in seeds])
    # sum over seeds of b^T diag(sb^2)^-1 b ~ chi2(3 * seeds), two-sided
    total = float(np.sum((B / sb) ** 2))
    low, high = stats.chi2.ppf([(1 - LEVEL) / 2, (1 + LEVEL) / 2], 3 * len(seeds))
    assert low < total < high, (total, B)
    assert len({tuple(b) for b in B}) == len(seeds)  # every seed its own bias
    np.testing.assert_allclose(offsets['/again'][0], B[3], rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(offsets['/explicit'][0], B[3] + explicit, rtol=0.0, atol=1e-12)


# --- imperfect navigation ------------------------------------------------------------------
def _drive(executor, recorder, ns, goals, event_count=0):
    """Send `goals` [(xy, yaw)] one at a time; return the final event of each (level, values)."""
    finals = []
    for xy, yaw in goals:
        recorder.send(ns, xy, yaw)
        event_count += 2  # accepted, then reached or aborted
        assert h.wait_until(executor, recorder,
                            lambda: len(recorder.events(ns)) >= event_count), (xy, yaw)
        accepted, final = recorder.events(ns)[event_count - 2:event_count]
        assert accepted[1]['event'] == 'goal_accepted'
        np.testing.assert_array_equal(_pose_of(accepted[1])[0], xy)
        finals.append(final)
    return finals


def _goals_from(start, distances, seed):
    """Return goals [(xy, yaw)] at `distances` from the previous goal, in random directions."""
    rng = np.random.default_rng(seed)
    goals, at = [], np.asarray(start, dtype=float)
    for distance in distances:
        angle = rng.uniform(-math.pi, math.pi)
        at = at + distance * np.array([math.cos(angle), math.sin(angle)])
        goals.append((at.copy(), float(rng.uniform(-math.pi, math.pi))))
    return goals


def test_stop_short_ends_on_the_drive_within_stop_short_of_the_goal(context, basic_mission):
    s_max = 1.5
    robot = _robot(context, basic_mission, stop_short_m=s_max, time_scale=1000.0,
                   publish_rate_hz=100.0, seed=4)
    recorder = Recorder(context)
    distances = [0.6 if k % 5 == 4 else 4.0 for k in range(30)]  # some closer than s_max
    with h.spinning(context, robot, recorder) as executor:
        finals = _drive(executor, recorder, '', _goals_from([10.0, 0.0], distances, 1))
        reached_xy, _ = _pose_of(finals[-1][1])
        # The robot stays where it reported: its true pose is the reached one.
        count = len(recorder.truths[''])
        assert h.wait_until(executor, recorder, lambda: len(recorder.truths['']) >= count + 2)
        np.testing.assert_array_equal(pose_stamped_to_pose2d(recorder.truths[''][-1])[0],
                                      reached_xy)
    at = np.array([10.0, 0.0])
    shorts = []
    goals = _goals_from([10.0, 0.0], distances, 1)
    for (goal, goal_yaw), (level, values) in zip(goals, finals):
        assert (level, values['event']) == (DiagnosticStatus.OK, 'goal_reached')
        xy, yaw = _pose_of(values)
        D = float(np.linalg.norm(goal - at))
        short, along = float(np.linalg.norm(goal - xy)), float(np.linalg.norm(xy - at))
        assert math.isclose(along + short, D, abs_tol=1e-9)  # on the segment, never past
        assert 0.0 <= short <= s_max + 1e-12
        assert math.isclose(yaw, goal_yaw, abs_tol=1e-12)  # (the goal went by quaternion)
        if D > s_max:
            shorts.append(short / s_max)
        at = xy
    assert any(s > 0.0 for s in shorts)
    # The distances short are uniform on [0, stop_short_m].
    assert stats.kstest(shorts, 'uniform').pvalue > 1 - LEVEL, shorts


def test_abort_probability_one_always_aborts_and_zero_never(context, basic_mission):
    robot = _robot(context, basic_mission, abort_probability=1.0, time_scale=1000.0,
                   publish_rate_hz=100.0)
    recorder = Recorder(context)
    goals = _goals_from([10.0, 0.0], [5.0] * 10, 2)
    with h.spinning(context, robot, recorder) as executor:
        aborted = _drive(executor, recorder, '', goals)
        # The same goal again is a new goal: accepted and (p = 1) aborted again.
        again = _drive(executor, recorder, '', goals[-1:], event_count=20)
        at_abort = _pose_of(again[0][1])[0]
        count = len(recorder.truths[''])
        assert h.wait_until(executor, recorder, lambda: len(recorder.truths['']) >= count + 2)
        np.testing.assert_array_equal(pose_stamped_to_pose2d(recorder.truths[''][-1])[0],
                                      at_abort)  # it stopped there
        assert robot.set_parameters([Parameter('abort_probability', value=0.0)])[0].successful
        reached = _drive(executor, recorder, '', goals, event_count=22)
    at = np.array([10.0, 0.0])
    for (goal, _), (level, values) in zip(goals + goals[-1:], aborted + again):
        assert (level, values['event']) == (DiagnosticStatus.WARN, 'goal_aborted')
        assert 'abort_probability' in values['reason']
        xy, yaw = _pose_of(values)
        D = float(np.linalg.norm(goal - at))
        along, short = float(np.linalg.norm(xy - at)), float(np.linalg.norm(goal - xy))
        assert math.isclose(along + short, D, abs_tol=1e-9) and short > 0.0
        if along > 1e-9:  # stopped facing the direction of travel
            direction = goal - at
            assert math.isclose(yaw, math.atan2(direction[1], direction[0]), abs_tol=1e-12)
        at = xy
    for (goal, goal_yaw), (level, values) in zip(goals, reached):
        assert (level, values['event']) == (DiagnosticStatus.OK, 'goal_reached')
        xy, yaw = _pose_of(values)
        np.testing.assert_array_equal(xy, goal)
        assert math.isclose(yaw, goal_yaw, abs_tol=1e-12)


def test_navigation_draws_are_reproducible_and_abort_at_the_stated_rate(
        context, basic_mission):
    p, n = 0.4, 40
    names = ['/a', '/b', '/c']
    robots = [_robot(context, basic_mission, ns=ns, seed=seed, abort_probability=p,
                     stop_short_m=1.0, time_scale=1000.0, publish_rate_hz=100.0)
              for ns, seed in zip(names, [5, 5, 6])]
    recorder = Recorder(context, namespaces=names)
    goals = _goals_from([10.0, 0.0], [3.0] * n, 3)
    with h.spinning(context, *robots, recorder) as executor:
        finals = {ns: [] for ns in names}
        for k, goal in enumerate(goals):
            for ns in names:
                recorder.send(ns, *goal)
            assert h.wait_until(executor, recorder, lambda: all(
                len(recorder.events(ns)) >= 2 * (k + 1) for ns in names)), k
        for ns in names:
            finals[ns] = [(v['event'], v['x'], v['y'], v['yaw'])
                          for _, v in recorder.events(ns)[1::2]]
    # One seed, the same goals: the same outcomes, bit for bit; another seed differs.
    assert finals['/a'] == finals['/b']
    assert finals['/a'] != finals['/c']
    for ns in ('/a', '/c'):
        aborts = sum(e == 'goal_aborted' for e, *_ in finals[ns])
        low, high = stats.binom.ppf([(1 - LEVEL) / 2, (1 + LEVEL) / 2], n, p)
        assert low <= aborts <= high, (ns, aborts)


# --- parameters ----------------------------------------------------------------------------
def test_bad_list_and_navigation_parameters_are_refused(context, basic_mission, refused):
    robot = _robot(context, basic_mission)
    nan, inf = float('nan'), float('inf')
    for name in ('pose_noise_stddev', 'declared_pose_stddev'):
        for value in ([0.1, 0.1], [0.1, 0.1, 0.1, 0.1], [nan, 0.0, 0.0], [0.0, inf, 0.0],
                      [-0.1, 0.0, 0.0]):
            reason = refused(robot, name, value).reason
            assert f'parameter {name} must be 3 finite numbers >= 0 [x, y, yaw]' in reason
    for value in ([nan, 0.0, 0.0], [1.0, 2.0], [0.0, 0.0, -inf]):
        reason = refused(robot, 'pose_bias', value).reason
        assert 'parameter pose_bias must be 3 finite numbers [x, y, yaw]' in reason
    for name, value in [('stop_short_m', -0.1), ('stop_short_m', nan),
                        ('abort_probability', 1.5), ('abort_probability', -0.1)]:
        assert name in refused(robot, name, value).reason
    for name, value in [('pose_bias_stddev', [0.1, 0.1, 0.1]), ('seed', 3),
                        ('robot_pose_type', 'Odometry')]:
        assert 'read-only' in refused(robot, name, value).reason, name
    # Valid changes go through (a bias may be negative).
    for name, value in [('pose_bias', [-1.0, 2.0, -0.1]), ('pose_noise_stddev', [0.1, 0.1, 0.01]),
                        ('declared_pose_stddev', [0.2, 0.2, 0.02]), ('stop_short_m', 0.25),
                        ('abort_probability', 0.1)]:
        assert robot.set_parameters([Parameter(name, value=value)])[0].successful, name
    robot.destroy_node()
    # Bad initial values: the node is not built, and the error names the parameter.
    for name, value in [('pose_bias_stddev', [-1.0, 0.0, 0.0]),
                        ('pose_noise_stddev', [0.1, nan, 0.0]),
                        ('pose_bias', [0.0, 0.0]), ('robot_pose_type', 'Twist')]:
        with pytest.raises(InvalidParameterValueException, match=name):
            _robot(context, basic_mission, **{name: value})


# --- state file ----------------------------------------------------------------------------
def test_a_restarted_robot_goes_on_from_its_state_file(context, basic_mission, tmp_path):
    """Destroyed mid-drive, a robot with the same state_file starts where it was saved."""
    from activeloc_ros.mission.config import load_mission
    from activeloc_ros.persistence import read_state
    mission = load_mission(basic_mission)
    start = np.asarray(mission.robot.start, dtype=float)
    state_file = str(tmp_path / 'robot.state.json')
    goal = start + np.array([30.0, 0.0])
    robot = _robot(context, basic_mission, time_scale=2.0, publish_rate_hz=50.0,
                   state_file=state_file)
    recorder = Recorder(context)
    goal_msg = pose2d_to_pose_stamped(goal, 0.0, h.now_stamp(recorder), 'map')
    with h.spinning(context, recorder) as executor:
        executor.add_node(robot)
        recorder.goal_pubs[''].publish(goal_msg)
        assert h.wait_until(executor, recorder, lambda: len(recorder.truths['']) > 30)
        executor.remove_node(robot)
        robot.destroy_node()  # as a kill would leave it: the file holds the last save
    saved = read_state(state_file, 'robot_sim', mission.sha256)
    stamp = goal_msg.header.stamp
    assert saved['drive'] is not None and saved['goal_stamp'] == [stamp.sec, stamp.nanosec]
    saved_xy = np.array(saved['position'])
    assert 0.5 < np.linalg.norm(saved_xy - start) < 30.0

    again = _robot(context, basic_mission, time_scale=1000.0, publish_rate_hz=50.0,
                   state_file=state_file)
    with h.spinning(context, again) as executor:
        recorder = Recorder(context)
        executor.add_node(recorder)
        assert h.wait_until(executor, recorder, lambda: recorder.truths[''])
        first = pose_stamped_to_pose2d(recorder.truths[''][0])[0]
        # On the segment from where it was saved to the goal: not back at the start.
        assert np.linalg.norm(first - start) >= np.linalg.norm(saved_xy - start) - 1e-9
        # The latched goal again (same stamp) is the drive restored, not a new goal.
        recorder.goal_pubs[''].publish(goal_msg)
        assert h.wait_until(executor, recorder, lambda: any(
            v['event'] == 'goal_reached' for _, v in recorder.events()))
        assert not any(v['event'] == 'goal_accepted' for _, v in recorder.events())
        reached = [v for _, v in recorder.events() if v['event'] == 'goal_reached'][0]
        np.testing.assert_array_equal(_pose_of(reached)[0], goal)
        executor.remove_node(recorder)
        recorder.destroy_node()


def test_a_corrupt_robot_state_file_is_refused_and_the_robot_starts_fresh(
        context, basic_mission, tmp_path):
    state_file = tmp_path / 'robot.state.json'
    state_file.write_text('not json', encoding='utf-8')
    robot = _robot(context, basic_mission, state_file=str(state_file))
    recorder = Recorder(context)
    with h.spinning(context, robot, recorder) as executor:
        assert h.wait_until(executor, recorder, lambda: recorder.truths[''])
        from activeloc_ros.mission.config import load_mission
        start = load_mission(basic_mission).robot.start
        np.testing.assert_array_equal(pose_stamped_to_pose2d(recorder.truths[''][0])[0],
                                      start)
