"""The stereo front end: triangulation, gates, joint association and the updates it makes."""

import math

from activeloc_ros.estimation.detection import detection_probability, measurable_area
from activeloc_ros.estimation.stereo import camera_to_world, StereoModel, world_to_camera
from activeloc_ros.estimation.target_belief import (
    FILTER, MAX_SEARCH_REOPENS, NEGATIVE, SEARCH, TargetBelief,
)
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.perception.frontend import (
    check_association, check_clutter_rate, prior_names, StereoFrontEnd,
)
from activeloc_ros.perception.stereo_detections import CLUTTER, INVALID, StereoIntrinsics
from activeloc_ros.persistence import decode_array, encode_array
import numpy as np
import pytest
from scipy.stats import multivariate_normal

SENSOR = SensorConfig()
STEREO = StereoModel(SENSOR)
INTR = StereoIntrinsics.from_sensor(SENSOR)
C, H = np.zeros(2), 0.0


def image(points, centre=C, heading=H):
    """Return the image detections (N, 3) of world points, from the geometry alone."""
    cam = world_to_camera(np.asarray(points, dtype=float), centre, heading)
    return INTR.to_image(STEREO.project(cam))


def tight(x, P=None, estimator='world', seed=0):
    return TargetBelief(x, 0.5 * np.eye(2) if P is None else P, SENSOR, 'gaussian',
                        estimator, gate=None, seed=seed)


def test_triangulation_recovers_the_points_and_marks_the_invalid():
    pts = np.array([[10.0, 1.0], [25.0, -4.0]])
    det = np.vstack([image(pts), [[600.0, 10.0, 599.9]], [[np.nan, 1.0, 2.0]]])
    front = StereoFrontEnd(SENSOR)
    points, covs, invalid = front.triangulate(det, C, H)
    np.testing.assert_allclose(points[:2], pts, atol=1e-9)
    np.testing.assert_allclose(covs[0], STEREO.world_cov(pts[0], C, H))
    assert sorted(invalid) == [2, 3] and 'min_disparity_px' in invalid[2]


def test_a_tight_target_takes_its_detection_as_a_kalman_step():
    x, P = np.array([10.0, 0.5]), 0.5 * np.eye(2)
    y = np.array([10.3, 0.2])
    far_clutter = camera_to_world([-15.0, 30.0], C, H)  # 30 m deep, 15 m to the left
    beliefs = [tight(x, P)]
    report = StereoFrontEnd(SENSOR, clutter_rate=1.0).process(
        beliefs, image([y, far_clutter]), C, H)
    assert report.labels.tolist() == [0, CLUTTER] and report.n_clutter == 1
    assert report.targets[0].measured and report.targets[0].detection == 0
    Q = STEREO.world_cov(y, C, H)
    K = P @ np.linalg.inv(P + Q)  # x+ = x + K (y - x), P+ = (I - K) P
    np.testing.assert_allclose(beliefs[0].x, x + K @ (y - x), atol=1e-9)
    np.testing.assert_allclose(beliefs[0].P, (np.eye(2) - K) @ P, atol=1e-9)


def test_an_empty_picture_is_a_miss_of_the_targets_in_view_only():
    beliefs = [tight([10.0, 0.0]), tight([-10.0, 0.0])]  # the second is behind the camera
    report = StereoFrontEnd(SENSOR).process(beliefs, np.zeros((0, 3)), C, H)
    assert [t.index for t in report.targets] == [0]
    assert report.targets[0].update.result == NEGATIVE and not report.targets[0].measured
    assert (beliefs[0].n_negative, beliefs[1].n_negative) == (1, 0)


def test_the_requested_target_is_updated_even_out_of_view():
    beliefs = [tight([-10.0, 0.0])]
    report = StereoFrontEnd(SENSOR).process(beliefs, np.zeros((0, 3)), C, H, requested=0)
    assert report.outcome(0) is not None and report.outcome(0).p_detect == 0.0


