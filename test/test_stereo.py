"""
Tests of the stereo model against independent computations.

Covariances are checked against a Monte Carlo of pixel-noise triangulation where first-order
propagation holds (disparities of 12 px and more with sigma = 0.5 px) and against the
on-axis closed form; the frame convention, visibility edges and the simulator are checked
with geometry written out in the test.
"""

import math

from activeloc_ros.estimation import stereo
from activeloc_ros.mission.model import SensorConfig
import numpy as np
import pytest

F_PX = 500.0
BASELINE = 0.3
SIGMA = 0.5
D_MIN = 1.5
FOV = math.radians(70.0)


def _sensor(**changes):
    """Return a sensor with f = 500 px, b = 0.3 m, sigma = 0.5 px, d_min = 1.5 px."""
    values = {'image_width_px': 2.0 * F_PX * math.tan(0.5 * FOV), 'fov_rad': FOV,
              'baseline_m': BASELINE, 'pixel_sigma_px': SIGMA, 'min_disparity_px': D_MIN}
    values.update(changes)
    return SensorConfig(**values)


@pytest.fixture(scope='module')
def model():
    m = stereo.StereoModel(_sensor())
    assert m.f == pytest.approx(F_PX, rel=1e-12)
    return m


def _triangulate(u_l, u_r, f, b):
    """Plain triangulation: Z = f b / d, X = b (u_L + u_R) / (2 d)."""
    d = u_l - u_r
    return b * (u_l + u_r) / (2.0 * d), f * b / d


def _axes(heading):
    """Return (right, forward) unit vectors of a rig with this heading, in world (x, y)."""
    forward = np.array([math.cos(heading), math.sin(heading)])
    right = np.array([math.sin(heading), -math.cos(heading)])  # forward turned by -90 deg
    return right, forward


# ---------------------------------------------------------------------------------------------
# first-order covariance


@pytest.mark.parametrize('point', [(2.0, 10.0), (0.0, 6.0), (-3.0, 8.0), (4.0, 12.0),
                                   (-1.5, 4.0)])
def test_camera_cov_matches_monte_carlo(model, point):
    x, z = point
    n = 400_000
    rng = np.random.default_rng(20260101 + int(10 * x) + int(100 * z))
    u_l = F_PX * (x + 0.5 * BASELINE) / z
    u_r = F_PX * (x - 0.5 * BASELINE) / z
    noisy_l = u_l + rng.normal(0.0, SIGMA, n)
    noisy_r = u_r + rng.normal(0.0, SIGMA, n)
    xs, zs = _triangulate(noisy_l, noisy_r, F_PX, BASELINE)
    mc = np.cov(np.stack([xs, zs]))
    q = model.camera_cov(np.array(point))
    frob = np.linalg.norm(q - mc) / np.linalg.norm(mc)
    assert frob < 0.05, f'relative Frobenius error {frob:.4f} at {point}'
    for r in range(2):
        assert abs(q[r, r] / mc[r, r] - 1.0) < 0.05, (r, q[r, r], mc[r, r])
        for c in range(2):
            # off-diagonal entries relative to the scale sqrt(var_r var_c)
            scale = math.sqrt(mc[r, r] * mc[c, c])
            assert abs(q[r, c] - mc[r, c]) < 0.05 * scale, (r, c, q, mc)


def test_camera_cov_equals_explicit_jacobian(model):
    rng = np.random.default_rng(7)
    for _ in range(50):
        x, z = rng.uniform(-5.0, 5.0), rng.uniform(1.0, 40.0)
        # Central finite differences of the triangulation, independent of the closed form.
        u = np.array([F_PX * (x + 0.5 * BASELINE) / z, F_PX * (x - 0.5 * BASELINE) / z])
        jac = np.zeros((2, 2))
        for k in range(2):
            h = 1e-4
            up, dn = u.copy(), u.copy()
            up[k] += h
            dn[k] -= h
            jac[:, k] = (np.array(_triangulate(*up, F_PX, BASELINE))
                         - np.array(_triangulate(*dn, F_PX, BASELINE))) / (2.0 * h)
        expected = SIGMA ** 2 * jac @ jac.T
        np.testing.assert_allclose(model.camera_cov([x, z]), expected, rtol=1e-6,
                                   atol=1e-9 * np.abs(expected).max())


@pytest.mark.parametrize('z', [0.5, 2.0, 10.0, 36.0, 80.0])
def test_on_axis_closed_form(model, z):
    expected = np.diag([SIGMA ** 2 * z ** 2 / (2.0 * F_PX ** 2),
                        2.0 * SIGMA ** 2 * z ** 4 / (F_PX ** 2 * BASELINE ** 2)])
    got = model.camera_cov([0.0, z])
    np.testing.assert_allclose(np.diag(got), np.diag(expected), rtol=1e-12)
    assert abs(got[0, 1]) <= 1e-12 * math.sqrt(expected[0, 0] * expected[1, 1])
    assert got[0, 1] == got[1, 0]


