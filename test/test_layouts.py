"""Random target layouts: spacing, anisotropic priors, validity, determinism, solvability."""

import math

import activeloc_ros as al
from activeloc_ros.direct_loop import draw_truths, mission_truths
from activeloc_ros.mission.config import load_mission, mission_to_dict
from activeloc_ros.mission.layouts import (
    MIN_SPACING_R, parse_layout, random_layout_mission, scatter_points)
import numpy as np
import pytest

SEEDS = range(8)


def _means(mission):
    return np.array([t.prior_mean for t in mission.targets], dtype=float)


def _gaps(points):
    gaps = np.hypot(*(points[:, None] - points[None]).transpose(2, 0, 1))
    np.fill_diagonal(gaps, np.inf)
    return gaps


@pytest.fixture(scope='module')
def layouts():
    return {seed: random_layout_mission(10, seed) for seed in SEEDS}


def test_the_means_keep_the_spacing_and_neighbouring_grids_overlap(layouts):
    radius = load_mission('hex10').grid.radius_m
    nearest = []
    for mission in layouts.values():
        gaps = _gaps(_means(mission))
        assert gaps.min() >= MIN_SPACING_R * radius == 45.0
        nearest.extend(gaps.min(axis=1))
    # Most targets share views with a neighbour (closer than two grid radii).
    assert np.mean(np.array(nearest) < 2 * radius) > 0.5
    custom = random_layout_mission(6, 1, min_spacing_m=60.0, side_m=400.0)
    assert _gaps(_means(custom)).min() >= 60.0
    assert np.all((_means(custom) >= 0.0) & (_means(custom) <= 400.0))


def test_priors_are_anisotropic_with_sigmas_in_3_to_15_m_at_varied_orientations(layouts):
    eigenvalues, angles = [], []
    for mission in layouts.values():
        for t in mission.targets:
            values, vectors = np.linalg.eigh(np.asarray(t.prior_cov))
            eigenvalues.append(values)
            angles.append(math.atan2(vectors[1, 1], vectors[0, 1]) % math.pi)
    eigenvalues = np.array(eigenvalues)
    assert eigenvalues.min() >= 9.0 - 1e-9 and eigenvalues.max() <= 225.0 + 1e-9
    sigmas = np.sqrt(eigenvalues)
    assert sigmas.min() < 5.0 and sigmas.max() > 13.0
    assert np.median(sigmas[:, 1] / sigmas[:, 0]) > 1.3
    # Orientations spread over [0, pi): every quarter holds some.
    assert len(set(np.floor(np.array(angles) / (math.pi / 4)).astype(int))) == 4


def test_a_layout_is_a_valid_mission_built_on_its_base(layouts):
    base = load_mission('hex10')
    mission = layouts[0]
    assert mission.name == 'random10_seed0' and mission.n_targets == 10
    assert mission.source == 'random_layout_mission(m=10, seed=0)'
    assert [t.name for t in mission.targets] == [f't{i}' for i in range(10)]
    for key in ('sensor', 'grid', 'covariance_space', 'planner'):
        assert mission_to_dict(mission)[key] == mission_to_dict(base)[key], key
    assert mission.robot.max_speed_mps == base.robot.max_speed_mps
    means = _means(mission)
    assert mission.robot.start[0] == pytest.approx(means[:, 0].min() - 50.0)
    assert means[:, 1].min() <= mission.robot.start[1] <= means[:, 1].max()
    assert mission.robot.start_yaw == 0.0
    # Truths: mode full from the same seed.
    np.testing.assert_array_equal(mission_truths(mission), draw_truths(mission, 0, mode='full'))


def test_layouts_are_deterministic_per_seed(layouts):
    again = random_layout_mission(10, 3)
    assert again.sha256 == layouts[3].sha256
    assert len({m.sha256 for m in layouts.values()}) == len(SEEDS)
    paper = load_mission('paper_single')
    small = random_layout_mission(3, 3, base=paper)
    assert small.grid == paper.grid and small.planner == paper.planner


def test_bad_arguments_are_named():
    for m in (0, 201, 2.0, True):
        with pytest.raises(ValueError, match=f'm must be .*got {m!r}'):
            random_layout_mission(m, 0)
    with pytest.raises(ValueError, match='seed must be .*got -1'):
        random_layout_mission(3, -1)
    with pytest.raises(ValueError, match='min_spacing_m .*got 0.0'):
        random_layout_mission(3, 0, min_spacing_m=0.0)
    with pytest.raises(ValueError, match=r'sigma_range_m .*\(5.0, 3.0\)'):
        random_layout_mission(3, 0, sigma_range_m=(5.0, 3.0))
    with pytest.raises(ValueError, match='could not place m=5 points 100.0 m apart'):
        scatter_points(5, 100.0, 100.0, np.random.default_rng(0))


@pytest.mark.parametrize('text, expected', [('preset', None), ('random:1', 1),
                                            ('random:6', 6), ('random:20', 20),
                                            ('random:200', 200)])
def test_parse_layout(text, expected):
    assert parse_layout(text) == expected


@pytest.mark.parametrize('text', ['random:0', 'random:201', 'random:', 'random:x',
                                  'random:-3', 'random', 'hex', ''])
def test_parse_layout_names_what_it_rejects(text):
    with pytest.raises(ValueError, match=repr(text)):
        parse_layout(text)


def test_the_global_dp_of_a_six_target_layout_solves():
    mission = random_layout_mission(6, 2)
    policy = al.precompute(mission)
    assert policy.mission.sha256 == mission.sha256
    assert policy.arrays['global_value'].shape[:2] == (2 ** 6, 6)
    assert math.isfinite(float(policy.arrays['value_at_start']))
    assert float(policy.arrays['value_at_start']) > 0.0
    result = al.run_mission(mission, al.make_planner('dp', mission, policy), seed=2)
    assert result.completed and len(result.targets) == 6
