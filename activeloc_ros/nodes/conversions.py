"""
Convert between ROS messages and numpy: the only module that does.

Conventions (README, 'ROS 2 interface'):

* Planar poses live in the x-y plane of the message frame (``map``); the heading (yaw) is a
  rotation about +z, stored as the quaternion (0, 0, sin(yaw/2), cos(yaw/2)). Reading a
  quaternion accepts any non-zero scale (it need not be normalised) and ignores roll/pitch
  by projecting on the plane; the yaw returned is in (-pi, pi].
* ``PoseWithCovarianceStamped.pose.covariance`` is the 6x6 row-major matrix over
  (x, y, z, rot_x, rot_y, rot_z). A 2-D estimate (x (2,), P (2, 2)) fills the top-left 2x2
  block: indices 0 (xx), 1 (xy), 6 (yx), 7 (yy). Every other entry, including the z and
  rotation variances, is written as :data:`UNUSED_COVARIANCE` = 0.0, as Nav2's AMCL does for
  the components a planar estimate does not have (z is fixed by the plane, a point target
  has no orientation); a zero-variance z also makes RViz draw the 2-D ellipse as a flat
  disc. Readers use only the 2x2 block and ignore the rest. The pose orientation of an
  estimate is the identity quaternion.
* Stamps: ``builtin_interfaces/Time`` <-> float seconds (non-negative, finite), <-> integer
  nanoseconds (exact), and <-> the text ``'<sec>.<nanosec, 9 digits>'`` of a ``kf`` status
  (exact, and a valid float literal of the seconds).
* A belief cloud (samples (N, 2), weights (N,)) is a ``sensor_msgs/PointCloud2`` of height 1
  and width N with the float64 fields ``x``, ``y``, ``weight`` (offsets 0, 8, 16, point_step
  24, the host's byte order, is_dense); no belief (None, a target handed over to its filter)
  is the empty cloud, width 0. The round trip is bit-exact.
* A picture's stereo detections (N, 3) (u_L, v, u_R), image pixels of a rectified pair, are a
  ``sensor_msgs/PointCloud2`` of height 1 and width N with the fields ``u_l``, ``v``,
  ``u_r`` (:data:`DETECTION_FIELDS`; written float64, read float32 or float64, any offsets
  and byte order; other fields are ignored). A picture with no detection is the empty
  cloud: it still says "nothing was seen" (negative information).
* The stereo intrinsics are the two cameras' ``sensor_msgs/CameraInfo``: the rectified
  projection matrices P (the right one with P[3] = -f b) and the image size.
* An occupancy map is a ``nav_msgs/OccupancyGrid`` as map_server publishes it: frame
  ``map``, ``info.width`` columns and ``info.height`` rows of ``info.resolution`` m, row 0 at
  ``info.origin`` (the outer corner of cell (0, 0); its orientation a rotation about z
  only), ``data`` row by row with -1 (unknown) or 0..100 (occupancy in %). It becomes an
  :class:`~activeloc_ros.world.occupancy.OccupancyMap` (obstacles: a value v with
  v / 100 >= occupied_thresh, and -1 unless allow_unknown; inflated by robot_radius_m).

Every reader and writer raises ValueError naming the offending field and value when a number
is not finite (or a shape is wrong); structural checks on covariances (symmetry, positive
definiteness) are left to :func:`activeloc_ros.estimation.kalman.check_cov`.
"""

import array
from enum import Enum
import math
import re
import sys
from typing import Iterable, Optional, Sequence, Tuple, Union

from activeloc_ros.world.occupancy import OccupancyMap
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, Quaternion
from nav_msgs.msg import OccupancyGrid
import numpy as np
from sensor_msgs.msg import CameraInfo, PointCloud2, PointField

UNUSED_COVARIANCE = 0.0
"""Value written to every 6x6 covariance entry outside the top-left x-y block."""

COV_XY_INDICES = (0, 1, 6, 7)
"""Row-major indices of P[0, 0], P[0, 1], P[1, 0], P[1, 1] in the 6x6 covariance."""