def test_world_cov_is_rotated_camera_cov(model):
    rng = np.random.default_rng(11)
    for _ in range(100):
        centre = rng.uniform(-50.0, 50.0, 2)
        heading = rng.uniform(-math.pi, math.pi)
        right, forward = _axes(heading)
        cam = np.array([rng.uniform(-4.0, 4.0), rng.uniform(1.0, 30.0)])
        point = centre + cam[0] * right + cam[1] * forward
        rot = np.stack([right, forward], axis=1)  # columns: camera X and Z axes in world
        expected = rot @ model.camera_cov(cam) @ rot.T
        got = model.world_cov(point, centre, heading)
        np.testing.assert_allclose(got, expected, rtol=1e-8,
                                   atol=1e-10 * np.abs(expected).max())
        np.testing.assert_array_equal(got, got.T)


def test_world_cov_rotation_invariance(model):
    """Rotating the whole scene by psi rotates the world covariance by psi."""
    rng = np.random.default_rng(12)
    for _ in range(100):
        centre = rng.uniform(-20.0, 20.0, 2)
        heading = rng.uniform(-math.pi, math.pi)
        right, forward = _axes(heading)
        point = centre + rng.uniform(-3.0, 3.0) * right + rng.uniform(2.0, 25.0) * forward
        psi = rng.uniform(-math.pi, math.pi)
        rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        base = model.world_cov(point, centre, heading)
        turned = model.world_cov(rot @ point, rot @ centre, heading + psi)
        np.testing.assert_allclose(turned, rot @ base @ rot.T, rtol=1e-7,
                                   atol=1e-9 * np.abs(base).max())
        # The covariance depends only on the relative geometry: translation invariance too.
        shift = rng.uniform(-100.0, 100.0, 2)
        np.testing.assert_allclose(model.world_cov(point + shift, centre + shift, heading),
                                   base, rtol=1e-7, atol=1e-9 * np.abs(base).max())


def test_world_cov_vectorised_matches_loop(model):
    rng = np.random.default_rng(13)
    centres = rng.uniform(-10.0, 10.0, (7, 2))
    headings = rng.uniform(-3.0, 3.0, 7)
    points = np.array([c + 10.0 * _axes(h)[1] for c, h in zip(centres, headings)])
    stacked = model.world_cov(points, centres, headings)
    assert stacked.shape == (7, 2, 2)
    for k in range(7):
        np.testing.assert_allclose(stacked[k], model.world_cov(points[k], centres[k],
                                                               headings[k]), rtol=1e-14)


# ---------------------------------------------------------------------------------------------
# projection and frames


def test_project_triangulate_round_trip(model):
    rng = np.random.default_rng(3)
    cam = np.stack([rng.uniform(-10.0, 10.0, 1000), rng.uniform(0.5, 60.0, 1000)], -1)
    uv = model.project(cam)
    np.testing.assert_allclose(uv[:, 0], F_PX * (cam[:, 0] + 0.15) / cam[:, 1], rtol=1e-12)
    np.testing.assert_allclose(uv[:, 1], F_PX * (cam[:, 0] - 0.15) / cam[:, 1], rtol=1e-12)
    np.testing.assert_allclose(uv[:, 0] - uv[:, 1], F_PX * BASELINE / cam[:, 1], rtol=1e-12)
    np.testing.assert_allclose(model.triangulate(uv), cam, rtol=1e-9, atol=1e-9)
    uv2 = np.array([[20.0, 5.0], [-3.0, -4.5], [0.75, -0.75]])
    np.testing.assert_allclose(model.project(model.triangulate(uv2)), uv2, rtol=1e-12,
                               atol=1e-12)


