"""SampleBelief.predictive and associate (JPDA mixtures) against grid integration."""

import math

from activeloc_ros.estimation.detection import detection_probability
from activeloc_ros.estimation.pixel_filter import pixels_from_point
from activeloc_ros.estimation.sample_belief import SampleBelief
from activeloc_ros.estimation.stereo import StereoModel, world_to_camera
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.persistence import decode_array, encode_array
import numpy as np
import pytest

SENSOR = SensorConfig()
STEREO = StereoModel(SENSOR)
X0, P0 = np.array([10.0, 0.0]), np.diag([9.0, 4.0])
C, H = np.zeros(2), 0.0
Y1, Y2 = np.array([8.0, 1.0]), np.array([12.5, -1.5])
GX, GY = np.linspace(-5.0, 25.0, 601), np.linspace(-15.0, 15.0, 601)
CELL = (GX[1] - GX[0]) * (GY[1] - GY[0])
PTS = np.stack([a.ravel() for a in np.meshgrid(GX, GY, indexing='ij')], 1)


def prior_density():
    d = PTS - X0
    return np.exp(-0.5 * np.einsum('ni,ij,nj->n', d, np.linalg.inv(P0), d)) / \
        (2.0 * math.pi * math.sqrt(np.linalg.det(P0)))


def likelihood(mode, y):
    """Return 1[visible] l(meas | x) on the grid, in the measurement's own space."""
    visible = detection_probability(STEREO, PTS, C, H, 'gaussian') > 0.0
    if mode == 'gaussian':
        Q = STEREO.world_cov(y, C, H)
        r = PTS - y
        return visible * np.exp(-0.5 * np.einsum('ni,ij,nj->n', r, np.linalg.inv(Q), r)) / \
            (2.0 * math.pi * math.sqrt(np.linalg.det(Q)))
    z = pixels_from_point(STEREO, y, C, H)
    cam = world_to_camera(PTS, C, H)
    cam[:, 1] = np.where(cam[:, 1] > 0.1, cam[:, 1], 1.0)
    r = z - STEREO.project(cam)
    s2 = STEREO.sigma ** 2
    return visible * np.exp(-0.5 * np.sum(r * r, 1) / s2) / (2.0 * math.pi * s2)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
@pytest.mark.parametrize('y', [Y1, Y2])
def test_predictive_density_matches_the_grid(mode, y):
    belief = SampleBelief(X0, P0, SENSOR, mode, n_samples=4000, seed=3)
    log_p, m2 = belief.predictive(y, STEREO.world_cov(y, C, H), C, H)
    grid = float(np.sum(prior_density() * likelihood(mode, y)) * CELL)
    if mode == 'pixel':  # a density of z, per px^2: |det dz/dy| = f^2 b / Z^3 per m^2
        grid *= STEREO.f ** 2 * STEREO.b / world_to_camera(y, C, H)[1] ** 3
    assert log_p == pytest.approx(math.log(grid), abs=0.1)
    assert 0.0 <= m2 < 1.0  # y lies inside the prior's samples


def test_predictive_changes_nothing():
    belief = SampleBelief(X0, P0, SENSOR, 'pixel', n_samples=500, seed=1)
    before = belief.state()
    belief.predictive(Y1, STEREO.world_cov(Y1, C, H), C, H)
    assert belief.state() == before
    assert belief.predictive(np.array([-5.0, 0.0]), np.eye(2), C, H) == (-math.inf, math.inf)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_associate_gives_the_branch_mixture(mode):
    betas = (0.2, 0.5, 0.3)
    means, covs = [], []
    for seed in range(10):
        belief = SampleBelief(X0, P0, SENSOR, mode, n_samples=2000, seed=seed)
        belief.associate(C, H, betas[0], [(Y1, STEREO.world_cov(Y1, C, H), betas[1]),
                                          (Y2, STEREO.world_cov(Y2, C, H), betas[2])])
        means.append(belief.mean)
        covs.append(belief.cov)
    prior = prior_density()
    branches = [prior * (1.0 - detection_probability(STEREO, PTS, C, H, mode)),
                prior * likelihood(mode, Y1), prior * likelihood(mode, Y2)]
    post = sum(b * p / p.sum() for b, p in zip(betas, branches))  # sum_k beta_k pi_k
    m = post @ PTS
    cov = ((PTS - m) * post[:, None]).T @ (PTS - m)
    np.testing.assert_allclose(np.mean(means, axis=0), m, atol=0.15)
    np.testing.assert_allclose(np.diag(np.mean(covs, axis=0)), np.diag(cov), rtol=0.08)


def grid_picture_likelihood(picture):
    """Return L(x) on the grid of a picture kept by associate(): its branches' a (gaussian)."""
    centre, heading, log_a0, detections = picture
    visible = detection_probability(STEREO, PTS, centre, heading, 'gaussian') > 0.0
    out = np.zeros(len(PTS)) if log_a0 is None else math.exp(log_a0) * (1.0 - visible)
    for (y, Q, _, _, _), log_a in detections:
        r = PTS - y
        out = out + math.exp(log_a) * visible * np.exp(
            -0.5 * np.einsum('ni,ij,nj->n', r, np.linalg.inv(Q), r)) / \
            (2.0 * math.pi * math.sqrt(np.linalg.det(Q)))
    return out


