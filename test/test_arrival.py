"""When the planner counts the robot as arrived (``nodes/arrival.py``): plain tests."""

import math

from activeloc_ros.nodes.arrival import ArrivalCheck, SETTLE_S
import numpy as np

TOL = 0.05
GOAL = (np.array([18.0, -0.01]), 0.0)


def _check(start=((-1.0, 3.0), 0.5), goal=GOAL):
    check = ArrivalCheck()
    check.start(goal[0], goal[1], (np.array(start[0]), start[1]))
    return check


def test_a_pose_exactly_at_the_goal_arrives_at_once():
    check = _check()
    assert not check.arrived(TOL, 0.0)  # no pose since the goal
    check.pose(GOAL[0], GOAL[1] + 1e-12)  # the heading back from a quaternion
    assert check.arrived(TOL, 0.0)


def test_a_pose_short_of_the_goal_waits_for_the_snap():
    check = _check()
    check.pose(GOAL[0] - [0.035, 0.0], 0.0)  # robot_sim's last step but one
    assert not check.arrived(TOL, 0.0)
    check.pose(GOAL[0], 0.0)
    assert check.arrived(TOL, 0.01)


def test_a_robot_standing_still_within_the_tolerance_arrives():
    check = _check()
    short = GOAL[0] + [0.01, 0.02]
    check.pose(short, 0.1)
    assert not check.arrived(TOL, 0.0)
    check.pose(short, 0.1)  # the same pose again: it stopped there
    assert check.arrived(TOL, 0.02)


def test_a_stale_pose_next_to_a_short_hop_does_not_arrive():
    """The goal 1 mm from where the robot stands: its old pose, repeated, is not arrival."""
    old = (np.array([5.0, 5.0]), 1.0)
    check = _check(start=old, goal=(old[0] + [0.001, 0.0], 1.0))
    for _ in range(3):
        check.pose(*old)
        assert not check.arrived(TOL, 0.1)
    assert check.arrived(TOL, 0.1 + SETTLE_S)  # a robot that never moves: after SETTLE_S
    check = _check(start=old, goal=(old[0] + [0.001, 0.0], 1.0))
    check.pose(old[0] + [0.001, 0.0], 1.0)
    assert check.arrived(TOL, 0.2)


def test_a_robot_at_the_goal_already_arrives_standing_still():
    here = (np.array([2.0, 1.0]), -math.pi / 3)
    check = _check(start=here, goal=here)
    check.pose(*here)
    assert check.arrived(TOL, 0.0)


def test_a_jittering_pose_arrives_after_settling_and_far_poses_never():
    check = _check()
    rng = np.random.default_rng(0)
    check.pose(GOAL[0] + rng.normal(0, 0.005, 2), 0.0)
    assert not check.arrived(TOL, 10.0)
    check.pose(GOAL[0] + rng.normal(0, 0.005, 2), 0.0)
    assert not check.arrived(TOL, 10.0 + 0.5 * SETTLE_S)
    assert check.arrived(TOL, 10.0 + SETTLE_S)
    check.pose(GOAL[0] + [1.0, 0.0], 0.0)  # out of the tolerance: the clock restarts
    assert not check.arrived(TOL, 20.0)
    check.pose(GOAL[0] + [0.01, 0.0], 0.0)
    assert not check.arrived(TOL, 20.5)
