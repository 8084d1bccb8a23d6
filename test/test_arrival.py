"""When the planner counts the robot as arrived, or stalled (``nodes/arrival.py``): plain tests."""

import math

from activeloc_ros.nodes.arrival import ArrivalCheck, SETTLE_S, STILL_FRACTION
import numpy as np

TOL = 0.25  # Nav2's defaults
YAW_TOL = 0.25
STALL_S = 2.0
GOAL = (np.array([18.0, -0.01]), 0.0)


def _check(start=((-1.0, 3.0), 0.5), goal=GOAL, now=0.0):
    check = ArrivalCheck()
    check.start(goal[0], goal[1], (np.array(start[0]), start[1]), now)
    return check


def _pose(check, position, heading, now=0.0):
    check.pose(position, heading, now, TOL, YAW_TOL)


def test_a_pose_exactly_at_the_goal_arrives_at_once():
    check = _check()
    assert not check.arrived(TOL, YAW_TOL, 0.0)  # no pose since the goal
    _pose(check, GOAL[0], GOAL[1] + 1e-12)  # the heading back from a quaternion
    assert check.arrived(TOL, YAW_TOL, 0.0)


def test_a_pose_short_of_the_goal_waits_for_the_snap():
    check = _check()
    _pose(check, GOAL[0] - [0.2, 0.0], 0.0)  # robot_sim's last step but one
    assert not check.arrived(TOL, YAW_TOL, 0.0)
    _pose(check, GOAL[0], 0.0)
    assert check.arrived(TOL, YAW_TOL, 0.01)


def test_a_robot_standing_still_within_both_tolerances_arrives():
    check = _check()
    short = GOAL[0] + [0.15, -0.15]  # 0.21 m short, 0.2 rad off: inside Nav2's defaults
    _pose(check, short, 0.2)
    assert not check.arrived(TOL, YAW_TOL, 0.0)
    _pose(check, short, 0.2)  # the same pose again: it stopped there
    assert check.arrived(TOL, YAW_TOL, 0.02)


def test_a_robot_standing_still_outside_either_tolerance_has_not_arrived():
    for position, heading in [(GOAL[0] + [0.26, 0.0], 0.0), (GOAL[0], 0.26),
                              (GOAL[0], 0.26 - 2.0 * math.pi)]:
        check = _check()
        for k in range(3):
            _pose(check, position, heading, 0.1 * k)
        assert not check.within(TOL, YAW_TOL)
        assert not check.arrived(TOL, YAW_TOL, 100.0), (position, heading)
    # The yaw error wraps: 2 pi - 0.1 rad off is 0.1 rad off.
    check = _check()
    _pose(check, GOAL[0], 2.0 * math.pi - 0.1)
    assert check.within(TOL, YAW_TOL)


def test_a_stale_pose_next_to_a_short_hop_does_not_arrive():
    """The goal 1 mm from where the robot stands: its old pose, repeated, is not arrival."""
    old = (np.array([5.0, 5.0]), 1.0)
    check = _check(start=old, goal=(old[0] + [0.001, 0.0], 1.0))
    for _ in range(3):
        _pose(check, *old)
        assert not check.arrived(TOL, YAW_TOL, 0.1)
    assert check.arrived(TOL, YAW_TOL, 0.1 + SETTLE_S)  # a robot that never moves
    check = _check(start=old, goal=(old[0] + [0.001, 0.0], 1.0))
    _pose(check, old[0] + [0.001, 0.0], 1.0)
    assert check.arrived(TOL, YAW_TOL, 0.2)


def test_a_robot_at_the_goal_already_arrives_standing_still():
    here = (np.array([2.0, 1.0]), -math.pi / 3)
    check = _check(start=here, goal=here)
    _pose(check, *here)
    assert check.arrived(TOL, YAW_TOL, 0.0)


def test_a_jittering_pose_arrives_after_settling_and_far_poses_never():
    check = _check()
    rng = np.random.default_rng(0)
    _pose(check, GOAL[0] + rng.normal(0, 0.02, 2), 0.0)
    assert not check.arrived(TOL, YAW_TOL, 10.0)
    _pose(check, GOAL[0] + rng.normal(0, 0.02, 2), 0.0)
    assert not check.arrived(TOL, YAW_TOL, 10.0 + 0.5 * SETTLE_S)
    assert check.arrived(TOL, YAW_TOL, 10.0 + SETTLE_S)
    _pose(check, GOAL[0] + [1.0, 0.0], 0.0)  # out of the tolerance: the clock restarts
    assert not check.arrived(TOL, YAW_TOL, 20.0)
    _pose(check, GOAL[0] + [0.01, 0.0], 0.0)
    assert not check.arrived(TOL, YAW_TOL, 20.5)


def test_a_robot_stopped_outside_the_tolerance_stalls_after_stall_s():
    """Stalled = no move beyond STILL_FRACTION of the tolerances for STALL_S (a brute walk)."""
    check = _check(now=0.0)
    stop = GOAL[0] - [3.0, 0.0]
    t = 0.0
    for k in range(1, 11):  # driving 0.3 m per 0.1 s: never stalled
        t = 0.1 * k
        _pose(check, GOAL[0] - [6.0 - 0.3 * k, 0.0], 0.0, t)
        assert not check.stalled(TOL, YAW_TOL, STALL_S, t)
    rng = np.random.default_rng(1)
    stopped_at = t
    while t < stopped_at + STALL_S - 0.05:  # stopped, its pose jittering by < the fraction
        t += 0.05
        jitter = rng.uniform(-1.0, 1.0, 2) * STILL_FRACTION * TOL / 3.0
        _pose(check, stop + jitter, rng.uniform(-0.3, 0.3) * STILL_FRACTION * YAW_TOL, t)
        assert not check.stalled(TOL, YAW_TOL, STALL_S, t), t
    assert check.stalled(TOL, YAW_TOL, STALL_S, stopped_at + STALL_S + 1e-9)
    # Sending the goal again restarts the stall clock.
    check.start(GOAL[0], GOAL[1], (stop, 0.0), t)
    assert not check.stalled(TOL, YAW_TOL, STALL_S, t + STALL_S - 0.01)
    assert check.stalled(TOL, YAW_TOL, STALL_S, t + STALL_S + 1e-9)


def test_a_robot_within_the_tolerance_or_turning_in_place_does_not_stall():
    check = _check(now=0.0)
    _pose(check, GOAL[0] + [0.1, 0.0], 0.1, 0.0)  # within: arrival's business, not a stall
    assert not check.stalled(TOL, YAW_TOL, STALL_S, 100.0)
    check = _check(now=0.0)
    for k in range(40):  # at the goal position but turning towards its heading, slowly
        _pose(check, GOAL[0], 3.0 - 0.075 * k, 0.1 * k)
        assert not check.stalled(TOL, YAW_TOL, STALL_S, 0.1 * k), k
