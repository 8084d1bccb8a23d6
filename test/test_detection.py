"""
Tests of the detection probability against independent computations.

Gaussian mode is compared with StereoModel.visible and with the visibility rule written out
here, on random poses and on points placed exactly on (and one rounding step either side
of) the field-of-view and d_min boundaries. Pixel mode is compared with a Monte Carlo of the
simulator's rule: true visibility, then N(0, sigma^2) on both pixels and a measured
disparity of at least d_min, within binomial bounds; and with StereoModel.simulate itself.
"""

import math

from activeloc_ros.estimation.detection import (
    detection_probability, fan_detection_probability,
)
from activeloc_ros.estimation.stereo import camera_to_world, StereoModel
from activeloc_ros.mission.model import SensorConfig
import numpy as np
import pytest

F_PX = 500.0
FOV = math.radians(70.0)


def _sensor(**changes):
    """Return a rig with f = 500 px, b = 0.3 m, sigma = 0.5 px, d_min = 1.5 px."""
    values = {'image_width_px': 2.0 * F_PX * math.tan(0.5 * FOV), 'fov_rad': FOV,
              'baseline_m': 0.3, 'pixel_sigma_px': 0.5, 'min_disparity_px': 1.5}
    values.update(changes)
    return SensorConfig(**values)


@pytest.fixture(scope='module', params=['test_rig', 'paper_rig'])
def stereo(request):
    return StereoModel(_sensor() if request.param == 'test_rig' else SensorConfig())


def _rule(stereo, points, centre, heading):
    """Visibility written out: Z > 0, |atan2(X, Z)| <= FOV / 2, f b / Z >= d_min."""
    d = np.asarray(points, dtype=float) - centre
    forward = np.array([math.cos(heading), math.sin(heading)])
    right = np.array([math.sin(heading), -math.cos(heading)])
    X, Z = d @ right, d @ forward
    with np.errstate(divide='ignore'):
        return (Z > 0) & (np.abs(np.arctan2(X, Z)) <= stereo.half_fov) & \
            (stereo.f * stereo.b / np.where(Z > 0, Z, 1.0) >= stereo.d_min)


def _boundary_points(stereo):
    """Camera points on, and one rounding step either side of, the FOV and range edges."""
    z_max = stereo.f * stereo.b / stereo.d_min  # d = d_min
    zs = [np.nextafter(z_max, 0.0), z_max, np.nextafter(z_max, np.inf)]
    cam = [(0.0, z) for z in zs] + [(0.3 * z_max, z) for z in zs]
    for z in (0.5 * z_max, 0.9 * z_max, 2.0):
        x_edge = z * math.tan(stereo.half_fov)
        while abs(math.atan2(x_edge, z)) > stereo.half_fov:  # the last X inside, by arctan2
            x_edge = np.nextafter(x_edge, 0.0)
        for x in (np.nextafter(x_edge, 0.0), x_edge, np.nextafter(x_edge, np.inf)):
            cam += [(x, z), (-x, z)]
    return np.array(cam)


def test_gaussian_mode_is_visible_on_random_poses(stereo):
    rng = np.random.default_rng(0)
    points = rng.uniform(-40.0, 40.0, (3000, 2))
    centres = rng.uniform(-20.0, 20.0, (40, 2))
    headings = rng.uniform(-math.pi, math.pi, 40)
    p = detection_probability(stereo, points, centres, headings, 'gaussian')
    assert p.shape == (40, 3000)
    for k in range(40):
        expected = stereo.visible(points, centres[k], headings[k])
        np.testing.assert_array_equal(p[k], expected.astype(float))
        np.testing.assert_array_equal(p[k] > 0, _rule(stereo, points, centres[k], headings[k]))
    assert 0.02 < p.mean() < 0.5  # both outcomes are exercised


@pytest.mark.parametrize('heading', [0.0, 0.7, -2.1, math.pi])
def test_gaussian_mode_is_visible_on_the_boundaries(stereo, heading):
    # heading 0 about the origin is an exact frame: X = -y, Z = x (R = [[0, 1], [-1, 0]])
    centre = np.zeros(2) if heading == 0.0 else np.array([1.5, -2.0])
    cam = _boundary_points(stereo)
    points = camera_to_world(cam, centre, heading)
    p = detection_probability(stereo, points, centre, heading, 'gaussian')
    np.testing.assert_array_equal(p, stereo.visible(points, centre, heading).astype(float))
    if heading == 0.0:  # in the exact frame the edges themselves count as inside
        inside = np.abs(np.arctan2(cam[:, 0], cam[:, 1])) <= stereo.half_fov
        inside &= stereo.f * stereo.b / cam[:, 1] >= stereo.d_min
        np.testing.assert_array_equal(p > 0, inside)
        assert 0 < np.sum(inside) < len(cam)


def test_behind_and_at_the_rig_are_not_detected(stereo):
    centre = np.array([0.0, 0.0])
    points = np.array([[-1.0, 0.0], [0.0, 0.0], [-5.0, 0.1], [0.0, 3.0]])
    for mode in ('gaussian', 'pixel'):
        np.testing.assert_array_equal(
            detection_probability(stereo, points, centre, 0.0, mode), np.zeros(4))


def _pixel_monte_carlo(stereo, points, centre, heading, n, rng):
    """Fraction of n simulated observations per point that measure it (simulator's rule)."""
    d = points - centre
    forward = np.array([math.cos(heading), math.sin(heading)])
    right = np.array([math.sin(heading), -math.cos(heading)])
    X, Z = d @ right, d @ forward
    u_l = stereo.f * (X + 0.5 * stereo.b) / Z
    u_r = stereo.f * (X - 0.5 * stereo.b) / Z
    noise = rng.normal(0.0, stereo.sigma, (n, len(points), 2))
    measured = (u_l + noise[..., 0]) - (u_r + noise[..., 1]) >= stereo.d_min
    return _rule(stereo, points, centre, heading) * measured.mean(axis=0)