@pytest.mark.parametrize('association', ['jpda', 'gnn'])
def test_two_targets_side_by_side_are_told_apart_in_any_order(association):
    xs = np.array([[12.0, 2.0], [12.0, -2.0]])
    ys = xs + np.array([[0.2, -0.1], [-0.1, 0.15]])
    for order in ([0, 1], [1, 0]):
        beliefs = [tight(x) for x in xs]
        report = StereoFrontEnd(SENSOR, clutter_rate=1.0, association=association).process(
            beliefs, image(ys[order]), C, H)
        assert report.labels.tolist() == order
        for i in range(2):
            assert np.linalg.norm(beliefs[i].x - ys[i]) < np.linalg.norm(xs[i] - ys[i])


def test_labels_name_the_detections_under_the_beliefs_as_they_are_and_change_nothing():
    xs = np.array([[12.0, 2.0], [12.0, -2.0]])
    ys = xs + np.array([[0.2, -0.1], [-0.1, 0.15]])
    far_clutter = camera_to_world([-5.0, 30.0], C, H)
    det = np.vstack([image([far_clutter, ys[1], ys[0]]), [[600.0, 10.0, 599.9]]])
    beliefs = [tight(x) for x in xs]
    before = [b.state() for b in beliefs]
    front = StereoFrontEnd(SENSOR, clutter_rate=1.0)
    assert front.labels(beliefs, det, C, H).tolist() == [CLUTTER, 1, 0, INVALID]
    assert [b.state() for b in beliefs] == before
    # the labels the picture gets when it is fused, from the same beliefs
    assert front.process(beliefs, det, C, H).labels.tolist() == [CLUTTER, 1, 0, INVALID]


def test_a_detection_outside_every_gate_is_clutter_whatever_the_clutter_rate():
    beliefs = [tight([10.0, 0.0], 0.01 * np.eye(2))]
    report = StereoFrontEnd(SENSOR, clutter_rate=0.0).process(
        beliefs, image([[10.0, 3.0]]), C, H)  # 3 m aside: far outside the lateral sigma
    assert report.labels.tolist() == [CLUTTER] and not report.targets[0].measured


def test_a_searching_belief_keeps_both_hypotheses_in_clutter():
    belief = TargetBelief([15.0, 0.0], 25.0 * np.eye(2), SENSOR, 'gaussian', 'world', seed=4)
    assert belief.phase == SEARCH
    y, clutter = np.array([13.0, 2.0]), np.array([17.0, -3.0])
    front = StereoFrontEnd(SENSOR, clutter_rate=3.0)
    report = front.process([belief], image([y, clutter]), C, H)
    outcome = report.outcome(0)
    assert 0.0 < outcome.beta_miss < 1.0 and len(outcome.betas) == 2
    samples, weights = belief.cloud()
    near = [float(weights @ (np.linalg.norm(samples - p, axis=1) < 2.0)) for p in (y, clutter)]
    assert min(near) > 0.05  # both modes carry weight: nothing is decided yet


def test_the_pixel_filter_scores_in_pixel_space():
    belief = tight([20.0, 0.0], np.diag([0.5, 3.0]), estimator='pixel')
    assert belief.phase == FILTER
    y = np.array([21.0, 0.1])
    log_p, m2 = belief.predictive(y, STEREO.world_cov(y, C, H), C, H)
    nu, S = belief.filter.innovation(belief.filter.pixels_from_point(y, C, H), C, H)
    assert m2 == pytest.approx(float(nu @ np.linalg.solve(S, nu)))
    Z = world_to_camera(y, C, H)[1]
    want = -0.5 * m2 - 0.5 * math.log(np.linalg.det(S)) - math.log(2 * math.pi) + \
        math.log(STEREO.f ** 2 * STEREO.b / Z ** 3)
    assert log_p == pytest.approx(want)


ZMAX = STEREO.f * STEREO.b / STEREO.d_min  # the sensor's range on the optical axis


