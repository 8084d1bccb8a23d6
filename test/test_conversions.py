"""Plain tests of activeloc_ros.nodes.conversions (message classes only, no rclpy)."""

import math
import sys

from activeloc_ros.nodes import conversions as conv
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, Quaternion
import numpy as np
import pytest
from sensor_msgs.msg import PointField


@pytest.mark.parametrize('yaw', [0.0, 0.3, -2.0, math.pi / 2, 3.1, -3.1, math.pi])
def test_pose_round_trip(yaw):
    stamp = Time(sec=12, nanosec=345)
    msg = conv.pose2d_to_pose_stamped([1.5, -2.25], yaw, stamp, 'map')
    assert msg.header.frame_id == 'map'
    assert msg.header.stamp == stamp
    assert msg.pose.position.z == 0.0
    q = msg.pose.orientation
    assert q.x == 0.0 and q.y == 0.0
    assert math.isclose(q.z ** 2 + q.w ** 2, 1.0)
    position, yaw_back = conv.pose_stamped_to_pose2d(msg)
    np.testing.assert_array_equal(position, [1.5, -2.25])
    # Same angle, wrapped to (-pi, pi].
    assert math.isclose(math.cos(yaw_back), math.cos(yaw), abs_tol=1e-12)
    assert math.isclose(math.sin(yaw_back), math.sin(yaw), abs_tol=1e-12)
    assert -math.pi < yaw_back <= math.pi


def test_yaw_of_non_normalised_quaternion():
    q = conv.yaw_to_quaternion(0.7)
    scaled = Quaternion(x=0.0, y=0.0, z=3.0 * q.z, w=3.0 * q.w)
    assert math.isclose(conv.quaternion_to_yaw(scaled), 0.7, rel_tol=1e-12)
    tiny = Quaternion(x=0.0, y=0.0, z=1e-30 * q.z, w=1e-30 * q.w)
    assert math.isclose(conv.quaternion_to_yaw(tiny), 0.7, rel_tol=1e-12)
    # q and -q are the same rotation.
    negated = Quaternion(x=0.0, y=0.0, z=-q.z, w=-q.w)
    assert math.isclose(conv.quaternion_to_yaw(negated), 0.7, rel_tol=1e-12)


def test_yaw_of_tilted_quaternion_is_heading_of_body_x_axis():
    # Roll by 0.4 about x, then yaw 1.1 about z: q = q_yaw * q_roll.
    cy, sy = math.cos(0.55), math.sin(0.55)
    cr, sr = math.cos(0.2), math.sin(0.2)
    q = Quaternion(x=cy * sr, y=sy * sr, z=sy * cr, w=cy * cr)
    assert math.isclose(conv.quaternion_to_yaw(q), 1.1, rel_tol=1e-12)


@pytest.mark.parametrize('q, match', [
    (Quaternion(x=0.0, y=0.0, z=0.0, w=0.0), 'non-zero'),
    (Quaternion(x=0.0, y=0.0, z=float('nan'), w=1.0), r'quaternion\.z must be finite, got nan'),
    (Quaternion(x=0.0, y=0.0, z=0.0, w=float('inf')), r'quaternion\.w must be finite, got inf'),
    # Pitch by pi/2: the body x axis points along -z, so there is no heading.
    (Quaternion(x=0.0, y=math.sqrt(0.5), z=0.0, w=math.sqrt(0.5)), 'no defined yaw'),
])
def test_bad_quaternion_raises(q, match):
    with pytest.raises(ValueError, match=match):
        conv.quaternion_to_yaw(q)


def test_pose_reader_names_non_finite_coordinate():
    msg = conv.pose2d_to_pose_stamped([0.0, 0.0], 0.0)
    msg.pose.position.y = float('-inf')
    with pytest.raises(ValueError, match=r'position\.y must be finite, got -inf'):
        conv.pose_stamped_to_pose2d(msg)


@pytest.mark.parametrize('position, yaw', [([np.nan, 0.0], 0.0), ([0.0, 1.0], np.inf),
                                           ([1.0, 2.0, 3.0], 0.0)])
def test_pose_writer_rejects_bad_input(position, yaw):
    with pytest.raises(ValueError):
        conv.pose2d_to_pose_stamped(position, yaw)


