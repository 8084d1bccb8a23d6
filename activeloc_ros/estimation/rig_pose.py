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
"""

import math
from typing import Tuple

import numpy as np

NO_MOUNT = (0.0, 0.0, 0.0)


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
    return J @ np.asarray(S_rig, dtype=float) @ J.T