def test_samples_drawn_away_from_a_target_find_it_again():
    # Picture 1 (from below the prior): detection T or a miss, half and half. Then the
    # samples are drawn away to F, as a run of clutter does (set by hand: the state a long
    # mission reached), and picture 2 (T out of view, F on the edge of the view) holds a
    # detection beside F (beta 0.5). The exact posterior, prior x L1 x L2 on the grid with the
    # pictures' own coefficients, keeps about half its mass at T; a proposal of the
    # samples' kernels only never goes back there.
    T, F = np.array([11.0, 1.5]), np.array([6.0, -1.0])
    c1, c2 = np.array([11.0, -6.0]), np.array([4.0, -8.0])
    h2 = math.atan2(F[1] - c2[1], F[0] - c2[0]) + STEREO.half_fov  # F on the right edge
    inside = h2 - STEREO.half_fov + 0.05
    y2 = c2 + 7.28 * np.array([math.cos(inside), math.sin(inside)])  # 0.36 m inside the edge
    near_T = np.linalg.norm(PTS - T, axis=1) < 2.0
    masses, means, exact = [], [], []
    for seed in range(4):
        belief = SampleBelief(X0, P0, SENSOR, 'gaussian', n_samples=1000, seed=seed)
        belief.associate(c1, math.pi / 2.0, 0.5, [(T, 0.3 * np.eye(2), 0.5)])
        rng = np.random.default_rng(seed)
        belief._x = F + 0.3 * rng.standard_normal((belief.n, 2))
        belief._w = np.full(belief.n, 1.0 / belief.n)
        belief.associate(c2, h2, 0.5, [(y2, 0.3 * np.eye(2), 0.5)])
        post = prior_density()
        for picture in belief._pictures:
            post = post * grid_picture_likelihood(picture)
        post /= post.sum()
        assert 0.2 < float(post[near_T].sum()) < 0.8  # the case this test is about
        masses.append(float(belief.weights[np.linalg.norm(belief.samples - T, axis=1) <
                                           2.0].sum()))
        means.append(belief.mean)
        exact.append((float(post[near_T].sum()), post @ PTS))
    # a few dozen proposals at T carry its mass: each run is noisy, their mean is not
    assert min(masses) > 0.3
    assert np.mean(masses) == pytest.approx(np.mean([m for m, _ in exact]), abs=0.1)
    np.testing.assert_allclose(np.mean(means, axis=0), np.mean([x for _, x in exact], axis=0),
                               atol=0.5)


def test_one_branch_is_a_plain_miss_or_detection_bit_for_bit():
    Q = STEREO.world_cov(Y1, C, H)
    a, b = (SampleBelief(X0, P0, SENSOR, 'pixel', n_samples=300, seed=5) for _ in range(2))
    a.associate(C, H, 1.0, [(Y1, Q, 0.0)])
    b.miss(C, H)
    assert a.state() == b.state()
    a.associate(C, H, 1e-9, [(Y1, Q, 1.0)])
    b.detect(Y1, Q, C, H)
    assert a.state() == b.state()


def test_a_mixture_survives_the_state_file():
    Q1, Q2 = STEREO.world_cov(Y1, C, H), STEREO.world_cov(Y2, C, H)
    a = SampleBelief(X0, P0, SENSOR, 'gaussian', n_samples=300, seed=2)
    a.associate(C, H, 0.3, [(Y1, Q1, 0.4), (Y2, Q2, 0.3)])
    b = SampleBelief(X0, P0, SENSOR, 'gaussian', n_samples=300, seed=99)
    b.restore(a.state())
    probe = np.array([[9.0, 0.5], [11.0, -1.0]])
    np.testing.assert_array_equal(a.log_target(probe), b.log_target(probe))
    for belief in (a, b):
        belief.miss(np.array([0.0, 5.0]), -0.3)
    assert a.state() == b.state()


def test_associate_refuses_bad_probabilities():
    belief = SampleBelief(X0, P0, SENSOR, 'gaussian', n_samples=100, seed=0)
    with pytest.raises(ValueError, match='association probabilities'):
        belief.associate(C, H, -0.5, [(Y1, np.eye(2), 0.5)])
    with pytest.raises(ValueError, match='association probabilities'):
        belief.associate(C, H, math.nan, [])


def test_predictive_gates_on_the_seen_kernels_when_the_heaviest_are_out_of_view():
    belief = SampleBelief(np.zeros(2), 25.0 * np.eye(2), SENSOR, 'gaussian', n_samples=1000,
                          seed=2)
    state = belief.state()  # nearly all the weight behind the camera, a trace in front
    x = decode_array(state['x'])
    w = np.where(x[:, 0] < 0.0, 1.0, 1e-9)
    state['w'] = encode_array(w / w.sum())
    belief.restore(state)
    y = np.array([30.0, 0.0])  # far: long along the ray, no Kalman step reaches behind
    log_p, m2 = belief.predictive(y, STEREO.world_cov(y, C, H), C, H)
    assert math.isfinite(log_p) and 0.0 <= m2 < math.inf  # the seen kernels gate it
