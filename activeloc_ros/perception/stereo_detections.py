"""
Stereo detections on the wire: pixel triples (u_L, v, u_R) of a rectified pair, and intrinsics.

A detector reports each object it finds in a rectified stereo pair as the image coordinates
(u_L, v, u_R) of the same point in the left and right images (pixels, origin at the top-left
corner, u to the right, v down; rectified: one row v for both). With the principal points
c_x,L and c_x,R, the focal length f (px) and the baseline b (m), the model's pixel columns are
u_L - c_x,L and u_R - c_x,R (:mod:`activeloc_ros.estimation.stereo`: u_L = f (X + b/2) / Z),
so the disparity is d = (u_L - c_x,L) - (u_R - c_x,R) and the depth Z = f b / d. The planar
model uses the columns only; v is checked and carried, not used.

:class:`StereoIntrinsics` holds (f, c_x,L, c_x,R, b) and the image size, from a mission's
sensor section (c_x = W / 2, the model's optical axis) or from the two cameras'
sensor_msgs/CameraInfo projection matrices P (3 x 4, row-major; the right one has P[0, 3] =
-f b, the ROS stereo convention).
"""

from dataclasses import dataclass
import math

from activeloc_ros.mission.model import SensorConfig
import numpy as np

IMAGE_ASPECT = 0.75
"""Image height / width of the simulated camera (the mission gives the width only)."""

CLUTTER, INVALID = -1, -2
"""Labels of a detection that is a false one (clutter), or that cannot be triangulated."""

RELATIVE_TOLERANCE = 1e-3
"""CameraInfo and the mission's sensor agree when f, b and W differ by less than this."""


@dataclass(frozen=True)
class StereoIntrinsics:
    """
    Rectified stereo intrinsics: focal length f (px), principal point columns, baseline b (m).

    :param focal_px: f, the rectified focal length of both cameras (px).
    :param cx_left: c_x,L, the left principal point column (px).
    :param cx_right: c_x,R, the right principal point column (px).
    :param cy: c_y, the principal point row (px).
    :param baseline_m: b (m).
    :param width: image width (px); height: image height (px).
    """

    focal_px: float
    cx_left: float
    cx_right: float
    cy: float
    baseline_m: float
    width: int
    height: int

    def __post_init__(self):
        for name in ('focal_px', 'baseline_m'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} must be a positive finite number, got {value!r}')
        for name in ('cx_left', 'cx_right', 'cy'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f'{name} must be a finite number, got {value!r}')
        for name in ('width', 'height'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f'{name} must be an integer >= 1, got {value!r}')

    @classmethod
    def from_sensor(cls, sensor: SensorConfig) -> 'StereoIntrinsics':
        """Return the intrinsics of a mission's sensor: c_x = W / 2, c_y = H / 2."""
        width = int(round(sensor.image_width_px))
        height = max(1, int(round(IMAGE_ASPECT * sensor.image_width_px)))
        return cls(sensor.focal_px, 0.5 * sensor.image_width_px, 0.5 * sensor.image_width_px,
                   0.5 * height, sensor.baseline_m, width, height)

    @classmethod
    def from_projections(cls, P_left, P_right, width, height) -> 'StereoIntrinsics':
        """
        Return the intrinsics of two rectified CameraInfo projection matrices (12 numbers).

        f = P_R[0] (= P_L[0]), c_x,L = P_L[2], c_x,R = P_R[2], c_y = P_R[6], b = -P_R[3] / f.

        :raises ValueError: naming the matrix and the entry that is wrong (non-finite, a
            focal length that is not positive or differs between the cameras, a baseline
            that is not positive, a left camera with P[3] != 0).
        """
        P_left = np.asarray(P_left, dtype=float).reshape(-1)
        P_right = np.asarray(P_right, dtype=float).reshape(-1)
        for name, P in (('left', P_left), ('right', P_right)):
            if P.shape != (12,) or not np.all(np.isfinite(P)):
                raise ValueError(f'{name} camera_info P must be 12 finite numbers, got '
                                 f'{P.tolist()}')
            if not P[0] > 0.0:
                raise ValueError(f'{name} camera_info P[0] (focal length) must be > 0, got '
                                 f'{P[0]!r}: is the camera calibrated?')
        f = float(P_right[0])
        if abs(P_left[0] - f) > RELATIVE_TOLERANCE * f:
            raise ValueError(f'left and right focal lengths differ ({P_left[0]!r} and {f!r} '
                             f'px): the pair is not rectified')
        if P_left[3] != 0.0:
            raise ValueError(f'left camera_info P[3] must be 0 (the left camera is the '
                             f'reference), got {P_left[3]!r}: are left and right swapped?')
        baseline = -float(P_right[3]) / f  # P_R[3] = -f b
        if not baseline > 0.0:
            raise ValueError(f'right camera_info P[3] = {P_right[3]!r} gives baseline '
                             f'{baseline!r} m: P[3] must be -f b < 0')
        return cls(f, float(P_left[2]), float(P_right[2]), float(P_right[6]), baseline,
                   int(width), int(height))

    def projection_matrices(self):
        """Return (P_left, P_right), 12 numbers each, as CameraInfo carries them."""
        P_left = [self.focal_px, 0.0, self.cx_left, 0.0, 0.0, self.focal_px, self.cy, 0.0,
                  0.0, 0.0, 1.0, 0.0]
        P_right = [self.focal_px, 0.0, self.cx_right, -self.focal_px * self.baseline_m,
                   0.0, self.focal_px, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        return P_left, P_right

    def mismatch(self, sensor: SensorConfig) -> str:
        """Return '' if f, b and W agree with the mission's sensor, else what differs."""
        out = []
        for name, have, want in (('focal length', self.focal_px, sensor.focal_px),
                                 ('baseline', self.baseline_m, sensor.baseline_m),
                                 ('image width', float(self.width), sensor.image_width_px)):
            if abs(have - want) > RELATIVE_TOLERANCE * abs(want):
                out.append(f'{name} {have:.6g} (mission {want:.6g})')
        return ', '.join(out)

    def to_model(self, detections) -> np.ndarray:
        """
        Return the model's pixel columns (u_L - c_x,L, u_R - c_x,R) (N, 2) of detections.

        :param detections: (N, 3) image coordinates (u_L, v, u_R).
        :raises ValueError: on a wrong shape.
        """
        det = _detections(detections)
        return np.stack([det[:, 0] - self.cx_left, det[:, 2] - self.cx_right], -1)

    def to_image(self, columns, v=None) -> np.ndarray:
        """Return image detections (N, 3) (u_L, v, u_R) of model columns (N, 2); v: c_y."""
        cols = np.asarray(columns, dtype=float).reshape(-1, 2)
        rows = np.full(len(cols), self.cy) if v is None else np.asarray(v, dtype=float)
        return np.stack([cols[:, 0] + self.cx_left, rows, cols[:, 1] + self.cx_right], -1)


def _detections(detections) -> np.ndarray:
    det = np.asarray(detections, dtype=float)
    if det.size == 0:
        return np.zeros((0, 3))
    if det.ndim != 2 or det.shape[1] != 3:
        raise ValueError(f'detections must have shape (N, 3) (u_L, v, u_R), got {det.shape}')
    return det
