"""
Generated missions: hexagonal target lattices and seeded true positions.

``make_hex_mission(10, seed=0)`` reproduces the ``hex10`` preset exactly (same sha256), so
benchmarks over M use the same geometry and draws as the preset at M = 10.

True positions are drawn in one of three modes (:func:`parse_truths` reads the benchmarks'
``--truths`` text): ``full`` from the whole prior, ``truncated`` within 1.5 sigma (how the
presets' were made) and ``offset:K`` exactly K sigma from the mean.
"""

import dataclasses
import math
from typing import NamedTuple, Optional, Union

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


#: The truth modes, as :func:`parse_truths` names them.
TRUTH_MODES = ('full', 'truncated', 'offset')

#: Mahalanobis radius of the ``truncated`` mode (the presets' draws).
TRUNCATED_SIGMA = 1.5


class TruthMode(NamedTuple):
    """A parsed truth mode: `kind` in TRUTH_MODES; `k` the offset in sigma (offset only)."""

    kind: str
    k: Optional[float] = None

    def __str__(self) -> str:
        """Return the mode as :func:`parse_truths` reads it ('full', 'offset:2', ...)."""
        if self.kind != 'offset':
            return self.kind
        short = f'{self.k:g}'
        return f'offset:{short if float(short) == self.k else repr(self.k)}'


def parse_truths(text: Union[str, TruthMode]) -> TruthMode:
    """
    Parse a truth mode: ``'full'``, ``'truncated'`` or ``'offset:K'`` (K finite, >= 0).

    A :class:`TruthMode` is checked and returned as it is.

    :raises ValueError: naming the text, for anything else.
    """
    if isinstance(text, TruthMode):
        kind, k = text.kind, text.k
        if kind in ('full', 'truncated') and k is None:
            return text
        if kind == 'offset' and _valid_offset(k):
            return TruthMode('offset', float(k))
        raise ValueError(f'not a truth mode: {text!r}')
    if text in ('full', 'truncated'):
        return TruthMode(text)
    if isinstance(text, str) and text.startswith('offset:'):
        try:
            k = float(text[len('offset:'):])
        except ValueError:
            k = None
        if _valid_offset(k):
            return TruthMode('offset', k)
        raise ValueError(f'truth mode {text!r}: K must be a finite number >= 0 '
                         f'(e.g. offset:2)')
    raise ValueError(f'unknown truth mode {text!r}; choose full, truncated or offset:K')


def _valid_offset(k) -> bool:
    return isinstance(k, (int, float)) and not isinstance(k, bool) and math.isfinite(k) \
        and k >= 0


def draw_true_positions(means, covs, seed: int, max_sigma: float = TRUNCATED_SIGMA, *,
                        mode: Union[str, TruthMode] = 'truncated') -> np.ndarray:
    """
    Draw one true position per prior N(mean_i, cov_i), in the truth `mode`.

    All modes use ``rng = np.random.default_rng(seed)``, target by target in order, with
    L_i the Cholesky factor of cov_i, and round to DECIMALS decimals:

    - ``truncated``: z ~ N(0, I_2) from rng, redrawn while |z| > max_sigma;
      x_i = mean_i + L_i z. The presets' literal true positions were made this way.
    - ``full``: the same with no redraw (z from the whole prior; max_sigma must be left at
      its default), i.e. the draws of ``truncated`` with ``max_sigma = inf``.
    - ``offset:K``: a ~ U[0, 2 pi) from rng; x_i = mean_i + K L_i [cos a, sin a], exactly
      K (Mahalanobis) from the mean, up to the rounding.

    :param means: (M, 2) prior means.
    :param covs: (M, 2, 2) prior covariances (symmetric positive definite).
    :param max_sigma: the radius of ``truncated`` (> 0).
    :param mode: a truth mode, as text or parsed by :func:`parse_truths`.
    :return: (M, 2) true positions.
    :raises ValueError: on a bad mode, or max_sigma set with another mode than truncated.
    """
    parsed = parse_truths(mode)
    if parsed.kind != 'truncated' and max_sigma != TRUNCATED_SIGMA:
        raise ValueError(f'max_sigma={max_sigma!r} applies only to mode truncated, '
                         f'not {str(parsed)!r}')
    if not max_sigma > 0:
        raise ValueError(f'max_sigma must be > 0, got {max_sigma!r}')
    means = np.asarray(means, dtype=float).reshape(-1, 2)
    covs = np.asarray(covs, dtype=float).reshape(-1, 2, 2)
    if len(covs) != len(means):
        raise ValueError(f'got {len(means)} means but {len(covs)} covariances')
    limit = math.inf if parsed.kind == 'full' else max_sigma
    rng = np.random.default_rng(seed)
    out = np.empty_like(means)
    for i, (mean, cov) in enumerate(zip(means, covs)):
        if parsed.kind == 'offset':
            a = rng.uniform(0.0, 2.0 * math.pi)
            z = parsed.k * np.array([math.cos(a), math.sin(a)])
        else:
            z = rng.standard_normal(2)
            while np.hypot(z[0], z[1]) > limit:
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

    :param m: number of targets (1..MAX_TARGETS, 200).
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
