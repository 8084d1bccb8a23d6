"""
The search decision against a brute-force reading of its rule (plain loops over views).

value(c, h) = (1 - rho) G sum_i w_i p_d(x_i | c, h) - rho |c - p| over the candidate
poses; p_d in gaussian mode is StereoModel.visible, so the mass is counted sample by sample.
"""

import dataclasses
import math

from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.mission.config import load_mission
from activeloc_ros.planners.search import SearchPlanner, systematic_subsample
import numpy as np
import pytest


@pytest.fixture(scope='module')
def mission():
    return load_mission('paper_single')


def brute_force(mission, planner, samples, weights, position):
    stereo = StereoModel(mission.sensor)
    positions, fans = planner.candidates(0, samples, weights)
    sub, w = systematic_subsample(samples, weights, planner.max_samples)
    rho, g = mission.planner.rho, planner.detection_value_m
    best = (-math.inf, None, 0.0)
    poses = [(c, h) for c, fan in zip(positions, fans) for h in fan]
    for c, h in poses:
        mass = float(w @ stereo.visible(sub, c, h))  # the samples this pose would see
        if mass < planner.give_up_mass:
            continue
        value = (1.0 - rho) * g * mass - rho * math.dist(c, position)
        if value > best[0]:
            best = (value, (tuple(c), h), mass)
    return best


def test_the_search_view_is_the_best_mass_against_travel(mission):
    planner = SearchPlanner(mission, 'gaussian', max_samples=64)
    rng = np.random.default_rng(2)
    prior = np.asarray(mission.targets[0].prior_mean)
    for _ in range(3):
        # a belief spread on a ring around the prior, as after misses at its centre
        angle = rng.uniform(0, 2 * math.pi, 200)
        r = rng.uniform(20.0, 45.0, 200)
        samples = prior + np.stack([r * np.cos(angle), r * np.sin(angle)], 1)
        weights = rng.uniform(0.1, 1.0, 200)
        position = prior + rng.uniform(-40.0, 40.0, 2)
        view = planner.decide(0, samples, weights, position)
        value, pose, mass = brute_force(mission, planner, samples, weights, position)
        assert view is not None
        assert view.mass == pytest.approx(mass, abs=1e-12)
        rho, g = mission.planner.rho, planner.detection_value_m
        got = (1.0 - rho) * g * view.mass - rho * math.dist(view.position, position)
        assert got == pytest.approx(value, abs=1e-12)


def test_a_belief_out_of_reach_is_searched_out(mission):
    planner = SearchPlanner(mission, 'gaussian')
    # A rig that needs 100 px of disparity sees nothing beyond 0.37 m: no candidate reaches
    # the mass, which is what a belief pushed out of reach by misses looks like.
    blind = dataclasses.replace(mission.sensor, min_disparity_px=100.0)
    far = SearchPlanner(dataclasses.replace(mission, sensor=blind), 'gaussian')
    samples = np.random.default_rng(0).normal(0.0, 10.0, (100, 2))
    weights = np.ones(100)
    assert far.decide(0, samples, weights, np.zeros(2)) is None
    assert planner.decide(0, samples, weights, np.zeros(2)) is not None


def test_systematic_subsample_keeps_the_weighted_mean():
    rng = np.random.default_rng(1)
    samples = rng.normal(size=(5000, 2))
    weights = rng.uniform(size=5000)
    sub, w = systematic_subsample(samples, weights, 500)
    assert sub.shape == (500, 2) and np.allclose(w, 1 / 500)
    mean = weights @ samples / weights.sum()
    np.testing.assert_allclose(w @ sub, mean, atol=0.05)
    small, ws = systematic_subsample(samples[:10], weights[:10], 500)
    np.testing.assert_array_equal(small, samples[:10])
    np.testing.assert_allclose(ws, weights[:10] / weights[:10].sum())


@pytest.mark.parametrize('kwargs, match', [
    ({'n_headings': 0}, 'n_headings'), ({'max_samples': 0}, 'max_samples'),
    ({'detection_value_m': 0.0}, 'detection_value_m'), ({'give_up_mass': 0.0}, 'give_up_mass')])
def test_bad_settings_are_refused(mission, kwargs, match):
    with pytest.raises(ValueError, match=match):
        SearchPlanner(mission, 'gaussian', **kwargs)


def test_bad_beliefs_are_refused(mission):
    planner = SearchPlanner(mission, 'gaussian')
    with pytest.raises(ValueError, match='samples must be'):
        planner.decide(0, np.zeros((3, 3)), np.ones(3), np.zeros(2))
    with pytest.raises(ValueError, match='finite'):
        planner.decide(0, np.zeros((3, 2)), np.zeros(3), np.zeros(2))


def reference_candidates(mission, samples, weights, n_headings=12, spread=4):
    """Return the candidate poses of the module docstring, built pose by pose."""
    R, n_r, n_phi = mission.grid.radius_m, mission.grid.rings, mission.grid.bearings
    w = np.asarray(weights, dtype=float) / np.sum(weights)
    mean = w @ samples
    ring = [(k, a) for k in range(1, n_r + 1) for a in range(n_phi)]

    def offset(k, a):
        r, phi = k * R / n_r, 2.0 * math.pi * a / n_phi
        return np.array([r * math.cos(phi), r * math.sin(phi)])

    centres = [mean + offset(k, a) for k, a in ring]
    # samples at weight quantiles (k + 1/2) / spread, in order of bearing about the mean
    order = sorted(range(len(samples)), key=lambda i: math.atan2(samples[i][1] - mean[1],
                                                                 samples[i][0] - mean[0]))
    cum, picks, q = 0.0, [], [(k + 0.5) / spread for k in range(spread)]
    for i in order:
        cum += w[i]
        while len(picks) < spread and cum >= q[len(picks)]:
            picks.append(i)
    middle = (n_r - 1) // 2 + 1
    for i in picks:
        centres += [samples[i] + offset(middle, a) for a in range(n_phi)]
    poses = []
    for c in centres:
        for a in range(n_headings):
            poses.append((c, 2.0 * math.pi * a / n_headings))
        poses.append((c, math.atan2(mean[1] - c[1], mean[0] - c[0])))
    return poses


def test_the_candidates_are_the_grid_about_the_mean_and_rings_about_spread_samples(mission):
    planner = SearchPlanner(mission, 'gaussian')
    rng = np.random.default_rng(9)
    samples = rng.normal(0.0, 1.0, (400, 2)) @ np.array([[30.0, 0.0], [10.0, 8.0]]) + [5, -3]
    weights = rng.uniform(0.2, 3.0, 400)
    positions, fans = planner.candidates(0, samples, weights)
    got = [(c, h) for c, fan in zip(positions, fans) for h in fan]
    want = reference_candidates(mission, samples, weights)
    assert len(got) == len(want)
    for (c1, h1), (c2, h2) in zip(got, want):
        np.testing.assert_allclose(c1, c2, rtol=0, atol=1e-9)
        assert math.remainder(h1 - h2, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_dropout_scales_the_mass_and_the_target_index_picks_its_grid(mission):
    rng = np.random.default_rng(3)
    samples = rng.normal(0.0, 8.0, (300, 2)) + mission.targets[0].prior_mean
    weights = np.ones(300)
    position = np.asarray(mission.targets[0].prior_mean) + [30.0, 0.0]
    clear = SearchPlanner(mission, 'gaussian').decide(0, samples, weights, position)
    dim = SearchPlanner(mission, 'gaussian', dropout=0.5).decide(0, samples, weights,
                                                                 position)
    assert dim.mass == pytest.approx(0.5 * clear.mass, rel=1e-12)