def detection_density_on_a_grid(mode, x, P, y):
    """Return the integral of 1[visible(x)] l(y | x) N(x; x, P) by a grid (per m^2 of y)."""
    u, du = np.linspace(-12.0, 12.0, 1201, retstep=True)
    v, dv = np.linspace(-1.5, 1.5, 601, retstep=True)
    pts = np.stack(np.meshgrid(x[0] + u, x[1] + v, indexing='ij'), -1).reshape(-1, 2)
    d = pts - x
    prior = np.exp(-0.5 * np.einsum('ni,ij,nj->n', d, np.linalg.inv(P), d)) / \
        (2.0 * math.pi * math.sqrt(np.linalg.det(P)))
    visible = detection_probability(STEREO, pts, C, H, 'gaussian') > 0.0
    if mode == 'gaussian':
        Q, r = STEREO.world_cov(y, C, H), y - pts
        like = np.exp(-0.5 * np.einsum('ni,ij,nj->n', r, np.linalg.inv(Q), r)) / \
            (2.0 * math.pi * math.sqrt(np.linalg.det(Q)))
    else:  # N(z; h(x), sigma^2 I) |det dz/dy|
        r = STEREO.project(world_to_camera(y, C, H)) - STEREO.project(world_to_camera(pts, C, H))
        like = np.exp(-0.5 * np.sum(r * r, 1) / STEREO.sigma ** 2) / \
            (2.0 * math.pi * STEREO.sigma ** 2) * \
            STEREO.f ** 2 * STEREO.b / world_to_camera(y, C, H)[1] ** 3
    return float(np.sum(prior * visible * like) * du * dv)


@pytest.mark.parametrize('mode, estimator, depth, var', [
    ('gaussian', 'world', 0.0, 2.0), ('gaussian', 'world', -3.0, 2.0),
    ('pixel', 'pixel', 0.0, 2.0), ('pixel', 'pixel', -3.0, 2.0),  # filters
    ('gaussian', 'world', 2.0, 4.0), ('pixel', 'pixel', 2.0, 4.0),  # searches
    ('pixel', 'pixel', 0.0, 4.0)])
def test_a_belief_across_the_sensor_range_scores_only_its_visible_part(mode, estimator,
                                                                       depth, var):
    # One target, one detection inside the range: beta_1 / beta_0 = e / (kappa (1 - P_D)),
    # e the density of a detection there, which only the belief's part in range can yield.
    x, P = np.array([ZMAX + depth, 0.0]), np.diag([var, 0.04])
    belief = TargetBelief(x, P, SENSOR, mode, estimator, gate=None, seed=0)
    assert belief.phase == (FILTER if var < 4.0 else SEARCH)
    y = np.array([ZMAX - 2.0, 0.05])
    front = StereoFrontEnd(SENSOR, clutter_rate=1.0)
    p_detect = belief.detection_probability(C, H)
    outcome = front.process([belief], image([y]), C, H).outcome(0)
    e = math.exp(front.log_clutter_density) * (1.0 - p_detect) * outcome.betas[0] / \
        outcome.beta_miss
    assert e == pytest.approx(detection_density_on_a_grid(mode, x, P, y), rel=0.1)


def test_a_filter_past_the_sensor_range_calls_a_detection_along_its_ray_clutter():
    # The traced case: a filter past the range (P_D 0.001) and a false detection 11 m nearer
    # on its ray, inside its pixel gate. Scored by its whole predictive it took it (beta 0.85).
    x = np.array([ZMAX + 4.5, 0.0])
    belief = TargetBelief(x, np.diag([2.25, 0.7]), SENSOR, 'pixel', 'pixel', seed=0)
    assert belief.phase == FILTER and 1e-3 < belief.detection_probability(C, H) < 0.01
    front = StereoFrontEnd(SENSOR, clutter_rate=1.0)
    report = front.process([belief], image([[30.0, 0.2]]), C, H)
    outcome = report.outcome(0)
    assert report.labels.tolist() == [CLUTTER] and not outcome.measured
    assert outcome.betas[0] < 0.05
    assert math.sqrt(belief.P[1, 1]) > 0.5  # fused, the bearing would leave 4 cm sideways


