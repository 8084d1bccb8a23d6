"""
The direct mission loop gives the same mission as the four nodes over DDS, for a seed.

`activeloc bench planners` runs its seeds through core.mission_sim.run_mission because it
is fast; this is the evidence that it measures what the nodes do: same observations, same
path, same final estimates, for each noise mode with its estimator.
"""

from activeloc_ros.direct_loop import run_mission
from activeloc_ros.planners.registry import make_planner
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter


@pytest.mark.ros
@pytest.mark.parametrize('noise, estimator, seed', [
    ('gaussian', 'world', 0), ('gaussian', 'world', 4), ('pixel', 'pixel', 2)])
def test_direct_loop_matches_the_nodes(tmp_path, noise, estimator, seed):
    path = h.write_mission(tmp_path, seed=seed)
    mission, policy = h.mission_and_policy(path)
    nodes_result, _, _ = h.run_in_process(
        path, policy, seed=seed, noise=noise,
        kf_params=[Parameter('measurement_model', value=estimator)])
    direct = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                         noise=noise, estimator=estimator)
    assert nodes_result.completed and direct.completed
    assert direct.steps == nodes_result.steps > 0
    np.testing.assert_allclose(np.array(direct.path), np.array(nodes_result.path),
                               atol=1e-9)
    for a, b in zip(direct.targets, nodes_result.targets):
        assert (a.name, a.measurements, a.misses, a.status) == \
            (b.name, b.measurements, b.misses, b.status)
        np.testing.assert_allclose(a.final_estimate, b.final_estimate, atol=1e-7)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-7, atol=1e-12)
    assert direct.distance_m == pytest.approx(nodes_result.distance_m, abs=1e-8)
    assert direct.objective_H == pytest.approx(nodes_result.objective_H, rel=1e-7)