def test_covariance_layout_is_6x6_row_major_top_left_block():
    P = np.array([[4.0, 1.5], [1.5, 9.0]])
    msg = conv.numpy_to_pose_cov([3.0, -1.0], P, Time(sec=5), 'map')
    assert isinstance(msg, PoseWithCovarianceStamped)
    assert msg.header.frame_id == 'map' and msg.header.stamp.sec == 5
    cov6 = np.array(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(cov6[:2, :2], P)
    rest = cov6.copy()
    rest[:2, :2] = conv.UNUSED_COVARIANCE
    np.testing.assert_array_equal(rest, np.full((6, 6), conv.UNUSED_COVARIANCE))
    assert [msg.pose.covariance[i] for i in conv.COV_XY_INDICES] == [4.0, 1.5, 1.5, 9.0]
    o = msg.pose.pose.orientation
    assert (o.x, o.y, o.z, o.w) == (0.0, 0.0, 0.0, 1.0)
    assert msg.pose.pose.position.z == 0.0


def test_covariance_round_trip_keeps_asymmetry_for_the_filter_to_judge():
    P = np.array([[2.0, 0.25], [0.5, 3.0]])
    x, P_back = conv.pose_cov_to_numpy(conv.numpy_to_pose_cov([1.0, 2.0], P))
    np.testing.assert_array_equal(x, [1.0, 2.0])
    np.testing.assert_array_equal(P_back, P)


def test_covariance_reader_ignores_entries_outside_the_block():
    msg = conv.numpy_to_pose_cov([0.0, 0.0], np.eye(2))
    cov = list(msg.pose.covariance)
    cov[14] = float('nan')  # z variance
    cov[35] = 1e6  # yaw variance
    msg.pose.covariance = cov
    _, P = conv.pose_cov_to_numpy(msg)
    np.testing.assert_array_equal(P, np.eye(2))


@pytest.mark.parametrize('index, label', [(0, 'xx'), (1, 'xy'), (6, 'yx'), (7, 'yy')])
def test_covariance_reader_names_non_finite_entry(index, label):
    msg = conv.numpy_to_pose_cov([0.0, 0.0], np.eye(2))
    cov = list(msg.pose.covariance)
    cov[index] = float('nan')
    msg.pose.covariance = cov
    with pytest.raises(ValueError, match=rf'covariance\[{index}\] \({label}\).*nan'):
        conv.pose_cov_to_numpy(msg)


def test_covariance_reader_names_non_finite_position():
    msg = conv.numpy_to_pose_cov([0.0, 0.0], np.eye(2))
    msg.pose.pose.position.x = float('nan')
    with pytest.raises(ValueError, match=r'position\.x must be finite, got nan'):
        conv.pose_cov_to_numpy(msg)


@pytest.mark.parametrize('x, P, match', [
    ([0.0], np.eye(2), r'x must have shape \(2,\)'),
    ([0.0, 0.0], np.eye(3), r'P must have shape \(2, 2\)'),
    ([0.0, np.nan], np.eye(2), 'x must be finite'),
    ([0.0, 0.0], [[1.0, 0.0], [0.0, np.inf]], 'P must be finite'),
])
def test_covariance_writer_rejects_bad_input(x, P, match):
    with pytest.raises(ValueError, match=match):
        conv.numpy_to_pose_cov(x, P)


@pytest.mark.parametrize('seconds, sec, nanosec', [
    (0.0, 0, 0), (1.5, 1, 500_000_000), (1700000000.25, 1700000000, 250_000_000),
    (2.9999999999, 3, 0)])
def test_stamp_round_trip(seconds, sec, nanosec):
    stamp = conv.seconds_to_stamp(seconds)
    assert (stamp.sec, stamp.nanosec) == (sec, nanosec)
    assert math.isclose(conv.stamp_to_seconds(stamp), seconds, abs_tol=1e-9 * max(1, seconds))


@pytest.mark.parametrize('seconds', [-1.0, float('nan'), float('inf'), 2.0 ** 31])
def test_bad_stamp_raises(seconds):
    with pytest.raises(ValueError):
        conv.seconds_to_stamp(seconds)


def test_stamp_is_zero():
    assert conv.stamp_is_zero(Time())
    assert not conv.stamp_is_zero(Time(nanosec=1))


def test_diagnostic_helpers():
    status = conv.make_status('kf', DiagnosticStatus.WARN, 'rejected',
                              [('target', 't0'), ('fused', 3), ('trace', 0.5)], 'hw')
    assert status.level == DiagnosticStatus.WARN
    assert (status.name, status.message, status.hardware_id) == ('kf', 'rejected', 'hw')
    assert [(kv.key, kv.value) for kv in status.values] == [
        ('target', 't0'), ('fused', '3'), ('trace', '0.5')]
    assert conv.status_values(status) == {'target': 't0', 'fused': '3', 'trace': '0.5'}
    assert conv.make_status('x', 2, '').level == DiagnosticStatus.ERROR
    array = conv.make_diagnostic_array([status], Time(sec=7))
    assert array.header.stamp.sec == 7 and list(array.status) == [status]


@pytest.mark.parametrize('level', [4, -1, b'\x00\x01'])
def test_bad_diagnostic_level_raises(level):
    with pytest.raises(ValueError):
        conv.make_status('x', level, '')


def test_pose_stamped_default_is_accepted_as_yaw_zero():
    # A fresh PoseStamped has the identity quaternion (w = 1).
    position, yaw = conv.pose_stamped_to_pose2d(PoseStamped())
    np.testing.assert_array_equal(position, [0.0, 0.0])
    assert yaw == 0.0


# --- belief clouds and exact stamps ---------------------------------------------------------
def _cloud(n=50, seed=0):
    rng = np.random.default_rng(seed)
    samples = rng.normal(size=(n, 2)) * [3.0, 1e-9] + [1e6, -2.5]
    weights = rng.random(n)
    weights[3] = 0.0  # a zero weight is allowed
    weights[4] = 5e-324  # the smallest subnormal too
    return samples, weights


def test_cloud_round_trip_is_bit_exact():
    samples, weights = _cloud()
    msg = conv.numpy_to_cloud((samples, weights), Time(sec=9, nanosec=7), 'map')
    assert msg.header.frame_id == 'map' and msg.header.stamp == Time(sec=9, nanosec=7)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 50, 24, 50 * 24)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, 8, 1), ('y', 8, 8, 1), ('weight', 16, 8, 1)]
    assert msg.is_dense and msg.is_bigendian == (sys.byteorder == 'big')
    assert len(msg.data) == 50 * 24
    back_samples, back_weights = conv.cloud_to_numpy(msg)
    assert back_samples.dtype == np.float64 and back_weights.dtype == np.float64
    assert back_samples.shape == (50, 2) and back_weights.shape == (50,)
    # Bit for bit, as the planner must see what the kf holds.
    assert back_samples.tobytes() == np.ascontiguousarray(samples).tobytes()
    assert back_weights.tobytes() == weights.tobytes()
    back_samples[0, 0] = 7.0  # a copy, writable, not a view of the message
    assert conv.cloud_to_numpy(msg)[0][0, 0] == samples[0, 0]


