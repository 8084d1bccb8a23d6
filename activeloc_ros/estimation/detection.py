"""
Detection probability of a stereo rig: the likelihood of a miss, for negative information.

An observation of a target that yields nothing says "the target is probably not where this
view would have seen it". The probability that a target at world point x is measured from
rig pose (c, h) is, with X, Z its camera coordinates and d(x) = f b / Z its true disparity:

    p_d(x | c, h) = (1 - dropout) 1[Z > 0, |atan2(X, Z)| <= FOV/2, d(x) >= d_min] g(x)

with g = 1 in ``gaussian`` mode, so that p_d / (1 - dropout) is exactly
:meth:`~activeloc_ros.estimation.stereo.StereoModel.visible`, and in ``pixel`` mode
g = P(measured disparity >= d_min | x) = Phi((d(x) - d_min) / (sqrt(2) sigma)): independent
N(0, sigma^2) noise on u_L and u_R gives the measured disparity a variance of 2 sigma^2.

The indicator also multiplies the pixel-mode factor because that is what the simulator does
(:meth:`~activeloc_ros.estimation.stereo.StereoModel.simulate`, the sensor node and the
direct loop): a target whose TRUE disparity is below d_min is never measured, and pixel
noise then rejects a measured disparity below d_min. So p_d jumps from 0 to 1/2 at
d(x) = d_min in pixel mode.

Vectorised for the search planner, which scores C candidate views against N samples of a
belief: points (..., N, 2) or (N, 2), centres (..., 2), headings (...,) -> (..., N).
"""

import math

from activeloc_ros.estimation.stereo import StereoModel
import numpy as np

MODES = ('gaussian', 'pixel')


def check_mode(mode) -> str:
    """Return mode if it is 'gaussian' or 'pixel', else raise ValueError naming it."""
    if mode not in MODES:
        raise ValueError(f"noise mode must be 'gaussian' or 'pixel', got {mode!r}")
    return mode


def check_dropout(dropout) -> float:
    """Return dropout as a float in [0, 1], else raise ValueError naming it."""
    try:
        value = float(dropout)
    except (TypeError, ValueError):
        raise ValueError(f'dropout must be a number in [0, 1], got {dropout!r}') from None
    if not 0.0 <= value <= 1.0:  # also rejects nan
        raise ValueError(f'dropout must be in [0, 1], got {value!r}')
    return value


def detection_probability(stereo: StereoModel, points, centre, heading, mode: str,
                          dropout: float = 0.0) -> np.ndarray:
    """
    Return p_d(x | c, h), the probability that targets at `points` are measured.

    :param stereo: the rig's stereo model.
    :param points: world points (..., N, 2) (or (N, 2)).
    :param centre: rig centres (..., 2), broadcast against the points' leading axes.
    :param heading: rig headings (...,) in rad.
    :param mode: 'gaussian' or 'pixel' (see the module docstring).
    :param dropout: probability in [0, 1] that a measurable target yields nothing.
    :return: (..., N) probabilities; gaussian mode gives exactly (1 - dropout) or 0.
    """
    check_mode(mode)
    dropout = check_dropout(dropout)
    p = np.asarray(points, dtype=float)
    c = np.asarray(centre, dtype=float)[..., None, :]
    h = np.asarray(heading, dtype=float)[..., None]
    s, co = np.sin(h), np.cos(h)
    dx, dy = p[..., 0] - c[..., 0], p[..., 1] - c[..., 1]
    # [X, Z] = R(h)^T (x - c), as world_to_camera computes it (bit for bit)
    X = s * dx - co * dy
    Z = co * dx + s * dy
    front = Z > 0.0
    # |atan2(X, Z)| <= FOV/2 as visible_camera tests it. |X| <= Z tan(FOV/2) is the same
    # inequality up to rounding but was not faster (numpy's arctan2 is vectorised).
    visible = front & (np.abs(np.arctan2(X, Z)) <= stereo.half_fov)
    with np.errstate(divide='ignore'):
        disparity = stereo.f * stereo.b / np.where(front, Z, 1.0)  # d = f b / Z
    visible &= disparity >= stereo.d_min
    if mode == 'gaussian':
        prob = visible.astype(float)
    else:
        from scipy.special import ndtr  # ~0.25 s to import: only pixel mode pays for it
        prob = np.zeros(visible.shape)
        scale = math.sqrt(2.0) * stereo.sigma
        # g = Phi((d - d_min) / (sqrt(2) sigma))
        prob[visible] = ndtr((disparity[visible] - stereo.d_min) / scale)
    if dropout:
        prob *= 1.0 - dropout
    return prob


def fan_detection_probability(stereo: StereoModel, points, positions, headings, mode: str,
                              dropout: float = 0.0) -> np.ndarray:
    """
    Return p_d for a fan of headings at each of several positions: (P, H, N).

    The model of :func:`detection_probability`, arranged for the search without
    trigonometry on the P x H x N pairs: with d = x - c and r = |d|, the depth along heading
    h is Z = d . (cos h, sin h), and the point is inside the field of view when
    Z >= r cos(FOV/2) (FOV < 180 deg), in front when Z > 0, and within the disparity limit
    when f b >= d_min Z. Equal to :func:`detection_probability` up to rounding exactly on a
    boundary, and several times faster.

    :param points: (N, 2) world points; positions: (P, 2); headings: (P, H) in rad.
    """
    check_mode(mode)
    dropout = check_dropout(dropout)
    p = np.asarray(points, dtype=float)
    c = np.asarray(positions, dtype=float)
    h = np.asarray(headings, dtype=float)
    dx = p[None, :, 0] - c[:, None, 0]  # (P, N)
    dy = p[None, :, 1] - c[:, None, 1]
    r = np.sqrt(dx * dx + dy * dy)
    Z = np.cos(h)[:, :, None] * dx[:, None, :] + np.sin(h)[:, :, None] * dy[:, None, :]
    fb = stereo.f * stereo.b
    visible = (Z > 0.0) & (Z >= math.cos(stereo.half_fov) * r[:, None, :]) & \
        (fb >= stereo.d_min * Z)  # in front, in the FOV, f b / Z >= d_min
    if mode == 'gaussian':
        prob = visible.astype(float)
    else:
        from scipy.special import ndtr
        prob = np.zeros(visible.shape)
        # g = Phi((d - d_min) / (sqrt(2) sigma)), d = f b / Z
        prob[visible] = ndtr((fb / Z[visible] - stereo.d_min) / (math.sqrt(2.0) * stereo.sigma))
    if dropout:
        prob *= 1.0 - dropout
    return prob


def measurable_area(stereo: StereoModel) -> float:
    """
    Return the area (m^2) of the region a picture can measure: Z <= f b / d_min, in the FOV.

    The triangle 0 < Z <= Z_max = f b / d_min, |X| <= Z tan(FOV/2) of the camera frame, of
    area Z_max^2 tan(FOV/2): what clutter uniform in the field of view is uniform over.
    """
    z_max = stereo.f * stereo.b / stereo.d_min
    return z_max * z_max * math.tan(stereo.half_fov)
