"""
Random target layouts: seeded missions with scattered targets and anisotropic priors.

``random_layout_mission(m, seed)`` places m targets in a square by random sequential
addition with a minimum spacing, gives each an anisotropic prior at a random orientation and
copies every other setting from a base mission (default: the ``hex10`` preset). The
benchmarks use it (``--layout random:M``) so that the planners are measured on more than the
preset's regular lattice.

Spacing: the grids of the base mission have radius R (36 m in the presets), so two targets
closer than 2 R share views. The minimum spacing is MIN_SPACING_R * R, 45 m at R = 36 m:
there the 1.5-sigma ellipses of two of the widest priors (sigma 15 m) just touch, and it is
well below 2 R, so neighbouring grids may overlap by up to 0.75 R. The square's side is
SIDE_R * R * sqrt(m) (81 sqrt(m) m at R = 36 m): the spacing discs then cover about a
quarter of it, far below the jamming limit of random sequential addition (~55 %), so
placement does not stall, and most targets have a neighbour within 2 R.
"""

import dataclasses
import math
from typing import Optional, Sequence

from activeloc_ros.mission.config import load_mission, mission_from_dict, mission_to_dict
from activeloc_ros.mission.model import MAX_TARGETS, Mission
from activeloc_ros.mission.scenarios import DECIMALS, draw_true_positions, START_OFFSET_M
import numpy as np

#: Default minimum distance between two prior means, in grid radii.
MIN_SPACING_R = 1.25

#: Default side of the square holding the means, in grid radii per sqrt(m).
SIDE_R = 2.25

#: Default range (m) of each principal standard deviation of a prior.
SIGMA_RANGE_M = (3.0, 15.0)

#: Candidate positions tried per target before giving up.
TRIES_PER_TARGET = 2000

#: ``close:M`` layouts (:func:`close_layout_mission`): every prior's sigma (m), the least
#: spacing of the means (m) and the square's side per sqrt(M) (m). The spacing is half of
#: 2 sigma, and random sequential addition at this side covers about half the square with
#: the spacing discs, so every target has a neighbour within 2 sigma (measured: 20 layouts
#: of 6, nearest neighbours 10.0-18.6 m, median 11.4 m).
CLOSE_SIGMA_M = 10.0
CLOSE_SPACING_M = 10.0
CLOSE_SIDE_M = 12.5

#: Second entry of the geometry stream's seed, ``default_rng([seed, LAYOUT_STREAM])``; the
#: truths use ``default_rng(seed)`` (mode full), so the two are independent.
LAYOUT_STREAM = 0x1A70


def parse_layout(text: str, kinds=('random',)) -> Optional[int]:
    """
    Parse a benchmark layout: ``'preset'`` gives None, ``'<kind>:M'`` gives M (1..MAX_TARGETS).

    :param kinds: the layout kinds accepted ('random', 'close').
    :raises ValueError: naming the text, for anything else.
    """
    if text == 'preset':
        return None
    for kind in kinds:
        if isinstance(text, str) and text.startswith(f'{kind}:'):
            digits = text[len(kind) + 1:]
            if digits.isdigit() and 1 <= int(digits) <= MAX_TARGETS:
                return int(digits)
            raise ValueError(f'layout {text!r}: M must be an integer in 1..{MAX_TARGETS} '
                             f'(e.g. {kind}:6)')
    raise ValueError(f'unknown layout {text!r}; choose preset or ' +
                     ' or '.join(f'{kind}:M' for kind in kinds))


def scatter_points(m: int, side_m: float, min_spacing_m: float,
                   rng: np.random.Generator) -> np.ndarray:
    """
    Return m points in [0, side_m]^2, pairwise at least `min_spacing_m` apart.

    Random sequential addition: uniform candidates (rounded to DECIMALS decimals), each
    kept if it is far enough from every kept one.

    :raises ValueError: if m points do not fit within m * TRIES_PER_TARGET candidates.
    """
    points = np.empty((0, 2))
    for _ in range(m * TRIES_PER_TARGET):
        candidate = np.round(rng.uniform(0.0, side_m, size=2), DECIMALS) + 0.0
        gaps = np.hypot(*(points - candidate).T)
        if np.all(gaps >= min_spacing_m):
            points = np.vstack([points, candidate])
            if len(points) == m:
                return points
    raise ValueError(f'could not place m={m} points {min_spacing_m!r} m apart in a square '
                     f'of side {side_m!r} m')


def rotated_cov(sigma_1: float, sigma_2: float, angle: float) -> np.ndarray:
    """Return R(angle) diag(sigma_1^2, sigma_2^2) R(angle)^T, exactly symmetric."""
    c, s = math.cos(angle), math.sin(angle)
    a, b = sigma_1 ** 2, sigma_2 ** 2
    off = (a - b) * c * s
    return np.array([[a * c * c + b * s * s, off], [off, a * s * s + b * c * c]])