_NANOSECONDS = 1_000_000_000
_INT32_MAX = 2 ** 31 - 1
_STAMP_TEXT = re.compile(r'([0-9]{1,10})\.([0-9]{9})')

CLOUD_FIELDS = ('x', 'y', 'weight')
"""The fields of a belief cloud, float64 each, at offsets 0, 8, 16."""
CLOUD_POINT_STEP = 24

DETECTION_FIELDS = ('u_l', 'v', 'u_r')
"""The fields of a stereo detection cloud, in the order of a detection (u_L, v, u_R)."""
_FIELD_FORMATS = {PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8'}

DiagnosticLevel = Union[int, bytes]
Cloud = Optional[Tuple[np.ndarray, np.ndarray]]  # (samples (N, 2), weights (N,)) or None


def _finite(name: str, value) -> float:
    """Return value as a float, or raise ValueError naming it if it is not finite."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a number, got {value!r}') from None
    if not math.isfinite(number):
        raise ValueError(f'{name} must be finite, got {number!r}')
    return number


def _finite_array(name: str, values, shape: Tuple[int, ...]) -> np.ndarray:
    """Return values as a float array of `shape`, or raise ValueError naming it."""
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be numeric, got {values!r}') from None
    if arr.shape != shape:
        raise ValueError(f'{name} must have shape {shape}, got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} must be finite, got {arr.tolist()}')
    return arr


# --- stamps -------------------------------------------------------------------------------


def stamp_to_seconds(stamp: Time) -> float:
    """Return a builtin_interfaces/Time as float seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def seconds_to_stamp(seconds: float) -> Time:
    """
    Return float seconds as a builtin_interfaces/Time (nanoseconds rounded to nearest).

    :raises ValueError: if `seconds` is not finite, negative, or beyond the int32 range.
    """
    value = _finite('stamp seconds', seconds)
    if value < 0.0:
        raise ValueError(f'stamp seconds must be >= 0, got {value!r}')
    # Split first: value * 1e9 in floating point would lose nanoseconds of a Unix time.
    sec = math.floor(value)
    nanosec = int(round((value - sec) * _NANOSECONDS))  # value - sec is exact
    if nanosec == _NANOSECONDS:
        sec, nanosec = sec + 1, 0
    if sec > _INT32_MAX:
        raise ValueError(f'stamp seconds must be <= {_INT32_MAX}, got {value!r}')
    return Time(sec=sec, nanosec=nanosec)


def stamp_is_zero(stamp: Time) -> bool:
    """Return True for the all-zero stamp (the 'unset' value of a fresh message)."""
    return stamp.sec == 0 and stamp.nanosec == 0


def stamp_to_nanoseconds(stamp: Time) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds (exact)."""
    return int(stamp.sec) * _NANOSECONDS + int(stamp.nanosec)


def nanoseconds_to_stamp(nanoseconds: int) -> Time:
    """Return integer nanoseconds (>= 0) as a builtin_interfaces/Time (exact)."""
    nanoseconds = int(nanoseconds)
    if nanoseconds < 0:
        raise ValueError(f'stamp nanoseconds must be >= 0, got {nanoseconds}')
    return Time(sec=nanoseconds // _NANOSECONDS, nanosec=nanoseconds % _NANOSECONDS)


def stamp_to_text(stamp: Time) -> str:
    """Return a stamp as the exact text '<sec>.<nanosec, 9 digits>', e.g. '12.000000345'."""
    return f'{int(stamp.sec)}.{int(stamp.nanosec):09d}'


def text_to_nanoseconds(text: str) -> int:
    """
    Return the integer nanoseconds of a stamp text written by :func:`stamp_to_text`.

    :raises ValueError: if `text` is not of the form '<sec>.<nanosec, 9 digits>'.
    """
    match = _STAMP_TEXT.fullmatch(text) if isinstance(text, str) else None
    if match is None:
        raise ValueError(f"stamp text must be '<sec>.<9 digits>', got {text!r}")
    return int(match.group(1)) * _NANOSECONDS + int(match.group(2))


# --- orientation --------------------------------------------------------------------------


def yaw_to_quaternion(yaw: float) -> Quaternion:
    """Return the unit quaternion of a rotation by `yaw` (rad) about +z."""
    half = 0.5 * _finite('yaw', yaw)
    return Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def quaternion_to_yaw(q: Quaternion) -> float:
    """
    Return the yaw (rad, in (-pi, pi]) of a quaternion, which need not be normalised.

    Uses yaw = atan2(2 (w z + x y), w^2 + x^2 - y^2 - z^2), where both arguments scale with
    |q|^2, so any non-zero multiple of a unit quaternion gives the same yaw.

    :raises ValueError: if a component is not finite, the quaternion is zero, or its
        heading is undefined (the body x axis points along +-z).
    """
    x = _finite('quaternion.x', q.x)
    y = _finite('quaternion.y', q.y)
    z = _finite('quaternion.z', q.z)
    w = _finite('quaternion.w', q.w)
    norm2 = x * x + y * y + z * z + w * w
    if not norm2 > 0.0 or not math.isfinite(norm2):
        raise ValueError(f'quaternion must be non-zero and finite, got {(x, y, z, w)!r}')
    sin_part = 2.0 * (w * z + x * y)
    cos_part = w * w + x * x - y * y - z * z
    if math.hypot(sin_part, cos_part) <= 1e-12 * norm2:
        raise ValueError(f'quaternion has no defined yaw (x axis along z): {(x, y, z, w)!r}')
    return math.atan2(sin_part, cos_part)


# --- poses --------------------------------------------------------------------------------


def pose_stamped_to_pose2d(msg: PoseStamped) -> Tuple[np.ndarray, float]:
    """
    Return (position (2,), yaw) of a PoseStamped; z and the frame are not checked.

    :raises ValueError: on a non-finite coordinate or an unusable quaternion.
    """
    p = msg.pose.position
    position = np.array([_finite('position.x', p.x), _finite('position.y', p.y)])
    return position, quaternion_to_yaw(msg.pose.orientation)


def pose2d_to_pose_stamped(position, yaw: float, stamp: Optional[Time] = None,
                           frame_id: str = 'map') -> PoseStamped:
    """
    Build a PoseStamped at (position (2,), yaw) with z = 0.

    :param stamp: header stamp (default: zero).
    :raises ValueError: on a non-finite position or yaw.
    """
    xy = _finite_array('position', position, (2,))
    msg = PoseStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.position.x = float(xy[0])
    msg.pose.position.y = float(xy[1])
    msg.pose.position.z = 0.0
    msg.pose.orientation = yaw_to_quaternion(yaw)
    return msg


def restamped_pose(msg: PoseStamped, stamp: Optional[Time] = None,
                   frame_id: str = 'map') -> PoseStamped:
    """
    Return a copy of a PoseStamped with a new header (and z = 0).

    x, y and the quaternion are copied as they are, so :func:`pose_stamped_to_pose2d` reads
    the copy bit for bit as the original: a rig pose passed on keeps its exact heading.
    """
    out = PoseStamped()
    out.header.frame_id = frame_id
    if stamp is not None:
        out.header.stamp = stamp
    out.pose.position.x = float(msg.pose.position.x)
    out.pose.position.y = float(msg.pose.position.y)
    out.pose.position.z = 0.0
    q = msg.pose.orientation
    out.pose.orientation = Quaternion(x=float(q.x), y=float(q.y), z=float(q.z), w=float(q.w))
    return out


def pose_cov_to_numpy(msg: PoseWithCovarianceStamped) -> Tuple[np.ndarray, np.ndarray]:
    """
    Return (x (2,), P (2, 2)) of a PoseWithCovarianceStamped.

    P is read from the top-left 2x2 block of the 6x6 row-major covariance as is (not
    symmetrised); the other 32 entries and the orientation are ignored.

    :raises ValueError: on a non-finite x, y or 2x2 covariance entry.
    """
    p = msg.pose.pose.position
    x = np.array([_finite('position.x', p.x), _finite('position.y', p.y)])
    cov = msg.pose.covariance
    if len(cov) != 36:
        raise ValueError(f'covariance must have 36 entries, got {len(cov)}')
    names = ('covariance[0] (xx)', 'covariance[1] (xy)', 'covariance[6] (yx)',
             'covariance[7] (yy)')
    entries = [_finite(n, cov[i]) for n, i in zip(names, COV_XY_INDICES)]
    return x, np.array(entries).reshape(2, 2)


def numpy_to_pose_cov(x, P, stamp: Optional[Time] = None,
                      frame_id: str = 'map') -> PoseWithCovarianceStamped:
    """
    Build a PoseWithCovarianceStamped from x (2,) and P (2, 2).

    Position z = 0, orientation identity, covariance entries outside the x-y block are
    :data:`UNUSED_COVARIANCE`.

    :param stamp: header stamp (default: zero).
    :raises ValueError: on a wrong shape or a non-finite entry.
    """
    xy = _finite_array('x', x, (2,))
    cov2 = _finite_array('P', P, (2, 2))
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.pose.pose.position.x = float(xy[0])
    msg.pose.pose.position.y = float(xy[1])
    msg.pose.pose.position.z = 0.0
    msg.pose.pose.orientation = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    cov6 = np.full(36, UNUSED_COVARIANCE)
    cov6[list(COV_XY_INDICES)] = cov2.ravel()
    msg.pose.covariance = cov6.tolist()
    return msg


# --- belief clouds ------------------------------------------------------------------------


def _cloud_dtype(big_endian: bool, offsets=(0, 8, 16), itemsize=CLOUD_POINT_STEP) -> np.dtype:
    order = '>' if big_endian else '<'
    return np.dtype({'names': list(CLOUD_FIELDS), 'formats': [order + 'f8'] * 3,
                     'offsets': list(offsets), 'itemsize': itemsize})


def _float64_cloud(names, stamp: Optional[Time], frame_id: str) -> PointCloud2:
    """Return an empty PointCloud2 of height 1 with float64 fields `names`, packed, host order."""
    msg = PointCloud2()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.height = 1
    msg.fields = [PointField(name=name, offset=8 * k, datatype=PointField.FLOAT64, count=1)
                  for k, name in enumerate(names)]
    msg.is_bigendian = sys.byteorder == 'big'
    msg.point_step = 8 * len(names)
    msg.is_dense = True
    return msg


def _fields_by_name(msg: PointCloud2) -> dict:
    """Return {name: PointField} of a cloud; ValueError if a name appears twice."""
    fields = {}
    for field in msg.fields:
        if field.name in fields:
            raise ValueError(f'field {field.name!r} appears twice')
        fields[field.name] = field
    return fields


def _point_count(msg: PointCloud2) -> int:
    """Return the points of a cloud of height 1 (0: empty), checking that the sizes add up."""
    n = int(msg.height) * int(msg.width)
    if n == 0:
        if len(msg.data):
            raise ValueError(f'an empty cloud ({msg.height} x {msg.width}) must have no data, '
                             f'got {len(msg.data)} bytes')
        return 0
    if msg.height != 1:
        raise ValueError(f'height must be 1, got {msg.height}')
    if msg.row_step != msg.point_step * msg.width:
        raise ValueError(f'row_step must be point_step * width = '
                         f'{msg.point_step * msg.width}, got {msg.row_step}')
    if len(msg.data) != msg.row_step:
        raise ValueError(f'data must have row_step = {msg.row_step} bytes, got '
                         f'{len(msg.data)}')
    return n


def numpy_to_cloud(cloud: Cloud, stamp: Optional[Time] = None,
                   frame_id: str = 'map') -> PointCloud2:
    """
    Build the PointCloud2 of a belief: (samples (N, 2), weights (N,)), or None (empty cloud).

    :param stamp: header stamp (default: zero).
    :raises ValueError: on a wrong shape or a non-finite sample or weight.
    """
    msg = _float64_cloud(CLOUD_FIELDS, stamp, frame_id)
    if cloud is None:
        msg.width, msg.row_step = 0, 0
        return msg
    samples, weights = cloud
    w = np.asarray(weights, dtype=float)
    if w.ndim != 1:
        raise ValueError(f'weights must have shape (N,), got {w.shape}')
    xy = _finite_array('samples', samples, (w.size, 2))
    if not np.all(np.isfinite(w)):
        raise ValueError('weights must be finite')
    points = np.empty(w.size, dtype=_cloud_dtype(msg.is_bigendian))
    points['x'], points['y'], points['weight'] = xy[:, 0], xy[:, 1], w
    msg.width = int(w.size)
    msg.row_step = CLOUD_POINT_STEP * msg.width
    msg.data = points.tobytes()
    return msg


def cloud_to_numpy(msg: PointCloud2, frame_id: str = 'map') -> Cloud:
    """
    Return (samples (N, 2), weights (N,)) of a belief cloud, or None for the empty cloud.

    Accepts any PointCloud2 of height 1 (or an empty one) whose fields include x, y and
    weight, each one float64 (count 1) inside the point, in either byte order; other fields
    are ignored. The arrays are new float64 copies, bit for bit the values sent.

    :raises ValueError: naming what is wrong: the frame is not `frame_id`, a field is
        missing, repeated or of another type, the sizes do not add up, a value is not
        finite, a weight is negative or every weight is zero.
    """
    if msg.header.frame_id != frame_id:
        raise ValueError(f'frame_id must be {frame_id!r}, got {msg.header.frame_id!r}')
    fields = _fields_by_name(msg)
    for name in CLOUD_FIELDS:
        field = fields.get(name)
        if field is None:
            raise ValueError(f'field {name!r} is missing (fields: '
                             f'{", ".join(repr(f.name) for f in msg.fields) or "none"})')
        if field.datatype != PointField.FLOAT64 or field.count != 1:
            raise ValueError(f'field {name!r} must be one FLOAT64 ({PointField.FLOAT64}), got '
                             f'datatype {field.datatype} count {field.count}')
        if field.offset + 8 > msg.point_step:
            raise ValueError(f'field {name!r} at offset {field.offset} does not fit in '
                             f'point_step {msg.point_step}')
    offsets = sorted(fields[name].offset for name in CLOUD_FIELDS)
    if offsets[1] - offsets[0] < 8 or offsets[2] - offsets[1] < 8:
        raise ValueError(f'fields x, y, weight overlap (offsets '
                         f'{[fields[k].offset for k in CLOUD_FIELDS]})')
    n = _point_count(msg)
    if n == 0:
        return None
    dtype = _cloud_dtype(bool(msg.is_bigendian), [fields[k].offset for k in CLOUD_FIELDS],
                         msg.point_step)
    points = np.frombuffer(msg.data, dtype=dtype, count=n)
    samples = np.empty((n, 2))
    samples[:, 0], samples[:, 1] = points['x'], points['y']
    weights = np.array(points['weight'], dtype=float)
    if not np.all(np.isfinite(samples)):
        raise ValueError(f'samples must be finite ({int(np.sum(~np.isfinite(samples)))} '
                         f'non-finite coordinates)')
    if not np.all(np.isfinite(weights)):
        raise ValueError(f'weights must be finite ({int(np.sum(~np.isfinite(weights)))} '
                         f'non-finite)')
    if np.any(weights < 0.0):
        raise ValueError(f'weights must be >= 0, got {float(weights.min())!r}')
    if not weights.sum() > 0.0:
        raise ValueError('weights must not all be zero')
    return samples, weights


# --- stereo detections and intrinsics -----------------------------------------------------


def detections_to_cloud(detections, stamp: Optional[Time] = None,
                        frame_id: str = '') -> PointCloud2:
    """
    Build the PointCloud2 of a picture's detections (N, 3) (u_L, v, u_R), fields float64.

    :raises ValueError: on a wrong shape or a non-finite coordinate.
    """
    det = np.asarray(detections, dtype=float)
    det = _finite_array('detections', det.reshape(-1, 3) if det.size else np.zeros((0, 3)),
                        (det.size // 3, 3))
    msg = _float64_cloud(DETECTION_FIELDS, stamp, frame_id)
    msg.width = len(det)
    msg.row_step = msg.point_step * msg.width
    msg.data = np.ascontiguousarray(det, dtype='=f8').tobytes()
    return msg


def cloud_to_detections(msg: PointCloud2) -> np.ndarray:
    """
    Return the detections (N, 3) (u_L, v, u_R), float64, of a detection cloud.

    Accepts any PointCloud2 of height 1 (or an empty one) whose fields include u_l, v and
    u_r, each one FLOAT32 or FLOAT64 (count 1) inside the point, in either byte order; other
    fields are ignored.

    :raises ValueError: naming what is wrong: a field missing, repeated, of another type or
        outside the point, sizes that do not add up, a coordinate that is not finite.
    """
    fields = _fields_by_name(msg)
    formats = []
    for name in DETECTION_FIELDS:
        field = fields.get(name)
        if field is None:
            raise ValueError(f'field {name!r} is missing (fields: '
                             f'{", ".join(repr(f.name) for f in msg.fields) or "none"}): a '
                             f'detection cloud has fields {", ".join(DETECTION_FIELDS)}')
        if field.datatype not in _FIELD_FORMATS or field.count != 1:
            raise ValueError(f'field {name!r} must be one FLOAT32 ({PointField.FLOAT32}) or '
                             f'FLOAT64 ({PointField.FLOAT64}), got datatype {field.datatype} '
                             f'count {field.count}')
        size = 4 if field.datatype == PointField.FLOAT32 else 8
        if field.offset + size > msg.point_step:
            raise ValueError(f'field {name!r} at offset {field.offset} does not fit in '
                             f'point_step {msg.point_step}')
        formats.append(('>' if msg.is_bigendian else '<') + _FIELD_FORMATS[field.datatype])
    spans = sorted((fields[n].offset, fields[n].offset + int(f[-1])) for n, f in
                   zip(DETECTION_FIELDS, formats))
    if any(a[1] > b[0] for a, b in zip(spans, spans[1:])):
        raise ValueError(f'fields u_l, v, u_r overlap (offsets '
                         f'{[fields[k].offset for k in DETECTION_FIELDS]})')
    n = _point_count(msg)
    if n == 0:
        return np.zeros((0, 3))
    dtype = np.dtype({'names': list(DETECTION_FIELDS), 'formats': formats,
                      'offsets': [fields[k].offset for k in DETECTION_FIELDS],
                      'itemsize': msg.point_step})
    points = np.frombuffer(bytes(msg.data), dtype=dtype, count=n)
    det = np.stack([points[name].astype(float) for name in DETECTION_FIELDS], -1)
    bad = ~np.all(np.isfinite(det), axis=1)
    if np.any(bad):
        raise ValueError(f'detections must be finite (detection {int(np.argmax(bad))} is '
                         f'{det[int(np.argmax(bad))].tolist()})')
    return det


def camera_info_message(P, width: int, height: int, stamp: Optional[Time] = None,
                        frame_id: str = '') -> CameraInfo:
    """
    Build the CameraInfo of one rectified camera with projection matrix P (12 numbers).

    K is P's left 3x3 block, R the identity, no distortion (the images are rectified).
    """
    P = [float(v) for v in np.asarray(P, dtype=float).reshape(12)]
    msg = CameraInfo()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = 'plumb_bob'
    msg.d = [0.0] * 5
    msg.k = [P[0], P[1], P[2], P[4], P[5], P[6], P[8], P[9], P[10]]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = P
    return msg


def camera_info_projection(msg: CameraInfo) -> Tuple[np.ndarray, int, int]:
    """
    Return (P (12,), width, height) of a CameraInfo.

    :raises ValueError: for a non-finite P or an image size of zero.
    """
    P = _finite_array('camera_info P', list(msg.p), (12,))
    if msg.width < 1 or msg.height < 1:
        raise ValueError(f'camera_info image size must be at least 1 x 1, got {msg.width} x '
                         f'{msg.height}')
    return P, int(msg.width), int(msg.height)


# --- occupancy grids ----------------------------------------------------------------------

MAP_AXIS_TOLERANCE = 1e-9
"""Largest |(q.x, q.y)| / |q| of a map origin's quaternion: a rotation about z only."""


def _map_yaw(q: Quaternion) -> float:
    """Return the yaw of a map origin's quaternion, which must rotate about z only."""
    x, y, z, w = (_finite(f'info.origin.orientation.{k}', getattr(q, k)) for k in 'xyzw')
    norm = math.sqrt(x * x + y * y + z * z + w * w)
    if not norm > 0.0:
        raise ValueError('info.origin.orientation must be a non-zero quaternion, got '
                         f'{(x, y, z, w)!r}')
    if math.hypot(x, y) > MAP_AXIS_TOLERANCE * norm:
        raise ValueError('info.origin.orientation must be a rotation about z (x = y = 0), '
                         f'got {(x, y, z, w)!r}')
    return math.remainder(2.0 * math.atan2(z, w), 2.0 * math.pi)


def occupancy_grid_to_map(msg: OccupancyGrid, occupied_thresh: float = 0.65,
                          allow_unknown: bool = False, robot_radius_m: float = 0.0,
                          frame_id: str = 'map') -> OccupancyMap:
    """
    Return the OccupancyMap of a nav_msgs/OccupancyGrid (module docstring).

    :param occupied_thresh: a value v is an obstacle when v / 100 >= occupied_thresh.
    :param allow_unknown: whether unknown cells (-1) are free.
    :param robot_radius_m: the obstacles' inflation radius (m).
    :param frame_id: the frame the grid must be in.
    :raises ValueError: naming what is wrong: the frame_id, width * height against the data's
        length, a non-finite or non-positive resolution, a non-finite origin, an origin
        quaternion that is not a rotation about z, a value outside -1..100.
    """
    if msg.header.frame_id != frame_id:
        raise ValueError(f'frame_id must be {frame_id!r}, got {msg.header.frame_id!r}')
    info = msg.info
    width, height = int(info.width), int(info.height)
    if width == 0 or height == 0:
        raise ValueError(f'info.width and info.height must be > 0, got {width} x {height}')
    # rclpy holds int8[] as array.array('b'): read it without copying element by element.
    data = np.frombuffer(msg.data, dtype=np.int8) if isinstance(msg.data, array.array) \
        else np.asarray(msg.data)
    if data.ndim != 1 or data.size != width * height:
        raise ValueError(f'data must hold info.width * info.height = {width} * {height} = '
                         f'{width * height} values, got {data.size}')
    bad = np.flatnonzero((data < -1) | (data > 100))
    if bad.size:
        raise ValueError(f'data values must be -1 (unknown) or 0..100, got data[{bad[0]}] = '
                         f'{int(data[bad[0]])} ({bad.size} such values)')
    resolution = _finite('info.resolution', info.resolution)
    if not resolution > 0.0:
        raise ValueError(f'info.resolution must be > 0, got {resolution!r}')
    position = info.origin.position
    origin = (_finite('info.origin.position.x', position.x),
              _finite('info.origin.position.y', position.y),
              _map_yaw(info.origin.orientation))
    return OccupancyMap.from_grid(width, height, resolution, origin, data,
                                  occupied_thresh=occupied_thresh, allow_unknown=allow_unknown,
                                  robot_radius_m=robot_radius_m)


def occupancy_grid_message(values, resolution: float, origin, stamp: Optional[Time] = None,
                           frame_id: str = 'map') -> OccupancyGrid:
    """
    Build the nav_msgs/OccupancyGrid of occupancy values, as map_server publishes a map file.

    :param values: (H, W) integers -1 or 0..100, [row, column], row 0 at the origin
        (MapFile.values).
    :param resolution: cell size in m, > 0.
    :param origin: (x, y, yaw) of the outer corner of cell (0, 0).
    :param stamp: header stamp and info.map_load_time (default: zero).
    :raises ValueError: on values outside -1..100, a bad resolution or origin.
    """
    grid = np.asarray(values)
    if grid.ndim != 2 or 0 in grid.shape:
        raise ValueError(f'values must be a non-empty (H, W) array, got shape {grid.shape}')
    if grid.dtype.kind not in 'iu' or np.any((grid < -1) | (grid > 100)):
        raise ValueError('values must be integers -1 (unknown) or 0..100')
    res = _finite('resolution', resolution)
    if not res > 0.0:
        raise ValueError(f'resolution must be > 0, got {res!r}')
    x, y, yaw = _finite_array('origin', origin, (3,))
    msg = OccupancyGrid()
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
        msg.info.map_load_time = stamp
    msg.info.resolution = res
    msg.info.height, msg.info.width = (int(n) for n in grid.shape)
    msg.info.origin.position.x, msg.info.origin.position.y = float(x), float(y)
    msg.info.origin.orientation = yaw_to_quaternion(float(yaw))
    msg.data = array.array('b', grid.astype(np.int8).ravel().tobytes())
    return msg


# --- diagnostics --------------------------------------------------------------------------


def _level_bytes(level: DiagnosticLevel) -> bytes:
    """Return a diagnostic level (int 0..3 or the message's 1-byte constant) as bytes."""
    if isinstance(level, (bytes, bytearray)):
        if len(level) != 1:
            raise ValueError(f'diagnostic level must be one byte, got {level!r}')
        value = level[0]
    else:
        value = int(level)
    if value not in (0, 1, 2, 3):
        raise ValueError(f'diagnostic level must be OK, WARN, ERROR or STALE, got {level!r}')
    return bytes([value])


def make_status(name: str, level: DiagnosticLevel, message: str,
                values: Iterable[Tuple[str, object]] = (),
                hardware_id: str = '') -> DiagnosticStatus:
    """
    Build a DiagnosticStatus; every value becomes plain text, none is refused.

    Enum members (the ``str`` enums of :mod:`activeloc_ros.nodes.interface`) become their
    plain value, in the name, message and hardware_id as in keys and values. Numbers, numpy
    scalars and 0-d arrays included, become plain number text that float() (or int()) reads
    back exactly: floats their repr ('88.875', 'nan'), integers their digits; booleans are
    'true'/'false'; sequences '[a, b]' (see :func:`_value_text`).

    :param level: DiagnosticStatus.OK/WARN/ERROR/STALE (bytes) or the int 0..3.
    :param values: (key, value) pairs, kept in order.
    """
    status = DiagnosticStatus()
    status.level = _level_bytes(level)
    status.name = _value_text(name)
    status.message = _value_text(message)
    status.hardware_id = _value_text(hardware_id)
    status.values = [KeyValue(key=_value_text(k), value=_value_text(v)) for k, v in values]
    return status


def _value_text(value) -> str:
    """
    Return the plain text of a status value; every value gets one, none is refused.

    Numbers come out as Python would print a plain number, whatever their type: numpy
    scalars and 0-d arrays are unwrapped first, since repr(np.float64(x)) is
    'np.float64(x)' under numpy 2 (and np.float64 is a float subclass, so it must not reach
    repr as it is). Floats use repr (the shortest text that float() reads back to the same
    double, 'nan', 'inf'), integers str, booleans 'true'/'false' (as ROS parameters and
    YAML write them). Sequences (list, tuple, arrays) become '[a, b, ...]' of their items.
    """
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, np.ndarray):
        value = value.item() if value.ndim == 0 else value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()  # numpy scalar -> the Python bool, int, float, complex or str
    if isinstance(value, (bool, np.bool_)):
        return 'true' if value else 'false'
    if isinstance(value, (float, np.floating)):  # np.longdouble stays numpy after item()
        return repr(float(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))  # int(): an IntEnum or other int subclass prints its number
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_value_text(item) for item in value) + ']'
    return str(value)


def make_diagnostic_array(statuses: Sequence[DiagnosticStatus],
                          stamp: Optional[Time] = None) -> DiagnosticArray:
    """Build a DiagnosticArray holding `statuses`, stamped `stamp` (default: zero)."""
    msg = DiagnosticArray()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.status = list(statuses)
    return msg


def status_values(status: DiagnosticStatus) -> dict:
    """Return a DiagnosticStatus's key/values as a dict (a later duplicate key wins)."""
    return {kv.key: kv.value for kv in status.values}