def test_empty_cloud_is_no_belief():
    msg = conv.numpy_to_cloud(None, Time(sec=3))
    assert (msg.height, msg.width, msg.row_step, len(msg.data)) == (1, 0, 0, 0)
    assert [f.name for f in msg.fields] == ['x', 'y', 'weight']
    assert conv.cloud_to_numpy(msg) is None


def test_cloud_reader_accepts_another_layout_and_byte_order():
    # y, weight, x with padding, big-endian: read by field name and offset.
    samples, weights = _cloud(7)
    dtype = np.dtype({'names': ['y', 'weight', 'x'], 'formats': ['>f8'] * 3,
                      'offsets': [4, 12, 28], 'itemsize': 40})
    points = np.zeros(7, dtype=dtype)
    points['x'], points['y'], points['weight'] = samples[:, 0], samples[:, 1], weights
    msg = conv.numpy_to_cloud(None)
    msg.fields = [PointField(name='y', offset=4, datatype=PointField.FLOAT64, count=1),
                  PointField(name='weight', offset=12, datatype=PointField.FLOAT64, count=1),
                  PointField(name='x', offset=28, datatype=PointField.FLOAT64, count=1),
                  PointField(name='rgb', offset=0, datatype=PointField.FLOAT32, count=1)]
    msg.is_bigendian, msg.point_step, msg.width, msg.row_step = True, 40, 7, 280
    msg.data = points.tobytes()
    back_samples, back_weights = conv.cloud_to_numpy(msg)
    np.testing.assert_array_equal(back_samples, samples)
    np.testing.assert_array_equal(back_weights, weights)


def _bad_cloud(change):
    msg = conv.numpy_to_cloud(_cloud(5), Time(sec=1))
    change(msg)
    return msg


def _set(**fields):
    def change(msg):
        for name, value in fields.items():
            setattr(msg, name, value)
    return change


def _set_value(field, index, value):
    def change(msg):
        data = bytearray(msg.data)
        data[24 * index + 8 * field:24 * index + 8 * field + 8] = np.float64(value).tobytes()
        msg.data = bytes(data)
    return change


