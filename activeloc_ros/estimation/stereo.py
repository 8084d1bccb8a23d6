"""
Stereo camera model: projection, first-order covariance, visibility and a simulator.

Frames: the rig sits at centre c with heading h (optical axis). The camera frame has X
lateral (to the right of the optical axis, seen from above) and Z along the optical axis.
R(h) maps camera (X, Z) coordinates to world (x, y):

    world = c + R(h) @ [X, Z],   R(h) = [[sin h, cos h], [-cos h, sin h]]

Cameras sit at +/- b/2 along the baseline; u_L = f(X + b/2)/Z, u_R = f(X - b/2)/Z.
"""

import math
from typing import Optional, Tuple

from activeloc_ros.mission.model import SensorConfig
import numpy as np


def rotation(heading):
    """
    Return R(h) mapping camera (X, Z) to world (x, y).

    :param heading: scalar or array (...,) of headings in rad.
    :return: array (..., 2, 2).
    """
    h = np.asarray(heading, dtype=float)
    s, c = np.sin(h), np.cos(h)
    return np.stack([np.stack([s, c], -1), np.stack([-c, s], -1)], -2)


def world_to_camera(point, centre, heading):
    """
    Express world points in the camera frame.

    :param point: (..., 2) world points.
    :param centre: (..., 2) rig centres.
    :param heading: (...,) headings.
    :return: (..., 2) camera coordinates (X, Z).
    """
    d = np.asarray(point, dtype=float) - np.asarray(centre, dtype=float)
    rot = rotation(heading)
    # [X, Z] = R(h)^T (p - c)
    return np.einsum('...ji,...j->...i', rot, d)


def camera_to_world(cam, centre, heading):
    """Map camera (X, Z) points (..., 2) to world points (..., 2)."""
    rot = rotation(heading)
    return np.asarray(centre, dtype=float) + np.einsum('...ij,...j->...i', rot, cam)