def test_frame_convention(model):
    for heading in (0.0, 0.5 * math.pi, 2.0, -2.5, math.pi):
        centre = np.array([3.0, -7.0])
        ahead = centre + 12.0 * np.array([math.cos(heading), math.sin(heading)])
        cam = stereo.world_to_camera(ahead, centre, heading)
        assert cam[0] == pytest.approx(0.0, abs=1e-12)
        assert cam[1] == pytest.approx(12.0, rel=1e-12)
        # Seen from above (x right, y up), 'right' of the heading is the heading turned
        # clockwise by 90 degrees.
        right = centre + 4.0 * np.array([math.cos(heading - 0.5 * math.pi),
                                         math.sin(heading - 0.5 * math.pi)])
        cam_r = stereo.world_to_camera(right, centre, heading)
        assert cam_r[0] == pytest.approx(4.0, rel=1e-12)
        assert cam_r[1] == pytest.approx(0.0, abs=1e-12)
        # camera_to_world inverts world_to_camera
        p = np.array([-1.0, 2.0])
        back = stereo.camera_to_world(stereo.world_to_camera(p, centre, heading), centre,
                                      heading)
        np.testing.assert_allclose(back, p, atol=1e-12)
        rot = stereo.rotation(heading)
        np.testing.assert_allclose(rot @ rot.T, np.eye(2), atol=1e-15)
        assert np.linalg.det(rot) == pytest.approx(1.0)
    # Facing +x, the point (0, -1) relative to the rig is on the right.
    assert stereo.world_to_camera([0.0, -1.0], [0.0, 0.0], 0.0)[0] > 0
    # The left camera sits at X = -b/2, so it sees the point at a larger column than the right.
    uv = model.project([0.0, 10.0])
    assert uv[0] > uv[1]
    assert stereo.heading_towards([1.0, 1.0], [1.0, 5.0]) == pytest.approx(0.5 * math.pi)


# ---------------------------------------------------------------------------------------------
# visibility


def _exact_edge_x(model, z):
    """Return X with atan2(X, Z) == FOV/2 exactly in floating point (nudged by ulps)."""
    x = z * math.tan(model.half_fov)
    for _ in range(64):
        angle = math.atan2(x, z)
        if angle == model.half_fov:
            return x
        x = math.nextafter(x, -math.inf if angle > model.half_fov else math.inf)
    pytest.skip('no float X with atan2(X, Z) exactly FOV/2 at this Z')


def test_visibility_fov_edges(model):
    z = 10.0
    x_edge = _exact_edge_x(model, z)
    assert model.visible_camera([x_edge, z])
    assert model.visible_camera([-x_edge, z])
    beyond = x_edge * (1.0 + 1e-9)
    assert not model.visible_camera([beyond, z])
    assert not model.visible_camera([-beyond, z])
    # vectorised call agrees with the element-wise calls
    got = model.visible_camera(np.array([[x_edge, z], [beyond, z], [0.0, z], [0.0, -z]]))
    np.testing.assert_array_equal(got, [True, False, True, False])


def test_visibility_behind_and_at_zero_depth(model):
    assert not model.visible_camera([0.0, -5.0])
    assert not model.visible_camera([0.0, 0.0])
    assert not model.visible_camera([1e-3, 0.0])
    assert model.visible_camera([0.0, 1e-3])
    # world level: a point behind the rig
    assert not model.visible([-5.0, 0.0], [0.0, 0.0], 0.0)
    assert model.visible([5.0, 0.0], [0.0, 0.0], 0.0)


def test_visibility_min_disparity_edge(model):
    z_edge = F_PX * BASELINE / D_MIN  # 100 m
    assert F_PX * BASELINE / z_edge == D_MIN  # exact in floating point for these values
    assert model.visible_camera([0.0, z_edge])
    assert not model.visible_camera([0.0, math.nextafter(z_edge, math.inf)])
    assert not model.visible_camera([0.0, z_edge * (1.0 + 1e-9)])
    assert model.visible_camera([0.0, z_edge * (1.0 - 1e-9)])
    # world level, along a heading of 0
    assert model.visible([z_edge * (1.0 - 1e-9), 0.0], [0.0, 0.0], 0.0)
    assert not model.visible([z_edge * (1.0 + 1e-9), 0.0], [0.0, 0.0], 0.0)


# ---------------------------------------------------------------------------------------------
# simulator


def test_simulate_gaussian_statistics(model):
    centre = np.array([1.0, 2.0])
    heading = 0.7
    right, forward = _axes(heading)
    truth = centre + 1.5 * right + 9.0 * forward
    q = model.world_cov(truth, centre, heading)
    rng = np.random.default_rng(99)
    n = 20_000
    ys = np.empty((n, 2))
    for k in range(n):
        y, cov = model.simulate(truth, centre, heading, rng)
        ys[k] = y
        if k < 5:
            np.testing.assert_array_equal(cov, q)
    err = ys - truth
    mean = err.mean(axis=0)
    # mean: every component within 4 standard errors
    se = np.sqrt(np.diag(q) / n)
    assert np.all(np.abs(mean) < 4.0 * se), (mean, se)
    sample = np.cov(err.T)
    assert np.linalg.norm(sample - q) / np.linalg.norm(q) < 0.05
    for r in range(2):
        assert abs(sample[r, r] / q[r, r] - 1.0) < 0.05
    # squared Mahalanobis distances are chi-square(2): mean 2, P(> 13.8155) = 0.1 %
    m2 = np.einsum('ni,ij,nj->n', err, np.linalg.inv(q), err)
    assert abs(m2.mean() - 2.0) < 0.06
    assert np.mean(m2 > -2.0 * math.log(1e-3)) < 0.003


