"""
SIGINT and SIGTERM to each program: the four node console scripts and ``activeloc sim``.

Each program is started as a child process in a ROS domain of its own and its process
group is signalled while it starts (its first node is in the graph) or runs (its last
endpoint is in the graph; for ``activeloc sim``, the planner has sent its first goal): it
exits 0 without a traceback, and ``activeloc sim`` writes an incomplete summary and the
mission figure. A probe in a fresh rclpy Context watches the graph; waits are futures with
deadlines; DDS stays on this host (``conftest.py``).
"""

import json
import signal

from activeloc_ros.nodes import interface
from geometry_msgs.msg import PoseStamped
import mission_harness as h
import pytest
from rclpy.node import Node

pytestmark = pytest.mark.ros

SIGNALLED = ['planner_node', 'stereo_sensor_node', 'kf_node', 'robot_sim_node', 'activeloc']
# An endpoint each node creates last in its constructor: once it is in the graph, the node
# runs. (The node's name appears as soon as its constructor starts.)
LAST_ENDPOINT = {
    'planner_node': ('sub', '/diagnostics', 'planner'),
    'stereo_sensor_node': ('sub', '/observe_target', 'stereo_sensor'),
    'kf_node': ('sub', '/targets/b/measurement', 'kf'),
    'robot_sim_node': ('sub', '/goal_pose', 'robot_sim'),
}


def _has_endpoint(probe, kind, topic, node):
    query = (probe.get_publishers_info_by_topic if kind == 'pub'
             else probe.get_subscriptions_info_by_topic)
    return any(info.node_name == node for info in query(topic))


@pytest.mark.parametrize('phase', ['starting', 'running'])
@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
@pytest.mark.parametrize('script', SIGNALLED)
def test_signal_ends_every_process_with_exit_0(tmp_path, script, signum, phase):
    """
    Signal each process group while it starts (its first node is in the graph) or runs.

    'running' for activeloc sim means mid-mission: the planner has sent its first goal.
    """
    mission_path = h.write_mission(tmp_path)
    policy_path = h.write_policy(mission_path)
    out = tmp_path / 'out'
    if script == 'activeloc':
        # A slow robot: the mission is still running when the signal comes.
        args = ['sim', mission_path, '--policy', policy_path, '--out', str(out), '--quiet',
                '--time-scale', '0.1']
        first = 'robot_sim'
    else:
        params = {'mission': mission_path}
        if script == 'planner_node':
            params['policy_file'] = policy_path
        args = h.ros_args(**params)
        first = h.NODE_NAMES[script]
    with h.claimed_domain() as domain, h.children() as procs, \
            h.fresh_context(domain_id=domain) as ctx:
        probe = Node('signal_probe', context=ctx)
        goals = []
        probe.create_subscription(PoseStamped, interface.GOAL_POSE_TOPIC, goals.append,
                                  interface.GOAL_POSE_QOS)
        with h.spinning(ctx, probe) as executor:
            child = h.Child(script, args, domain, tmp_path)
            procs.append(child)
            if phase == 'starting':
                started = (lambda: first in probe.get_node_names())
            elif script == 'activeloc':
                started = (lambda: goals)
            else:
                started = (lambda: _has_endpoint(probe, *LAST_ENDPOINT[script]))
            assert h.wait_until(executor, probe, started, timeout=30.0, period=0.002), (
                child.process.poll(), child.stderr())
        code = child.stop(signum, timeout=20.0)
    stderr = child.stderr()
    assert code == 0, (code, stderr)
    assert 'Traceback' not in stderr, stderr
    if script == 'activeloc':
        summary = json.loads((out / 'summary.json').read_text(encoding='utf-8'))
        assert summary['completed'] is False
        assert summary['interrupted_by'] == signal.Signals(signum).name
        assert summary['done_reason'] == f'interrupted by {signal.Signals(signum).name}'
        assert [t['name'] for t in summary['targets']] == h.NAMES
        assert (out / 'mission.png').is_file()
