"""Stereo intrinsics from a mission or CameraInfo, and image <-> model pixel columns."""

from activeloc_ros.mission.model import SensorConfig
from activeloc_ros.perception.stereo_detections import StereoIntrinsics
import numpy as np
import pytest

SENSOR = SensorConfig()


def test_mission_intrinsics_put_the_optical_axis_at_the_image_centre():
    intr = StereoIntrinsics.from_sensor(SENSOR)
    assert (intr.cx_left, intr.cx_right, intr.width) == (512.0, 512.0, 1024)
    assert intr.focal_px == SENSOR.focal_px and intr.baseline_m == SENSOR.baseline_m
    assert intr.mismatch(SENSOR) == ''


def test_projection_matrices_round_trip():
    intr = StereoIntrinsics(700.0, 320.5, 318.0, 240.0, 0.12, 640, 480)
    back = StereoIntrinsics.from_projections(*intr.projection_matrices(), 640, 480)
    assert back.focal_px == 700.0 and back.cx_left == 320.5 and back.cx_right == 318.0
    assert back.baseline_m == pytest.approx(0.12, rel=1e-12)
    assert 'focal length 700' in back.mismatch(SENSOR)


def test_columns_are_relative_to_each_principal_point():
    intr = StereoIntrinsics(700.0, 320.0, 310.0, 240.0, 0.12, 640, 480)
    det = np.array([[330.0, 100.0, 300.0]])
    np.testing.assert_array_equal(intr.to_model(det), [[10.0, -10.0]])
    np.testing.assert_array_equal(intr.to_image(intr.to_model(det), [100.0]), det)
    assert intr.to_model(np.zeros((0, 3))).shape == (0, 2)
    with pytest.raises(ValueError, match='shape'):
        intr.to_model(np.zeros((2, 2)))


@pytest.mark.parametrize('edit, match', [
    (lambda L, R: R.__setitem__(3, 5.0), 'baseline'),
    (lambda L, R: L.__setitem__(3, -10.0), 'left camera_info P'),
    (lambda L, R: L.__setitem__(0, 800.0), 'not rectified'),
    (lambda L, R: R.__setitem__(0, 0.0), 'focal length'),
    (lambda L, R: R.__setitem__(2, float('nan')), 'finite'),
])
def test_bad_projection_matrices_are_refused(edit, match):
    L, R = (list(p) for p in StereoIntrinsics.from_sensor(SENSOR).projection_matrices())
    edit(L, R)
    with pytest.raises(ValueError, match=match):
        StereoIntrinsics.from_projections(L, R, 1024, 768)


@pytest.mark.parametrize('kwargs', [{'focal_px': 0.0}, {'baseline_m': float('nan')},
                                    {'width': 0}, {'cy': float('inf')}])
def test_bad_intrinsics_are_refused(kwargs):
    args = {'focal_px': 700.0, 'cx_left': 1.0, 'cx_right': 1.0, 'cy': 1.0, 'baseline_m': 0.1,
            'width': 10, 'height': 10}
    args.update(kwargs)
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        StereoIntrinsics(**args)