def test_simulate_pixel_mode_rejects_small_disparity(model):
    # At Z = 95 m the true disparity is 1.5789 px, sigma_d = 0.7071 px: a sizeable fraction
    # of the noisy disparities fall below d_min = 1.5 px.
    centre = np.zeros(2)
    heading = 0.3
    right, forward = _axes(heading)
    z = 95.0
    truth = centre + 0.0 * right + z * forward
    d_true = F_PX * BASELINE / z
    rng = np.random.default_rng(5)
    n = 10_000
    kept = []
    for _ in range(n):
        out = model.simulate(truth, centre, heading, rng, mode='pixel')
        if out is None:
            continue
        y, cov = out
        cam = np.array([(y - centre) @ right, (y - centre) @ forward])
        assert F_PX * BASELINE / cam[1] >= D_MIN * (1.0 - 1e-12)
        np.testing.assert_allclose(cov, model.world_cov(y, centre, heading), rtol=1e-12)
        kept.append(y)
    p_reject = 0.5 * math.erfc((d_true - D_MIN) / (SIGMA * math.sqrt(2.0)) / math.sqrt(2.0))
    frac = 1.0 - len(kept) / n
    se = math.sqrt(p_reject * (1.0 - p_reject) / n)
    assert abs(frac - p_reject) < 4.0 * se, (frac, p_reject)


def test_simulate_pixel_mode_statistics(model):
    """Pixel-mode samples match a Monte Carlo of the triangulation written here."""
    centre = np.array([-2.0, 3.0])
    heading = -1.1
    right, forward = _axes(heading)
    cam = np.array([2.0, 10.0])
    truth = centre + cam[0] * right + cam[1] * forward
    rng = np.random.default_rng(6)
    n = 20_000
    ys = np.array([model.simulate(truth, centre, heading, rng, mode='pixel')[0]
                   for _ in range(n)])
    ref_rng = np.random.default_rng(66)
    u_l = F_PX * (cam[0] + 0.5 * BASELINE) / cam[1]
    u_r = F_PX * (cam[0] - 0.5 * BASELINE) / cam[1]
    xs, zs = _triangulate(u_l + ref_rng.normal(0, SIGMA, 200_000),
                          u_r + ref_rng.normal(0, SIGMA, 200_000), F_PX, BASELINE)
    ref = centre + xs[:, None] * right + zs[:, None] * forward
    ref_cov = np.cov(ref.T)
    got_cov = np.cov(ys.T)
    assert np.linalg.norm(got_cov - ref_cov) / np.linalg.norm(ref_cov) < 0.05
    se = np.sqrt(np.diag(ref_cov) / n)
    assert np.all(np.abs(ys.mean(axis=0) - ref.mean(axis=0)) < 4.5 * se)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_simulate_not_visible_returns_none(model, mode):
    rng = np.random.default_rng(0)
    centre = np.zeros(2)
    assert model.simulate([-10.0, 0.0], centre, 0.0, rng, mode=mode) is None  # behind
    assert model.simulate([10.0, 10.0], centre, 0.0, rng, mode=mode) is None  # 45 deg off
    assert model.simulate([150.0, 0.0], centre, 0.0, rng, mode=mode) is None  # d < d_min


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_simulate_seeded_reproducibility(model, mode):
    truth, centre, heading = np.array([10.0, 1.0]), np.zeros(2), 0.05

    def draws(seed):
        rng = np.random.default_rng(seed)
        return [model.simulate(truth, centre, heading, rng, mode=mode) for _ in range(20)]

    a, b, c = draws(42), draws(42), draws(43)
    for (ya, qa), (yb, qb) in zip(a, b):
        np.testing.assert_array_equal(ya, yb)
        np.testing.assert_array_equal(qa, qb)
    assert not all(np.array_equal(ya, yc) for (ya, _), (yc, _) in zip(a, c))


def test_simulate_unknown_mode_raises(model):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match='noise mode'):
        model.simulate([10.0, 0.0], [0.0, 0.0], 0.0, rng, mode='uniform')
    # An invalid argument is rejected whatever the geometry (also when nothing is visible).
    with pytest.raises(ValueError, match='noise mode'):
        model.simulate([-10.0, 0.0], [0.0, 0.0], 0.0, rng, mode='uniform')
