"""
The robot simulator node (``nodes/robot_sim_node.py``): goals it must refuse.

A goal in another frame or with a non-finite position is rejected with a reason on
``diagnostics`` and the robot holds the last valid goal. The node and a probe (conftest
``basic_probe``) run in a fresh rclpy Context on one executor; waits are futures with
deadlines (no sleeps); DDS stays on this host (``conftest.py``). Its topics, QoS and
parameters: ``test_node_interface.py``.
"""

import math

from activeloc_ros.nodes.conversions import pose2d_to_pose_stamped, pose_stamped_to_pose2d
from activeloc_ros.nodes.robot_sim_node import RobotSimNode
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter

pytestmark = pytest.mark.ros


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
