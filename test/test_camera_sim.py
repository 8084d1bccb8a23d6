"""The simulated camera: every target in view, Poisson clutter uniform over what it can measure."""

import copy
import math

from activeloc_ros.estimation.detection import measurable_area
from activeloc_ros.estimation.pixel_filter import pixels_from_point
from activeloc_ros.estimation.stereo import StereoModel, world_to_camera
from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.perception.camera_sim import clutter_stream, simulate_picture
from activeloc_ros.perception.stereo_detections import CLUTTER, StereoIntrinsics
import numpy as np
import pytest
from scipy import stats

SENSOR = SensorConfig()
STEREO = StereoModel(SENSOR)
INTR = StereoIntrinsics.from_sensor(SENSOR)
TRUTHS = np.array([[10.0, 1.0], [8.0, -2.0], [-10.0, 0.0], [50.0, 0.0]])  # 2 in view


def picture(rngs, drop, clutter, **kwargs):
    return simulate_picture(STEREO, INTR, TRUTHS, (np.zeros(2), 0.0), rngs, drop, clutter,
                            **kwargs)


@pytest.mark.parametrize('mode', ['gaussian', 'pixel'])
def test_targets_in_view_are_the_models_measurements(mode):
    rngs = [np.random.default_rng([4, i]) for i in range(len(TRUTHS))]
    twins = copy.deepcopy(rngs)
    pic = picture(rngs, np.random.default_rng(1), clutter_stream(0), mode=mode)
    assert sorted(pic.labels.tolist()) == [0, 1] and pic.detected == [0, 1]
    for i in (0, 1):
        y, _ = STEREO.simulate(TRUTHS[i], np.zeros(2), 0.0, twins[i], mode=mode)
        det = pic.detections[pic.labels == i][0]
        np.testing.assert_allclose(INTR.to_model(det[None])[0],
                                   pixels_from_point(STEREO, y, np.zeros(2), 0.0), atol=1e-9)
        assert det[1] == INTR.cy


def test_dropout_and_an_empty_view():
    rngs = [np.random.default_rng(i) for i in range(4)]
    pic = picture(rngs, np.random.default_rng(1), clutter_stream(0), dropout=1.0)
    assert pic.detections.shape == (0, 3) and pic.dropped == [0, 1]


def test_clutter_is_poisson_and_uniform_over_the_measurable_region():
    rng = clutter_stream(11)
    counts, depths, inside = [], [], []
    z_max = STEREO.f * STEREO.b / STEREO.d_min
    for _ in range(600):
        pic = simulate_picture(STEREO, INTR, np.zeros((0, 2)), (np.zeros(2), 0.0), [],
                               np.random.default_rng(0), rng, clutter_rate=2.0)
        assert np.all(pic.labels == CLUTTER)
        counts.append(len(pic.labels))
        cam = STEREO.triangulate(INTR.to_model(pic.detections))
        depths += cam[:, 1].tolist()
        inside += (np.abs(cam[:, 0]) <= cam[:, 1] * math.tan(STEREO.half_fov) + 1e-9).tolist()
        assert np.all((pic.detections[:, 1] >= 0) & (pic.detections[:, 1] < INTR.height))
    counts = np.array(counts)
    assert abs(counts.mean() - 2.0) < 4 * math.sqrt(2.0 / len(counts))  # Poisson mean
    assert abs(counts.var() - 2.0) < 0.5  # ... and variance
    assert all(inside) and max(depths) <= z_max + 1e-9
    # uniform over the triangle: P(Z <= z) = (z / z_max)^2
    assert stats.kstest(np.array(depths) / z_max, lambda u: np.clip(u, 0, 1) ** 2).pvalue > 1e-3
    assert measurable_area(STEREO) == pytest.approx(0.5 * z_max * 2 * z_max *
                                                    math.tan(STEREO.half_fov))


def test_a_believed_pose_changes_nothing_the_camera_sees():
    rngs, twins = ([np.random.default_rng(i) for i in range(4)] for _ in range(2))
    a = picture(rngs, np.random.default_rng(1), clutter_stream(3), clutter_rate=1.0)
    b = picture(twins, np.random.default_rng(1), clutter_stream(3), clutter_rate=1.0,
                believed_rig=(np.array([0.3, -0.2]), 0.05))
    np.testing.assert_allclose(a.detections, b.detections, atol=1e-9)


def test_a_bad_clutter_rate_is_refused():
    with pytest.raises(ValueError, match='clutter_rate'):
        picture([], np.random.default_rng(0), clutter_stream(0), clutter_rate=-1.0)


def test_measured_points_are_in_front_of_the_camera():
    rngs = [np.random.default_rng(i) for i in range(4)]
    pic = picture(rngs, np.random.default_rng(0), clutter_stream(0), clutter_rate=5.0)
    cam = STEREO.triangulate(INTR.to_model(pic.detections))
    assert np.all(cam[:, 1] > 0)
    assert np.all(world_to_camera(TRUTHS[:2], np.zeros(2), 0.0)[:, 1] > 0)