def test_pixel_mode_matches_a_monte_carlo_of_the_simulator(stereo):
    rng = np.random.default_rng(1)
    centre, heading = np.array([2.0, 1.0]), 0.4
    # disparities from 0.6 d_min to 4 d_min, on axis and off axis, plus out of view
    disparity = stereo.d_min * np.linspace(0.6, 4.0, 14)
    Z = stereo.f * stereo.b / disparity
    cam = np.concatenate([np.stack([0.2 * Z, Z], -1), np.stack([-0.5 * Z, Z], -1),
                          [[2.0 * Z[5], Z[5]]]])
    points = camera_to_world(cam, centre, heading)
    n = 40_000
    mc = _pixel_monte_carlo(stereo, points, centre, heading, n, rng)
    p = detection_probability(stereo, points, centre, heading, 'pixel')
    bound = 5.0 * np.sqrt(np.maximum(p * (1.0 - p), 1e-12) / n)  # 5 binomial sigma
    assert np.all(np.abs(mc - p) <= bound + 1e-12), np.c_[p, mc]
    below = disparity < stereo.d_min
    assert np.all(p[:14][below] == 0.0)  # the true disparity gates first, like simulate
    assert np.all((p[:14][~below] >= 0.5) & (p[:14][~below] < 1.0))
    assert p[-1] == 0.0  # outside the field of view


def test_pixel_mode_matches_the_simulator_itself():
    stereo = StereoModel(_sensor())
    rng = np.random.default_rng(2)
    centre, heading = np.array([0.0, 0.0]), 0.0
    Z = stereo.f * stereo.b / (stereo.d_min * np.array([1.02, 1.3, 1.8]))
    points = camera_to_world(np.stack([0.1 * Z, Z], -1), centre, heading)
    p = detection_probability(stereo, points, centre, heading, 'pixel')
    n = 1500
    for k, point in enumerate(points):
        hits = sum(stereo.simulate(point, centre, heading, rng, mode='pixel') is not None
                   for _ in range(n))
        assert abs(hits / n - p[k]) <= 5.0 * math.sqrt(p[k] * (1.0 - p[k]) / n)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
@pytest.mark.parametrize('dropout', [0.0, 0.25, 1.0])
def test_dropout_scales(stereo, mode, dropout):
    rng = np.random.default_rng(3)
    points = rng.uniform(-30.0, 30.0, (500, 2))
    p0 = detection_probability(stereo, points, [0.5, 0.5], 0.3, mode)
    p = detection_probability(stereo, points, [0.5, 0.5], 0.3, mode, dropout=dropout)
    np.testing.assert_allclose(p, (1.0 - dropout) * p0, rtol=1e-15, atol=0.0)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_broadcasting_shapes(stereo, mode):
    rng = np.random.default_rng(4)
    points = rng.uniform(-30.0, 30.0, (7, 2))
    centres = rng.uniform(-5.0, 5.0, (3, 4, 2))
    headings = rng.uniform(-math.pi, math.pi, (3, 4))

    def single(pts, c, h):
        return detection_probability(stereo, pts, c, h, mode)

    assert single(points, centres[0, 0], headings[0, 0]).shape == (7,)
    grid = single(points, centres, headings)
    assert grid.shape == (3, 4, 7)
    per_view = single(np.broadcast_to(points, (4, 7, 2)), centres[1], headings[1])
    assert per_view.shape == (4, 7)
    for i in range(3):
        for j in range(4):
            np.testing.assert_array_equal(grid[i, j], single(points, centres[i, j],
                                                             headings[i, j]))
    np.testing.assert_array_equal(per_view, grid[1])


@pytest.mark.parametrize('mode', ['Gaussian', 'pix', None, ''])
def test_bad_mode_is_named(mode):
    with pytest.raises(ValueError, match=repr(mode).replace('(', r'\(')):
        detection_probability(StereoModel(_sensor()), [[1.0, 1.0]], [0.0, 0.0], 0.0, mode)


@pytest.mark.parametrize('dropout', [-0.1, 1.5, math.nan, math.inf, 'x'])
def test_bad_dropout_is_named(dropout):
    with pytest.raises(ValueError, match='dropout'):
        detection_probability(StereoModel(_sensor()), [[1.0, 1.0]], [0.0, 0.0], 0.0,
                              'gaussian', dropout=dropout)
    try:
        detection_probability(StereoModel(_sensor()), [[1.0, 1.0]], [0.0, 0.0], 0.0,
                              'gaussian', dropout=dropout)
    except ValueError as exc:
        assert repr(dropout) in str(exc) or str(float(dropout)) in str(exc)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_the_search_fan_is_the_same_model(mode):
    # random points and poses: no point lies on a boundary to within rounding
    rng = np.random.default_rng(4)
    stereo = StereoModel(SensorConfig())
    points = rng.uniform(-40.0, 40.0, (300, 2))
    positions = rng.uniform(-30.0, 30.0, (7, 2))
    headings = rng.uniform(-4.0, 4.0, (7, 5))
    fan = fan_detection_probability(stereo, points, positions, headings, mode, dropout=0.2)
    assert fan.shape == (7, 5, 300)
    for a in range(7):
        for k in range(5):
            exact = detection_probability(stereo, points, positions[a], headings[a, k], mode,
                                          dropout=0.2)
            np.testing.assert_allclose(fan[a, k], exact, rtol=1e-12, atol=1e-15)
    assert 0.05 < np.mean(fan > 0) < 0.5  # the check saw both outcomes
