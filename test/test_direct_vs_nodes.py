"""
The direct mission loop gives the same mission as the four nodes over DDS, for a seed.

`activeloc bench planners` runs its seeds through core.mission_sim.run_mission because it
is fast; this is the evidence that it measures what the nodes do: same observations, same
path, same final estimates, for each noise mode with its estimator. Misses are measurements
(the stereo sensor's ``miss`` messages, fused by the kf's sample beliefs) and steer the
search (the planner's view from the kf's belief cloud): the search mission below misses
its first views of target a, and dropout adds misses anywhere.
"""

from activeloc_ros.direct_loop import run_mission
from activeloc_ros.planners.registry import make_planner
import mission_harness as h
import numpy as np
import pytest
from rclpy.parameter import Parameter
import yaml


def _search_mission(folder):
    """Target a: a wide prior (sigma 6 m) whose truth the first views do not see."""
    data = h.mission_dict()
    data['targets'][0]['prior_cov'] = [[36.0, 0.0], [0.0, 36.0]]
    data['targets'][0]['true_position'] = [-10.0, 12.0]
    path = folder / 'search.yaml'
    path.write_text(yaml.safe_dump(data), encoding='utf-8')
    return str(path)


@pytest.mark.ros
@pytest.mark.parametrize('noise, estimator, seed, dropout, search', [
    ('gaussian', 'world', 0, 0.0, False), ('gaussian', 'world', 4, 0.0, False),
    ('pixel', 'pixel', 2, 0.0, False), ('gaussian', 'world', 2, 0.5, False),
    ('pixel', 'pixel', 2, 0.3, False), ('gaussian', 'world', 2, 0.0, True),
    ('pixel', 'pixel', 1, 0.0, True), ('gaussian', 'world', 0, 0.3, True)])
def test_direct_loop_matches_the_nodes(tmp_path, noise, estimator, seed, dropout, search):
    path = _search_mission(tmp_path) if search else h.write_mission(tmp_path, seed=seed)
    mission, policy = h.mission_and_policy(path)
    nodes_result, _, _ = h.run_in_process(
        path, policy, seed=seed, noise=noise, dropout=dropout,
        kf_params=[Parameter('measurement_model', value=estimator)])
    direct = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                         noise=noise, estimator=estimator, dropout=dropout)
    assert nodes_result.completed and direct.completed
    assert direct.steps == nodes_result.steps > 0
    if search or dropout:
        assert sum(t.misses for t in direct.targets) > 0  # the case has misses
    np.testing.assert_allclose(np.array(direct.path), np.array(nodes_result.path),
                               atol=1e-9)
    for a, b in zip(direct.targets, nodes_result.targets):
        assert (a.name, a.measurements, a.misses, a.status) == \
            (b.name, b.measurements, b.misses, b.status)
        np.testing.assert_allclose(a.final_estimate, b.final_estimate, atol=1e-7)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-7, atol=1e-12)
    assert direct.distance_m == pytest.approx(nodes_result.distance_m, abs=1e-8)
    assert direct.objective_H == pytest.approx(nodes_result.objective_H, rel=1e-7)


@pytest.mark.ros
@pytest.mark.parametrize('noise, estimator, seed, clutter, search', [
    ('gaussian', 'world', 0, 0.0, False), ('pixel', 'pixel', 2, 1.0, False),
    ('gaussian', 'world', 1, 2.0, True)])
def test_the_front_end_gives_the_same_mission_over_dds(tmp_path, noise, estimator, seed,
                                                       clutter, search):
    # A camera that reports every target in view (b is within range of a's views) and
    # clutter; the kf's front end associates. Direct: run_mission(detections='all').
    path = _search_mission(tmp_path) if search else h.write_mission(tmp_path, seed=seed)
    mission, policy = h.mission_and_policy(path)
    nodes_result, _, fused = h.run_in_process(
        path, policy, seed=seed, noise=noise, timeout=60.0,
        sensor_params=[Parameter('report_all', value=True),
                       Parameter('clutter_rate', value=clutter)],
        kf_params=[Parameter('measurement_model', value=estimator),
                   Parameter('clutter_rate', value=clutter)])
    direct = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                         noise=noise, estimator=estimator, detections='all',
                         clutter_rate=clutter)
    assert nodes_result.completed and direct.completed
    assert direct.steps == nodes_result.steps > 0
    if clutter:
        assert direct.detections.clutter > 0  # the case has clutter
    if not search:  # some pictures measured a second target too
        assert sum(t.measurements for t in direct.targets) > direct.steps - \
            sum(t.misses for t in direct.targets)
    np.testing.assert_allclose(np.array(direct.path), np.array(nodes_result.path),
                               atol=1e-9)
    for a, b in zip(direct.targets, nodes_result.targets):
        assert a.measurements == fused[a.name]
        np.testing.assert_allclose(a.final_estimate, b.final_estimate, atol=1e-7)
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-7, atol=1e-12)
    assert direct.objective_H == pytest.approx(nodes_result.objective_H, rel=1e-7)