def _field(k, **changes):
    def change(msg):
        fields = list(msg.fields)
        for name, value in changes.items():
            setattr(fields[k], name, value)
        msg.fields = fields
    return change


def _all_weights(value):
    def change(msg):
        for i in range(5):
            _set_value(2, i, value)(msg)
    return change


BAD_CLOUDS = [
    ('frame', lambda m: setattr(m.header, 'frame_id', 'odom'), "frame_id must be 'map'"),
    ('no_weight_field', lambda m: setattr(m, 'fields', list(m.fields)[:2]),
     "field 'weight' is missing"),
    ('float32_x', _field(0, datatype=PointField.FLOAT32), "field 'x' must be one FLOAT64"),
    ('count_2', _field(1, count=2), "field 'y' must be one FLOAT64"),
    ('duplicate', lambda m: setattr(m, 'fields', list(m.fields) + [m.fields[0]]),
     "field 'x' appears twice"),
    ('overlap', _field(1, offset=4), 'overlap'),
    ('outside_point', _field(2, offset=20), 'does not fit in point_step'),
    ('short_data', lambda m: setattr(m, 'data', bytes(m.data)[:-1]), 'data must have'),
    ('row_step', _set(row_step=24 * 4), 'row_step must be'),
    ('width', _set(width=6), 'row_step must be'),
    ('height', _set(height=2), 'height must be 1'),
    ('data_in_empty', _set(width=0), 'an empty cloud'),
    ('nan_x', _set_value(0, 2, math.nan), 'samples must be finite'),
    ('inf_y', _set_value(1, 0, -math.inf), 'samples must be finite'),
    ('nan_weight', _set_value(2, 1, math.nan), 'weights must be finite'),
    ('negative_weight', _set_value(2, 4, -1e-3), 'weights must be >= 0'),
    ('zero_weights', _all_weights(0.0), 'must not all be zero'),
]


@pytest.mark.parametrize('change, words', [c[1:] for c in BAD_CLOUDS],
                         ids=[c[0] for c in BAD_CLOUDS])
def test_cloud_reader_names_what_is_wrong(change, words):
    with pytest.raises(ValueError, match=words):
        conv.cloud_to_numpy(_bad_cloud(change))


@pytest.mark.parametrize('samples, weights, words', [
    (np.zeros((3, 3)), np.ones(3), r'samples must have shape \(3, 2\)'),
    (np.zeros((3, 2)), np.ones((3, 1)), r'weights must have shape \(N,\)'),
    ([[0.0, math.nan]], [1.0], 'samples must be finite'),
    ([[0.0, 0.0]], [math.inf], 'weights must be finite'),
])
def test_cloud_writer_rejects_bad_input(samples, weights, words):
    with pytest.raises(ValueError, match=words):
        conv.numpy_to_cloud((samples, weights))


@pytest.mark.parametrize('sec, nanosec, text', [
    (0, 0, '0.000000000'), (12, 345, '12.000000345'), (1797434533, 999_999_999,
                                                       '1797434533.999999999')])
def test_stamp_text_is_exact(sec, nanosec, text):
    stamp = Time(sec=sec, nanosec=nanosec)
    assert conv.stamp_to_text(stamp) == text
    assert conv.text_to_nanoseconds(text) == conv.stamp_to_nanoseconds(stamp) == \
        sec * 10 ** 9 + nanosec
    assert float(text) == pytest.approx(conv.stamp_to_seconds(stamp), abs=1e-6)


@pytest.mark.parametrize('text', ['', '12', '12.5', '-1.000000000', '1.0000000001', 'nan',
                                  ' 1.000000000', None])
def test_bad_stamp_text_raises(text):
    with pytest.raises(ValueError, match='stamp text'):
        conv.text_to_nanoseconds(text)


def test_restamped_pose_keeps_the_heading_bit_for_bit():
    source = conv.pose2d_to_pose_stamped([1.25, -3.5], 0.0, Time(sec=1), 'map')
    q = source.pose.orientation
    q.z, q.w = 0.30000000000000004, 0.7  # not normalised: the yaw is read as sent
    source.pose.position.z = 4.0
    copy = conv.restamped_pose(source, Time(sec=5, nanosec=6), 'map')
    assert copy.header.stamp == Time(sec=5, nanosec=6) and copy.header.frame_id == 'map'
    assert copy.pose.position.z == 0.0
    position, yaw = conv.pose_stamped_to_pose2d(copy)
    position0, yaw0 = conv.pose_stamped_to_pose2d(source)
    assert position.tobytes() == position0.tobytes() and yaw == yaw0
    assert copy.pose.orientation is not source.pose.orientation
