"""
Generated missions: hexagonal target lattices and seeded true positions.

``make_hex_mission(10, seed=0)`` reproduces the ``hex10`` preset exactly (same sha256), so
benchmarks over M use the same geometry and draws as the preset at M = 10.
"""

import dataclasses
import math
from typing import Optional

from activeloc_ros.mission.config import load_mission, mission_from_dict, mission_to_dict
from activeloc_ros.mission.model import Mission
import numpy as np

#: Coordinates produced here are rounded to this many decimals (micrometres), so that preset
#: files can state them literally and reproduce them exactly.
DECIMALS = 6

#: Distance (m) between the robot start and the lattice's bounding box, on the -x side.
START_OFFSET_M = 50.0


def hex_lattice(m: int, spacing: float = 100.0) -> np.ndarray:
    """
    Return the first `m` points of a hexagonal lattice, ordered compactly.

    The lattice holds (spacing * (a + b/2), spacing * b * sqrt(3)/2) for integers a, b: rows
    of points ``spacing`` apart at y = 0, +-spacing*sqrt(3)/2, ... Points are ordered by
    distance from c = (1.5 * spacing, 0), the midpoint of the edge between (spacing, 0) and
    (2 * spacing, 0), then by angle about c in [0, 2 pi) counted from +x. Taking the m nearest
    points to an edge midpoint keeps every prefix compact; the first 10 points are exactly
    the rows y = 0: x = 0, 100, 200, 300 and y = +-86.60254: x = 50, 150, 250 (for spacing
    100). Coordinates are rounded to DECIMALS decimals.

    :param m: number of points, >= 1.
    :param spacing: distance between neighbouring points (m), > 0.
    :return: array of shape (m, 2).
    """
    if isinstance(m, bool) or not isinstance(m, int) or m < 1:
        raise ValueError(f'm must be an int >= 1, got {m!r}')
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f'spacing must be finite and > 0, got {spacing!r}')
    # A window of n rows/columns about c holds a disc of radius ~(n - 1) * 0.87 * spacing,
    # i.e. > 2.7 (n - 1)^2 >= m points: more than enough candidates.
    n = int(math.ceil(math.sqrt(m))) + 3
    b, a = np.meshgrid(np.arange(-n, n + 1), np.arange(-n, n + 3), indexing='ij')
    points = np.stack([spacing * (a + 0.5 * b), spacing * b * (math.sqrt(3.0) / 2.0)],
                      axis=-1).reshape(-1, 2)
    offsets = points - np.array([1.5 * spacing, 0.0])
    distance = np.round(np.hypot(offsets[:, 0], offsets[:, 1]) / spacing, 9)
    angle = np.round(np.mod(np.arctan2(offsets[:, 1], offsets[:, 0]), 2.0 * math.pi), 9)
    order = np.lexsort((angle, distance))[:m]
    result = np.round(points[order], DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    return result


def draw_true_positions(means, covs, seed: int, max_sigma: float = 1.5) -> np.ndarray:
    """
    Draw one true position per prior, each within `max_sigma` (Mahalanobis) of its mean.

    For target i in order: z ~ N(0, I_2) from ``np.random.default_rng(seed)``, redrawn while
    |z| > max_sigma; x_i = mean_i + L_i z with L_i the Cholesky factor of cov_i; rounded to
    DECIMALS decimals. The presets' literal true positions were made this way.

    :param means: (M, 2) prior means.
    :param covs: (M, 2, 2) prior covariances (symmetric positive definite).
    :return: (M, 2) true positions.
    """
    means = np.asarray(means, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    if len(covs) != len(means):
        raise ValueError(f'got {len(means)} means but {len(covs)} covariances')
    rng = np.random.default_rng(seed)
    out = np.empty_like(means)
    for i, (mean, cov) in enumerate(zip(means, covs)):
        z = rng.standard_normal(2)
        while np.hypot(z[0], z[1]) > max_sigma:
            z = rng.standard_normal(2)
        out[i] = mean + np.linalg.cholesky(cov) @ z
    return np.round(out, DECIMALS) + 0.0


def make_hex_mission(m: int, seed: int = 0, rho: float = 5e-4,
                     base: Optional[Mission] = None) -> Mission:
    """
    Build a mission like ``hex10`` with `m` targets ``t0``..``t<m-1>`` on :func:`hex_lattice`.

    Sensor, grid, covariance space, planner (except rho) and robot speed come from `base`
    (default: the ``hex10`` preset); every prior covariance is base's first target's (100 I
    for hex10); true positions come from :func:`draw_true_positions` with `seed`; the robot
    starts START_OFFSET_M outside the lattice's bounding box on the -x side, at the box's
    mid-height, with yaw 0. The mission is named ``hex<m>`` and validated like a file.

    :param m: number of targets (1..20).
    :param seed: seed of the true-position draw.
    :param rho: the planner's objective weight.
    :param base: mission whose non-target settings are copied.
    :raises MissionError: if the result is invalid (e.g. m > 20 or rho outside [0, 1]).
    """
    if base is None:
        base = load_mission('hex10')
    means = hex_lattice(m)
    prior_cov = np.asarray(base.targets[0].prior_cov, dtype=float)
    covs = np.repeat(prior_cov[None], m, axis=0)
    truth = draw_true_positions(means, covs, seed)
    start = [float(means[:, 0].min()) - START_OFFSET_M,
             round(0.5 * float(means[:, 1].min() + means[:, 1].max()), DECIMALS) + 0.0]
    data = mission_to_dict(dataclasses.replace(base, targets=base.targets[:1]))
    data['name'] = f'hex{m}'
    data['planner']['rho'] = rho
    data['robot']['start'] = start
    data['robot']['start_yaw'] = 0.0
    data['targets'] = [
        {'name': f't{i}', 'prior_mean': means[i].tolist(), 'prior_cov': prior_cov.tolist(),
         'true_position': truth[i].tolist(), 'grid': None}
        for i in range(m)
    ]
    return mission_from_dict(data, f'make_hex_mission(m={m}, seed={seed}, rho={rho!r})')