@pytest.mark.parametrize('value', ['nearest', None, 3])
def test_bad_association_names_are_refused(value):
    with pytest.raises(ValueError, match='association'):
        check_association(value)


@pytest.mark.parametrize('value', [-1.0, math.inf, 'many', None])
def test_bad_clutter_rates_are_refused(value):
    with pytest.raises(ValueError, match='clutter_rate'):
        check_clutter_rate(value)
    with pytest.raises(ValueError, match='clutter_rate'):
        StereoFrontEnd(SENSOR, clutter_rate=value)


def test_invalid_detections_are_labelled_and_never_fused():
    beliefs = [tight([10.0, 0.0])]
    report = StereoFrontEnd(SENSOR).process(beliefs, [[600.0, 1.0, 599.5]], C, H)
    assert report.labels.tolist() == [INVALID] and not report.targets[0].measured


def refuted_after(p_detects, elsewhere=None, nats=math.log(1e3)):
    """
    Return the 1-based picture whose misses first reach `nats` against the filter.

    `elsewhere`: each picture's log(1 + sum_j N(y_j; prior, Q_j) / kappa), or None (0).
    """
    total = 0.0
    for n, p in enumerate(p_detects, start=1):
        total += -math.log(1.0 - p)  # a miss is 1 / (1 - P_D) likelier elsewhere
        total += 0.0 if elsewhere is None else elsewhere[n - 1]
        if total >= nats:
            return n
    return None


def clutter_under_prior(y, prior_mean, prior_cov, clutter_rate=1.0):
    """Return log(1 + N(y; x0, P0 + Q(y)) / kappa) for one clutter-labelled point y."""
    kappa = clutter_rate / measurable_area(STEREO)
    Q = STEREO.world_cov(np.asarray(y, dtype=float), C, H)
    return math.log1p(multivariate_normal(prior_mean, prior_cov + Q).pdf(y) / kappa)


