"""
The stereo rig's pose from the robot's, and what an uncertain robot pose does to a picture.

The robot (base) pose is (p (2,), theta); the rig is mounted at ``mount`` = (m_x, m_y,
m_yaw) in the base frame (x forward, y left), so the rig centre and heading (optical axis)
are

    c = p + Rz(theta) m_xy,   h = theta + m_yaw,   Rz(t) = [[cos t, -sin t], [sin t, cos t]].

Pose covariances are 3x3 over (x, y, yaw), as in the x, y, yaw rows and columns of a ROS
6x6 pose covariance.

A stereo measurement is a point in the camera frame, expressed in the world with the rig
pose believed at the time: y = c + R(h) [X, Z] (:mod:`activeloc_ros.estimation.stereo`). An
error (dc, dh) of that pose moves y by dc + perp(y - c) dh, perp(v) = (-v_y, v_x), so a
pose covariance S adds J S J^T, J = [I_2 | perp(y - c)], to the measurement's covariance.

In pixel space the same error moves the pixel columns u = (u_L, u_R) of the point by
J_u (dc, dh), J_u = d u / d(c_x, c_y, h) = J_cam [-R(h)^T | (Z, -X)^T] with
J_cam = (1 / Z) [[f, -u_L], [f, -u_R]] (moving the rig by dp moves the point by -J dp in
the rig's eyes, so J_u = -H J with H = d u / d x), and the pixel noise sigma^2 I gets
J_u S J_u^T added.

The white part of a pose error is independent between pictures and these terms model it
exactly (to first order). A constant bias is not: it moves every measurement of a mission
the same way, so added as white noise it is averaged away as if independent (README,
"Pose uncertainty").
"""

import math
from typing import Optional, Tuple

from activeloc_ros.estimation.kalman import FilterInputError
from activeloc_ros.estimation.stereo import rotation, world_to_camera
import numpy as np

NO_MOUNT = (0.0, 0.0, 0.0)

POSE_COV_TOL = 1e-9
"""Relative tolerance of the symmetry and semi-definiteness checks of a pose covariance."""


def _mount(mount) -> np.ndarray:
    m = np.asarray(mount, dtype=float)
    if m.shape != (3,) or not np.all(np.isfinite(m)):
        raise ValueError(f'camera mount must be 3 finite numbers [x, y, yaw], got {mount!r}')
    return m


def _rz(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def rig_from_base(position, yaw: float, mount=NO_MOUNT) -> Tuple[np.ndarray, float]:
    """Return the rig (centre (2,), heading) of a robot at (position (2,), yaw)."""
    m = _mount(mount)
    centre = np.asarray(position, dtype=float) + _rz(yaw) @ m[:2]  # c = p + Rz(theta) m_xy
    return centre, float(yaw + m[2])  # h = theta + m_yaw


def base_from_rig(centre, heading: float, mount=NO_MOUNT) -> Tuple[np.ndarray, float]:
    """Return the robot (position (2,), yaw) that puts the rig at (centre (2,), heading)."""
    m = _mount(mount)
    yaw = float(heading - m[2])
    return np.asarray(centre, dtype=float) - _rz(yaw) @ m[:2], yaw


def rig_covariance(yaw: float, mount, S_base) -> np.ndarray:
    """
    Return the rig pose covariance (3, 3) from the base pose covariance S_base (3, 3).

    The rig centre moves with the base and swings with its yaw: J = [[I_2, dRz/dt m_xy],
    [0, 1]].
    """
    m = _mount(mount)
    S = np.asarray(S_base, dtype=float)
    if S.shape != (3, 3):
        raise ValueError(f'pose covariance must be 3x3, got shape {S.shape}')
    c, s = math.cos(yaw), math.sin(yaw)
    J = np.eye(3)
    J[:2, 2] = np.array([[-s, -c], [c, -s]]) @ m[:2]
    return J @ S @ J.T


def measurement_pose_jacobian(y, centre) -> np.ndarray:
    """Return J (2, 3) = d y / d (c_x, c_y, h) of a point y (2,) seen from rig centre c (2,)."""
    d = np.asarray(y, dtype=float) - np.asarray(centre, dtype=float)
    return np.array([[1.0, 0.0, -d[1]], [0.0, 1.0, d[0]]])


def pose_measurement_covariance(y, centre, S_rig) -> np.ndarray:
    """Return J S_rig J^T (2, 2): what the rig pose covariance adds to measurement y."""
    J = measurement_pose_jacobian(y, centre)
    out = J @ np.asarray(S_rig, dtype=float) @ J.T  # J S J^T
    return 0.5 * (out + out.T)


def filter_pose_cov(S) -> Optional[np.ndarray]:
    """Return :func:`check_pose_cov` of S, None for None; FilterInputError if S is bad."""
    if S is None:
        return None
    try:
        return check_pose_cov(S)
    except ValueError as exc:
        raise FilterInputError(str(exc)) from None


def check_pose_cov(S) -> np.ndarray:
    """
    Return S as a finite, symmetric, positive semi-definite (3, 3) pose covariance.

    :raises ValueError: naming the problem (shape, non-finite entry, asymmetry, negative
        eigenvalue).
    """
    arr = np.asarray(S, dtype=float)
    if arr.shape != (3, 3):
        raise ValueError(f'pose covariance must be 3x3 (x, y, yaw), got shape {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'pose covariance must be finite, got {arr.tolist()}')
    scale = max(1.0, float(np.max(np.abs(arr))))
    if np.max(np.abs(arr - arr.T)) > POSE_COV_TOL * scale:
        raise ValueError(f'pose covariance must be symmetric, got {arr.tolist()}')
    arr = 0.5 * (arr + arr.T)
    low = float(np.linalg.eigvalsh(arr)[0])
    if low < -POSE_COV_TOL * scale:
        raise ValueError(f'pose covariance must be positive semi-definite, smallest '
                         f'eigenvalue {low:.3g}')
    return arr


def pixel_pose_jacobian(stereo, y, centre, heading: float) -> np.ndarray:
    """
    Return J_u (2, 3) = d(u_L, u_R) / d(c_x, c_y, h) of world point y (2,) (module docstring).

    :param stereo: a :class:`~activeloc_ros.estimation.stereo.StereoModel`.
    :raises ValueError: if y is not in front of the rig (Z <= 0).
    """
    cam = world_to_camera(y, centre, heading)
    X, Z = float(cam[0]), float(cam[1])
    if not Z > 0.0:
        raise ValueError(f'point {np.asarray(y).tolist()} is not in front of the rig (Z = {Z:g})')
    uv = stereo.project(cam)
    j_cam = np.array([[stereo.f, -uv[0]], [stereo.f, -uv[1]]]) / Z  # d(u_L, u_R) / d(X, Z)
    d_cam = np.empty((2, 3))
    d_cam[:, :2] = -rotation(heading).T  # d(X, Z) / dc = -R(h)^T
    d_cam[:, 2] = (Z, -X)  # d(X, Z) / dh
    return j_cam @ d_cam


def pixel_pose_covariance(stereo, y, centre, heading: float, S_rig) -> np.ndarray:
    """Return J_u S_rig J_u^T (2, 2): what the rig pose covariance adds to the pixel noise."""
    J = pixel_pose_jacobian(stereo, y, centre, heading)
    out = J @ np.asarray(S_rig, dtype=float) @ J.T
    return 0.5 * (out + out.T)