def random_layout_mission(m: int, seed: int, *, base: Optional[Mission] = None,
                          min_spacing_m: Optional[float] = None,
                          side_m: Optional[float] = None,
                          sigma_range_m: Sequence[float] = SIGMA_RANGE_M) -> Mission:
    """
    Build a mission ``random<m>_seed<seed>`` with m targets ``t0``.. scattered at random.

    From ``default_rng([seed, LAYOUT_STREAM])``: the means by :func:`scatter_points` in
    [0, side_m]^2, then per target two principal sigmas, each uniform in `sigma_range_m`,
    and an orientation uniform in [0, pi). True positions: ``draw_true_positions(means,
    covs, seed, mode='full')``, so ``draw_truths(mission, seed, mode='full')`` gives the
    mission's own. Sensor, grid, covariance space, planner and robot speed come from `base`
    (default: the ``hex10`` preset; per-target grids are not copied); the robot starts
    START_OFFSET_M outside the means' bounding box on the -x side, at its mid-height, with
    yaw 0, as in ``make_hex_mission``. Deterministic per (m, seed, arguments).

    :param m: number of targets (1..MAX_TARGETS).
    :param seed: seed (int >= 0) of the layout and of the truths.
    :param min_spacing_m: minimum distance between means (default MIN_SPACING_R * R, R the
        base grid radius).
    :param side_m: side of the square (default SIDE_R * R * sqrt(m)).
    :param sigma_range_m: (low, high), 0 < low <= high, of each principal sigma (m).
    :raises ValueError: on a bad argument (naming it) or a layout that does not fit.
    :raises MissionError: if the result is invalid.
    """
    if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= MAX_TARGETS:
        raise ValueError(f'm must be an int in 1..{MAX_TARGETS}, got {m!r}')
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f'seed must be an int >= 0, got {seed!r}')
    if base is None:
        base = load_mission('hex10')
    radius = float(base.grid.radius_m)
    spacing = MIN_SPACING_R * radius if min_spacing_m is None else min_spacing_m
    side = SIDE_R * radius * math.sqrt(m) if side_m is None else side_m
    for name, value in (('min_spacing_m', spacing), ('side_m', side)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f'{name} must be finite and > 0, got {value!r}')
    low, high = (float(v) for v in sigma_range_m)
    if not (math.isfinite(high) and 0 < low <= high):
        raise ValueError(f'sigma_range_m must be (low, high) with 0 < low <= high, '
                         f'got {tuple(sigma_range_m)!r}')
    rng = np.random.default_rng([seed, LAYOUT_STREAM])
    means = scatter_points(m, side, spacing, rng)
    covs = np.array([rotated_cov(rng.uniform(low, high), rng.uniform(low, high),
                                 rng.uniform(0.0, math.pi)) for _ in range(m)])
    truth = draw_true_positions(means, covs, seed, mode='full')
    start = [round(float(means[:, 0].min()) - START_OFFSET_M, DECIMALS) + 0.0,
             round(0.5 * float(means[:, 1].min() + means[:, 1].max()), DECIMALS) + 0.0]
    data = mission_to_dict(dataclasses.replace(base, targets=base.targets[:1]))
    data['name'] = f'random{m}_seed{seed}'
    data['robot']['start'] = start
    data['robot']['start_yaw'] = 0.0
    data['targets'] = [
        {'name': f't{i}', 'prior_mean': means[i].tolist(), 'prior_cov': covs[i].tolist(),
         'true_position': truth[i].tolist(), 'grid': None}
        for i in range(m)
    ]
    return mission_from_dict(data, f'random_layout_mission(m={m}, seed={seed})')


def close_layout_mission(m: int, seed: int, *, base: Optional[Mission] = None) -> Mission:
    """
    Build a ``random`` mission whose targets are closer together than their priors' 2 sigma.

    :func:`random_layout_mission` with isotropic priors of sigma CLOSE_SIGMA_M, means at
    least CLOSE_SPACING_M apart in a square of side CLOSE_SIDE_M sqrt(m): the association
    test of a stereo front end, where one picture often holds several targets whose priors
    overlap. Truths from the whole prior (mode full), as in every random layout.
    """
    side = CLOSE_SIDE_M * math.sqrt(m) if isinstance(m, int) and m > 0 else None
    return random_layout_mission(m, seed, base=base, min_spacing_m=CLOSE_SPACING_M,
                                 side_m=side, sigma_range_m=(CLOSE_SIGMA_M, CLOSE_SIGMA_M))