def test_a_filter_sure_of_the_wrong_place_re_opens_when_its_misses_refute_it():
    # The truth is 1 m aside of a filter with sigma 1 cm, 25 m away in pixel noise (P_D
    # about 0.6, so one miss is plausible): its detections fall outside the gate and are
    # labelled clutter. Each picture is 1 / (1 - P_D) times likelier if the target is not
    # where the filter says, and 1 + N(y; prior, Q) / kappa times more if it may be the
    # detection the filter called clutter: the search re-opens at the picture where that
    # reaches 1000, sooner than on the misses alone.
    belief = TargetBelief([25.0, 0.0], 1e-4 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    x0, P0 = np.array([25.0, 0.0]), 100.0 * np.eye(2)  # a 10 m prior, a sure filter
    belief.prior = (x0, P0)
    front = StereoFrontEnd(SENSOR, clutter_rate=1.0)
    assert 0.5 < belief.detection_probability(C, H) < 0.9
    phases, p_detects, evidence = [], [], []
    while belief.phase == FILTER and len(phases) < 30:
        p_detects.append(belief.detection_probability(C, H))
        report = front.process([belief], image([[25.0, 1.0]]), C, H)
        assert report.labels.tolist() == [CLUTTER]
        phases.append(belief.phase)
        evidence.append(belief.miss_evidence)
    elsewhere = clutter_under_prior([25.0, 1.0], x0, P0)
    assert evidence[0] == pytest.approx(-math.log(1.0 - p_detects[0]) + elsewhere, rel=1e-3)
    n = refuted_after(p_detects, [elsewhere] * len(p_detects))
    assert n is not None and n >= 2  # one picture at P_D 0.6 refutes nothing
    assert n < refuted_after(p_detects + [p_detects[-1]] * 30)
    assert phases == [FILTER] * (n - 1) + [SEARCH]
    assert report.targets[0].update.reinitialised and belief.n_reopened == 1
    report = front.process([belief], image([[25.0, 1.0]]), C, H)
    assert report.labels.tolist() == [0]  # the re-opened search takes it


def test_clutter_the_prior_cannot_have_made_adds_no_evidence():
    # The same filter, its detection called clutter, under a 10 cm prior at the filter:
    # the point 1 m away is 10 sigma out of it, so only the miss counts.
    belief = TargetBelief([25.0, 0.0], 1e-4 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    belief.prior = (np.array([25.0, 0.0]), 0.01 * np.eye(2))
    p = belief.detection_probability(C, H)
    StereoFrontEnd(SENSOR, clutter_rate=1.0).process([belief], image([[25.0, 1.0]]), C, H)
    assert belief.miss_evidence == pytest.approx(-math.log(1.0 - p), rel=1e-9)


@pytest.mark.parametrize('value', [-0.1, math.nan, math.inf])
def test_a_bad_elsewhere_evidence_is_refused_and_changes_nothing(value):
    belief = tight([25.0, 0.0])
    with pytest.raises(ValueError, match='log_elsewhere'):
        belief.note_picture(True, 0.5, value)
    assert belief.miss_evidence == 0.0


def test_a_search_re_opened_around_a_filter_stays_within_the_prior():
    # The filter 70 m (7 sigma) from its prior's mean: the search restarts at the product
    # N(x, 10 P + 25 I) N(x0, P0), by the isotropic formula here, not at the filter.
    belief = TargetBelief([70.0, 0.0], 1e-4 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    belief.prior = (np.zeros(2), 100.0 * np.eye(2))
    update = belief.note_picture(True, 1.0 - 1e-4)  # one miss at P_D 0.9999: 9.2 nats
    assert update.reinitialised and belief.phase == SEARCH
    s2 = 10.0 * 1e-4 + 25.0
    w = (1.0 / s2) / (1.0 / s2 + 1.0 / 100.0)
    samples, weights = belief.cloud()
    mean = weights @ samples
    sd = math.sqrt(1.0 / (1.0 / s2 + 1.0 / 100.0))
    assert np.all(np.abs(mean - [w * 70.0, 0.0]) < 4.0 * sd / math.sqrt(len(samples)))
    assert np.sqrt(np.diag(np.cov(samples.T, aweights=weights))) == \
        pytest.approx([sd, sd], rel=0.15)


@pytest.mark.parametrize('clutter', [True, False])
def test_empty_pictures_refute_a_filter_too_and_a_detection_starts_again(clutter):
    # A miss is as unlikely under the filter whether the picture held clutter or nothing;
    # its own detection sets the count back to zero.
    belief = TargetBelief([25.0, 0.0], 1e-4 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    front = StereoFrontEnd(SENSOR, clutter_rate=1.0)
    empty = image([[25.0, 9.0]]) if clutter else np.empty((0, 3))
    p_detects = []
    for _ in range(3):
        p_detects.append(belief.detection_probability(C, H))
        front.process([belief], empty, C, H)
    report = front.process([belief], image([[25.0, 0.0]]), C, H)
    assert report.targets[0].measured and belief.miss_evidence == 0.0
    for k in range(30):
        p_detects.append(belief.detection_probability(C, H))
        front.process([belief], empty, C, H)
        if belief.phase == SEARCH:
            break
    assert refuted_after(p_detects[:3]) is None
    assert k + 1 == refuted_after(p_detects[3:])


def test_a_miss_beside_a_neighbour_taking_the_detection_is_no_evidence():
    # Two filters 15 cm apart (each at its prior's mean, so rule 6 re-opens neither), one
    # detection inside both gates: the nearer takes it, and the other's miss is no
    # evidence against it (the object it sees is there): it is left as it was, and its
    # misses are not counted. An empty picture is evidence: a miss moves it.
    a = TargetBelief([25.0, 0.0], 0.01 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    b = TargetBelief([25.0, 0.15], 0.01 * np.eye(2), SENSOR, 'pixel', 'world', seed=2)
    b.miss_evidence = 5.0
    x_b, P_b = b.x.copy(), b.P.copy()
    front = StereoFrontEnd(SENSOR, clutter_rate=1.0)
    report = front.process([a, b], image([[25.0, 0.0]]), C, H)
    assert report.labels.tolist() == [0] and not report.outcome(1).measured
    assert 'target 0 took the detection' in report.outcome(1).update.reason
    assert (a.phase, b.phase) == (FILTER, FILTER) and b.miss_evidence == 5.0
    np.testing.assert_array_equal(b.x, x_b)
    np.testing.assert_array_equal(b.P, P_b)
    assert b.n_negative == 0
    p_b = b.detection_probability(C, H)
    front.process([a, b], np.empty((0, 3)), C, H)
    assert b.miss_evidence == pytest.approx(5.0 - math.log(1.0 - p_b))
    assert b.n_negative == 1 and not np.allclose(b.P, P_b)


def test_a_prior_names_a_point_by_its_density_spread_included():
    # Rule 6's naming is by density, spread included: at (0, 0.9) the narrow prior is 2.8
    # sigma off and the wide one 0.4 sigma, yet the narrow one's density is the higher.
    narrow = TargetBelief([0.0, 0.0], 0.1 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    wide = TargetBelief([0.0, 3.0], 25.0 * np.eye(2), SENSOR, 'pixel', 'world', seed=2)
    for x in ([0.3, 0.4], [0.0, 1.2], [5.0, 0.0], [0.0, 0.9]):
        dens = [multivariate_normal(b.prior[0], b.prior[1]).logpdf(x) for b in (narrow, wide)]
        assert prior_names(narrow, wide, x) == (dens[0] > dens[1])
        assert prior_names(wide, narrow, x) == (dens[1] > dens[0])
    assert prior_names(narrow, wide, [0.0, 0.9]) and prior_names(wide, narrow, [0.0, 1.2])


def test_of_two_filters_on_one_object_the_less_likely_one_re_opens():
    a = TargetBelief([25.0, 0.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    b = TargetBelief([25.0, 3.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=2)
    b.filter.x = np.array([25.02, 0.01])  # b's filter sits on a's object
    report = StereoFrontEnd(SENSOR).process([a, b], image([[25.0, 0.0]]), C, H)
    assert (a.phase, b.phase) == (FILTER, SEARCH)
    assert report.labels.tolist() == [0]
    assert 'object of target 0' in report.outcome(1).update.reason
    np.testing.assert_allclose(b.x, [25.0, 3.0], atol=1.0)  # from its own prior again


def test_a_filter_on_the_object_of_a_target_out_of_view_re_opens_too():
    # The camera looks away from the object: only the requested target b is in view.
    a = TargetBelief([25.0, 0.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    b = TargetBelief([25.0, 3.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=2)
    b.filter.x = np.array([25.02, 0.01])  # b's filter sits on a's object
    report = StereoFrontEnd(SENSOR).process([a, b], np.zeros((0, 3)), C, math.pi, requested=1)
    assert [t.index for t in report.targets] == [1]
    assert (a.phase, b.phase) == (FILTER, SEARCH)
    assert 'object of target 0' in report.outcome(1).update.reason


def test_a_filter_out_of_view_on_the_object_of_a_target_in_view_re_opens_too():
    # The mirror case: the camera looks away, only the requested target a is in view, and
    # b's filter, out of view, sits on a's object. b re-opens (its prior names that point
    # less well), and the report says so, with b marked out of view.
    a = TargetBelief([25.0, 0.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    b = TargetBelief([25.0, 3.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=2)
    b.filter.x = np.array([25.02, 0.01])
    assert b.detection_probability(C, math.pi) < 1e-3
    report = StereoFrontEnd(SENSOR).process([a, b], np.zeros((0, 3)), C, math.pi, requested=0)
    assert [(t.index, t.in_view) for t in report.targets] == [(0, True), (1, False)]
    assert (a.phase, b.phase) == (FILTER, SEARCH) and b.n_reopened == 1
    assert report.outcome(1).update.reinitialised
    assert 'object of target 0' in report.outcome(1).update.reason


def test_a_filter_out_of_view_elsewhere_or_better_named_is_left_alone():
    a = TargetBelief([25.0, 0.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=1)
    b = TargetBelief([25.0, 3.0], 0.5 * np.eye(2), SENSOR, 'pixel', 'world', seed=2)
    b.filter.x = np.array([25.0, 2.0])  # 2 m from a's: another object
    report = StereoFrontEnd(SENSOR).process([a, b], np.zeros((0, 3)), C, math.pi, requested=0)
    assert [t.index for t in report.targets] == [0] and b.phase == FILTER
    a.filter.x = np.array([25.01, 2.98])  # now a sits on b's object, named after b
    b.filter.x = np.array([25.0, 3.0])
    report = StereoFrontEnd(SENSOR).process([a, b], np.zeros((0, 3)), C, math.pi, requested=0)
    assert [t.index for t in report.targets] == [0]
    assert (a.phase, b.phase) == (SEARCH, FILTER)  # the one in view is the duplicate


def collapsed_search(n_reopened=0):
    """Return a search that lost its support: every sample 20 m ahead, within 1 cm."""
    belief = TargetBelief([15.0, 0.0], 100.0 * np.eye(2), SENSOR, 'gaussian', 'world', seed=3)
    state = belief.state()
    x = decode_array(state['samples']['x'])
    state['samples']['x'] = encode_array([20.0, 0.0] + 0.001 * (x - x.mean(0)))
    state['n_reopened'] = n_reopened
    belief.restore(state)
    return belief


def test_a_collapsed_search_whose_every_sample_was_surely_seen_re_opens_from_its_prior():
    belief = collapsed_search()
    report = StereoFrontEnd(SENSOR).process([belief], np.zeros((0, 3)), C, H)
    update = report.outcome(0).update
    assert update.reinitialised and 'searched out' in update.reason
    samples, weights = belief.cloud()
    assert belief.phase == SEARCH and np.sqrt(np.trace(belief.samples.cov)) > 5.0
    seen = detection_probability(STEREO, samples, C, H, 'gaussian') > 0.0
    assert float(weights @ seen) < 0.01  # the prior again, less what this picture saw


def test_a_refuted_search_stays_when_it_is_wide_or_has_re_opened_enough():
    wide = TargetBelief([20.0, 0.0], 2.5 * np.eye(2), SENSOR, 'gaussian', 'world', seed=3)
    assert wide.phase == SEARCH  # tr 5 m^2, all of it in view: the miss is impossible
    spent = collapsed_search(n_reopened=MAX_SEARCH_REOPENS)
    for belief in (wide, spent):
        before = belief.samples.mean.copy()
        update = StereoFrontEnd(SENSOR).process([belief], np.zeros((0, 3)), C, H).targets[0]
        assert not update.update.reinitialised
        np.testing.assert_array_equal(belief.samples.mean, before)


def test_an_uncertain_picture_moves_a_filter_to_the_moment_match_of_its_branches():
    # A world filter well inside the view, dropout 0.3: a miss leaves N(x, P) as it is
    # (1 - p_d = 0.3 over the whole Gaussian), a detection is the Kalman step. At beta 0.6
    # for the detection the filter holds the mixture's moments, not the detection alone.
    x, P = np.array([10.0, 0.5]), 0.2 * np.eye(2)
    y = np.array([10.6, 0.1])
    Q = STEREO.world_cov(y, C, H)
    K = P @ np.linalg.inv(P + Q)  # x+ = x + K (y - x), P+ = (I - K) P
    x1, P1 = x + K @ (y - x), (np.eye(2) - K) @ P
    for beta, want_x, want_P in (
            (0.6, 0.4 * x + 0.6 * x1, None),
            (0.995, x1, P1)):  # the branch is sure enough: the detection alone
        belief = TargetBelief(x, P, SENSOR, 'gaussian', 'world', dropout=0.3)
        update = belief.associate(C, H, 1.0 - beta, [(y, Q, beta)])
        assert update.result == 'fused'
        if want_P is None:  # sum_b beta_b (P_b + (x_b - x)(x_b - x)^T), by hand
            want_P = np.zeros((2, 2))
            for b, (xb, Pb) in zip((0.4, 0.6), ((x, P), (x1, P1))):
                want_P += b * (Pb + np.outer(xb - want_x, xb - want_x))
        np.testing.assert_allclose(belief.x, want_x, atol=1e-9)
        np.testing.assert_allclose(belief.P, want_P, atol=1e-9)
    # the most probable branch a miss: the picture counts as a miss
    belief = TargetBelief(x, P, SENSOR, 'gaussian', 'world', dropout=0.3)
    assert belief.associate(C, H, 0.7, [(y, Q, 0.3)]).result == NEGATIVE
    np.testing.assert_allclose(belief.x, 0.7 * x + 0.3 * x1, atol=1e-9)
    assert belief.n_negative == 1


def test_a_pixel_filter_takes_the_moment_match_of_its_branches_too():
    # The branches run on copies through the public updates; the merge is their moments.
    import copy
    x, P = np.array([14.0, 1.0]), np.diag([0.3, 0.01])
    belief = TargetBelief(x, P, SENSOR, 'pixel', 'pixel', dropout=0.2)
    dets = [camera_to_world([1.1, 14.5], C, H), camera_to_world([0.9, 13.2], C, H)]
    betas = [0.2, 0.5, 0.3]
    branches = []
    for b in range(3):
        other = copy.deepcopy(belief)
        if b == 0:
            other.miss(C, H)
        else:
            assert other.detect(dets[b - 1], STEREO.world_cov(dets[b - 1], C, H),
                                C, H).result == 'fused'
        assert other.phase == FILTER
        branches.append((other.x, other.P))
    mean = sum(w * xb for w, (xb, _) in zip(betas, branches))
    cov = sum(w * (Pb + np.outer(xb - mean, xb - mean)) for w, (xb, Pb) in zip(betas, branches))
    picture = [(d, STEREO.world_cov(d, C, H), w) for d, w in zip(dets, betas[1:])]
    update = belief.associate(C, H, betas[0], picture)
    assert update.result == 'fused' and belief.phase == FILTER
    np.testing.assert_allclose(belief.x, mean, atol=1e-9)
    np.testing.assert_allclose(belief.P, cov, atol=1e-12)
    assert belief.filter.n_fused == 1  # the counters of the most probable branch


def test_a_filter_re_opens_when_a_search_its_object_is_named_after_takes_its_detection():
    # Filter 0 sits at (12, 0) with its prior 20 m away; search 1's prior is centred there.
    # The most probable event gave the detection to the search (beta 0.6), inside the
    # filter's gate: the object is the search's by rule 6's naming, the filter re-opens.
    front = StereoFrontEnd(SENSOR)
    filt = tight([12.0, 0.0], 0.01 * np.eye(2))
    filt.prior = (np.array([12.0, 20.0]), 100.0 * np.eye(2))
    search = TargetBelief([12.0, 0.5], 100.0 * np.eye(2), SENSOR, 'gaussian', 'world')
    assert (filt.phase, search.phase) == (FILTER, SEARCH)
    labels = np.array([1])
    beta = np.array([[0.6, 0.4], [0.4, 0.6]])  # rows: filter, search; columns: miss, det 0
    log_ratio = np.zeros((2, 1))
    held = front._held_for_searches([filt, search], [0, 1], [0], labels, beta, log_ratio)
    assert held == [(0, 1)]
    # not when the filter's own prior names its estimate better, the search's beta is
    # below RENAME_BETA, or the detection is outside the filter's gate
    filt.prior = (np.array([12.0, 0.0]), 100.0 * np.eye(2))
    assert front._held_for_searches([filt, search], [0, 1], [0], labels, beta,
                                    log_ratio) == []
    filt.prior = (np.array([12.0, 20.0]), 100.0 * np.eye(2))
    low = np.array([[0.6, 0.4], [0.6, 0.4]])
    assert front._held_for_searches([filt, search], [0, 1], [0], labels, low,
                                    log_ratio) == []
    gated = np.array([[-math.inf], [0.0]])
    assert front._held_for_searches([filt, search], [0, 1], [0], labels, beta, gated) == []