class StereoModel:
    """
    First-order stereo model (Matthies & Shafer 1987) for one rig.

    All methods are vectorised over leading axes.
    """

    def __init__(self, sensor: SensorConfig):
        self.sensor = sensor
        self.f = sensor.focal_px
        self.b = sensor.baseline_m
        self.sigma = sensor.pixel_sigma_px
        self.d_min = sensor.min_disparity_px
        self.half_fov = 0.5 * sensor.fov_rad

    # --- projection ------------------------------------------------------------------
    def project(self, cam):
        """
        Project camera-frame points to pixel columns.

        :param cam: (..., 2) points (X, Z), Z > 0.
        :return: (..., 2) array of (u_L, u_R).
        """
        cam = np.asarray(cam, dtype=float)
        x, z = cam[..., 0], cam[..., 1]
        u_l = self.f * (x + 0.5 * self.b) / z  # u_L = f (X + b/2) / Z
        u_r = self.f * (x - 0.5 * self.b) / z  # u_R = f (X - b/2) / Z
        return np.stack([u_l, u_r], -1)

    def triangulate(self, uv):
        """
        Triangulate pixel pairs back to camera (X, Z).

        :param uv: (..., 2) array of (u_L, u_R) with positive disparity.
        :return: (..., 2) camera points.
        """
        uv = np.asarray(uv, dtype=float)
        u_l, u_r = uv[..., 0], uv[..., 1]
        d = u_l - u_r
        z = self.f * self.b / d  # Z = f b / d
        x = self.b * (u_l + u_r) / (2.0 * d)  # X = b (u_L + u_R) / (2 d)
        return np.stack([x, z], -1)

    # --- covariance ------------------------------------------------------------------
    def camera_cov(self, cam):
        """
        First-order covariance of a triangulated camera-frame point.

        Q_cam = sigma^2 J J^T with J = [[-b u_R/d^2, b u_L/d^2], [-f b/d^2, f b/d^2]].

        :param cam: (..., 2) points (X, Z), Z > 0.
        :return: (..., 2, 2) covariances in the camera frame.
        """
        uv = self.project(cam)
        u_l, u_r = uv[..., 0], uv[..., 1]
        d2 = (u_l - u_r) ** 2
        fb = self.f * self.b
        jac = np.empty(uv.shape[:-1] + (2, 2))
        jac[..., 0, 0] = -self.b * u_r / d2
        jac[..., 0, 1] = self.b * u_l / d2
        jac[..., 1, 0] = -fb / d2
        jac[..., 1, 1] = fb / d2
        cov = self.sigma ** 2 * jac @ np.swapaxes(jac, -1, -2)
        return 0.5 * (cov + np.swapaxes(cov, -1, -2))

    def world_cov(self, point, centre, heading):
        """
        First-order covariance Q (..., 2, 2) of a world point seen from (centre, heading).

        Q = R(h) Q_cam R(h)^T.
        """
        cam = world_to_camera(point, centre, heading)
        rot = rotation(heading)
        cov = rot @ self.camera_cov(cam) @ np.swapaxes(rot, -1, -2)
        return 0.5 * (cov + np.swapaxes(cov, -1, -2))

    # --- visibility ------------------------------------------------------------------
    def visible_camera(self, cam):
        """
        Return whether camera-frame points (..., 2) can be measured.

        Requires Z > 0, |atan2(X, Z)| <= FOV/2 and disparity f b / Z >= d_min.
        """
        cam = np.asarray(cam, dtype=float)
        x, z = cam[..., 0], cam[..., 1]
        with np.errstate(divide='ignore', invalid='ignore'):
            in_front = z > 0.0
            in_fov = np.abs(np.arctan2(x, z)) <= self.half_fov
            disparity = np.where(in_front, self.f * self.b / np.where(in_front, z, 1.0), 0.0)
        return in_front & in_fov & (disparity >= self.d_min)

    def visible(self, point, centre, heading):
        """Return whether world points (..., 2) are measurable from (centre, heading)."""
        return self.visible_camera(world_to_camera(point, centre, heading))

    # --- simulation ------------------------------------------------------------------
    def simulate(self, true_point, centre, heading, rng: np.random.Generator,
                 mode: str = 'gaussian',
                 believed=None) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """
        Simulate one stereo measurement of a single world point.

        `gaussian`: y ~ N(x_true, Q(x_true, p)), reported with that Q.
        `pixel`: add N(0, sigma^2) to u_L and u_R of the true point, reject a measured
        disparity below d_min, triangulate, and report Q at the measured point.

        (centre, heading) is the rig's TRUE pose: visibility and the picture come from it.
        `believed` = (centre (2,), heading) is the pose the robot believes it had (pose
        noise): the camera-frame point is expressed in the world with it,
        y = c_b + R(h_b) [X, Z], and Q is the model's at the believed pose,
        R(h_b) Q_cam R(h_b)^T, as a real stereo front end would report them. None, or a
        believed pose equal to the true one, is the exact pose (the same numbers bit for
        bit). The random draws are the same either way.

        :return: (y (2,), Q (2, 2)) in the world frame, or None if nothing is measured.
        """
        if mode not in ('gaussian', 'pixel'):  # reject a bad mode even when nothing is seen
            raise ValueError(f"noise mode must be 'gaussian' or 'pixel', got {mode!r}")
        true_point = np.asarray(true_point, dtype=float)
        centre = np.asarray(centre, dtype=float)
        out_centre, out_heading = centre, heading  # the pose y is expressed with
        if believed is not None:
            b_centre = np.asarray(believed[0], dtype=float)
            b_heading = float(believed[1])
            if np.array_equal(b_centre, centre) and b_heading == float(heading):
                believed = None
            else:
                out_centre, out_heading = b_centre, b_heading
        cam = world_to_camera(true_point, centre, heading)
        if not bool(self.visible_camera(cam)):
            return None
        if mode == 'gaussian':
            cov = self.world_cov(true_point, centre, heading)
            y = rng.multivariate_normal(true_point, cov, method='cholesky')
            if believed is None:
                return y, cov
            rot = rotation(out_heading)
            cov = rot @ self.camera_cov(cam) @ rot.T  # Q = R(h_b) Q_cam R(h_b)^T
            y = camera_to_world(world_to_camera(y, centre, heading), out_centre, out_heading)
            return y, 0.5 * (cov + cov.T)
        if mode == 'pixel':
            uv = self.project(cam) + rng.normal(0.0, self.sigma, size=2)
            if uv[0] - uv[1] < self.d_min:
                return None
            cam_meas = self.triangulate(uv)
            y = camera_to_world(cam_meas, out_centre, out_heading)  # y = c_b + R(h_b) [X, Z]
            return y, self.world_cov(y, out_centre, out_heading)
        raise ValueError(f"noise mode must be 'gaussian' or 'pixel', got {mode!r}")


def heading_towards(centre, target) -> float:
    """Return the heading (rad) that points the optical axis from centre at target."""
    d = np.asarray(target, dtype=float) - np.asarray(centre, dtype=float)
    return math.atan2(d[1], d[0])
