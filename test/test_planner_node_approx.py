"""
The planner node with an approximate policy: windows solved in a worker, the same mission.

An approximate policy's DP planner solves the window of every target it switches to; the
node decides in a worker thread then (planner_mission) and takes the result back through a
guard condition. Evidence: over DDS the mission is the direct loop's, decision for decision,
the worker ran the decisions while the executor went on (a timer of another node kept
firing during them), and an exact policy still decides in the timer's callback.
"""

import threading

from activeloc_ros.direct_loop import run_mission
from activeloc_ros.mission.config import load_mission
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.solver.precompute import precompute
import mission_harness as h
import numpy as np
import pytest

FOUR = [
    {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]]},
    {'name': 'b', 'prior_mean': [30.0, 0.0], 'prior_cov': [[4.0, 1.0], [1.0, 3.0]]},
    {'name': 'c', 'prior_mean': [10.0, 28.0], 'prior_cov': [[3.0, 0.0], [0.0, 5.0]]},
    {'name': 'd', 'prior_mean': [45.0, 25.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]]},
]


def _four_mission(folder, seed):
    return h.write_mission(folder, seed=seed, name='four.yaml', targets=FOUR)


@pytest.mark.ros
@pytest.mark.parametrize('noise, estimator, seed', [('gaussian', 'world', 0),
                                                    ('pixel', 'pixel', 3)])
def test_an_approximate_policy_gives_the_direct_loops_mission_over_dds(tmp_path, noise,
                                                                       estimator, seed,
                                                                       monkeypatch):
    from rclpy.parameter import Parameter
    path = _four_mission(tmp_path, seed)
    mission = load_mission(path)
    policy = precompute(mission, global_mode='approx', window=2)
    threads = []
    decide = DPPlanner.next_action

    def recorded(self, *args, **kwargs):
        threads.append(threading.current_thread().name)
        return decide(self, *args, **kwargs)

    monkeypatch.setattr(DPPlanner, 'next_action', recorded)
    nodes_result, decisions, _ = h.run_in_process(
        path, policy, seed=seed, noise=noise, timeout=60.0,
        kf_params=[Parameter('measurement_model', value=estimator)])
    in_nodes = list(threads)
    planner = make_planner('dp', mission, policy)
    direct = run_mission(mission, planner, seed=seed, noise=noise, estimator=estimator)
    assert len(planner.resolve_seconds) >= 2  # windows were solved again while switching
    assert in_nodes and all(name.startswith('planner') for name in in_nodes), in_nodes
    assert len(in_nodes) == decisions
    assert nodes_result.completed and direct.completed
    assert direct.steps == nodes_result.steps > 0
    np.testing.assert_allclose(np.array(direct.path), np.array(nodes_result.path),
                               atol=1e-9)
    for a, b in zip(direct.targets, nodes_result.targets):
        assert (a.name, a.measurements, a.misses, a.status) == \
            (b.name, b.measurements, b.misses, b.status)
        np.testing.assert_allclose(a.final_estimate, b.final_estimate, atol=1e-7)
    assert direct.objective_H == pytest.approx(nodes_result.objective_H, rel=1e-7)


@pytest.mark.ros
def test_the_executor_goes_on_while_the_worker_decides(tmp_path, monkeypatch):
    import time
    from rclpy.node import Node
    path = _four_mission(tmp_path, 1)
    mission = load_mission(path)
    policy = precompute(mission, global_mode='approx', window=2)
    ticks, slow = [], []
    decide = DPPlanner.next_action

    def slow_decision(self, *args, **kwargs):
        # A re-solve that takes long: the other callbacks must still run meanwhile.
        start = len(ticks)
        time.sleep(0.3)
        slow.append(len(ticks) - start)
        return decide(self, *args, **kwargs)

    monkeypatch.setattr(DPPlanner, 'next_action', slow_decision)
    with h.fresh_context() as ctx:
        nodes = h.build_nodes(ctx, path, policy, seed=1)
        probe = Node('tick_probe', context=ctx)
        probe.create_timer(0.01, lambda: ticks.append(1))
        with h.spinning(ctx, *nodes, probe) as executor:
            plan = nodes[3]
            executor.spin_until_future_complete(plan.done, timeout_sec=120.0)
            assert plan.done.done()
            assert plan.run.worker is not None
    assert slow and min(slow) >= 5, slow  # ~30 ticks of 10 ms while each decision slept


@pytest.mark.ros
def test_an_exact_policy_decides_in_the_timers_callback(tmp_path):
    path = h.write_mission(tmp_path, seed=0)
    mission = load_mission(path)
    with h.fresh_context() as ctx:
        nodes = h.build_nodes(ctx, path, precompute(mission), seed=0)
        try:
            assert nodes[3].run.worker is None and nodes[3].run.decided is None
        finally:
            for node in nodes:
                node.destroy_node()
