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

Obstacles (README, "Obstacles"). With a world (:class:`~activeloc_ros.world.world.World`),
the camera measures a target only along a free line of sight, as the simulated sensor
(:func:`~activeloc_ros.perception.camera_sim.in_sight`) decides:

    p_d(x | c, h, world) = p_d(x | c, h) 1[line of sight from c to x]

with the line of sight World.sees (the exact segment test, the target's own cell spared).
A miss then says nothing about the samples behind a wall. The segment test costs far more
than the rest of p_d, so it is made only where p_d > 0, and most pairs are settled without
it (_sight_shortcut): a piece of the segment whose bounding box (grown by _SLACK_CELLS)
holds no obstacle cell but the target's own is clear (every cell the piece touches lies in
that box), and a piece whose middle lies deep inside another obstacle cell is blocked, so
World.sees would say the same. Among hex10_warehouse's racks 95 % of a search's pairs are
settled so.
Without a world (None, free space) p_d is the one above, bit for bit.

Vectorised for the search planner, which scores C candidate views against N samples of a
belief: points (..., N, 2) or (N, 2), centres (..., 2), headings (...,) -> (..., N).
"""

import math
import weakref

from activeloc_ros.estimation.stereo import StereoModel
from activeloc_ros.world.occupancy import OccupancyMap
import numpy as np

MODES = ('gaussian', 'pixel')

# Margin (cells) of the bounding-box shortcut of line_of_sight: the grid coordinates computed
# here and inside World.sees may differ by a rounding step, so a box that only just misses
# an obstacle or the map's border goes to the exact test.
_SLACK_CELLS = 1e-6
# Per obstacle grid (read-only), its summed-area table: obstacle cells in a box in O(1).
_SUMMED_OBSTACLES = weakref.WeakKeyDictionary()
# Halvings of a segment by the shortcut of line_of_sight: pieces of 1/16 of the segment.
# Fewer pieces leave more pairs to the exact test, more cost more halvings: the slowest
# search decisions among hex10_warehouse's racks took 14.5 ms at 4 levels (3: 16, 5: 15,
# 6: 18); a miss update is about the same at 3-6.
SIGHT_LEVELS = 4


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


def _summed_obstacles(occupancy: OccupancyMap) -> np.ndarray:
    """Return the summed-area table (H + 1, W + 1) of a map's obstacle cells (cached)."""
    table = _SUMMED_OBSTACLES.get(occupancy)
    if table is None:
        height, width = occupancy.shape
        table = np.zeros((height + 1, width + 1), dtype=np.int64)
        # S[r, c] = number of obstacle cells in rows < r and columns < c
        table[1:, 1:] = np.cumsum(np.cumsum(occupancy.obstacles, axis=0), axis=1)
        _SUMMED_OBSTACLES[occupancy] = table
    return table


def _clear_boxes(occupancy: OccupancyMap, x0, y0, x1, y1, spared, spare) -> np.ndarray:
    """
    Return (K,) True where no obstacle cell but the spared one meets the boxes (grid).

    A cell meets a box [x0, x1] x [y0, y1] when its closed square does: columns
    ceil(x0) - 1 .. floor(x1), rows likewise. The boxes must lie inside the map (the caller
    checks). spared: (columns (K,), rows (K,)) int, per box the cell that does not count
    (the point's own, as in World.sees: a target on a shelf) where spare (K,) bool.
    """
    c0 = np.ceil(x0).astype(np.intp) - 1
    c1 = np.floor(x1).astype(np.intp) + 1
    r0 = np.ceil(y0).astype(np.intp) - 1
    r1 = np.floor(y1).astype(np.intp) + 1
    s = _summed_obstacles(occupancy)
    count = s[r1, c1] - s[r0, c1] - s[r1, c0] + s[r0, c0]
    col, row = spared
    inside = (col >= c0) & (col < c1) & (row >= r0) & (row < r1)
    count -= spare & inside & occupancy.obstacles[row, col]
    return count == 0


def _sight_shortcut(occupancy: OccupancyMap, centres, points) -> np.ndarray:
    """
    Return (K,) 1 where segment centre-point (K, 2) is surely seen, 0 surely not, -1 unsure.

    Pieces of the segment (halved SIGHT_LEVELS times) are cleared when their bounding box,
    grown by _SLACK_CELLS, holds no obstacle cell but the point's own (every cell a piece
    touches is in it; World.sees spares the own cell: a target on a shelf), the own cell
    not spared when the camera stands in it; a pair whose pieces are all cleared, inside
    the map, is seen: World.sees would touch no other obstacle and the camera is not in one.
    A pair is surely hidden when the middle of a piece lies deeper than _SLACK_CELLS inside
    an obstacle cell other than the point's own (that deep, the float middle and the true
    segment share the cell, so World.sees counts it). The rest is unsure.
    """
    ga, gb = occupancy.world_to_grid(centres), occupancy.world_to_grid(points)
    height, width = occupancy.shape
    low, high = np.minimum(ga, gb), np.maximum(ga, gb)
    state = np.full(len(ga), -1, dtype=np.int8)
    # The outside blocks in World.sees: pairs near the border are left to it.
    inside = (low[:, 0] > _SLACK_CELLS) & (low[:, 1] > _SLACK_CELLS) & \
        (high[:, 0] < width - _SLACK_CELLS) & (high[:, 1] < height - _SLACK_CELLS)
    pair = np.flatnonzero(inside)
    ax, ay = ga[:, 0], ga[:, 1]
    dx, dy = gb[:, 0] - ax, gb[:, 1] - ay
    own_c, own_r = np.floor(gb[:, 0]), np.floor(gb[:, 1])  # the point's own cell
    own = (own_c.astype(np.intp), own_r.astype(np.intp))
    # A camera in the point's cell is not spared: a camera in an obstacle sees nothing.
    spare = (np.floor(ax) != own_c) | (np.floor(ay) != own_r)
    obstacles = occupancy.obstacles
    t0, t1 = np.zeros(pair.size), np.ones(pair.size)
    settled = ~inside  # blocked, or left to World.sees
    blocked = np.zeros(len(ga), dtype=bool)
    for level in range(SIGHT_LEVELS + 1):
        pax, pay, pdx, pdy = ax[pair], ay[pair], dx[pair], dy[pair]
        x0, x1 = pax + t0 * pdx, pax + t1 * pdx  # q = a + t (b - a)
        y0, y1 = pay + t0 * pdy, pay + t1 * pdy
        clear = _clear_boxes(occupancy, np.minimum(x0, x1) - _SLACK_CELLS,
                             np.minimum(y0, y1) - _SLACK_CELLS,
                             np.maximum(x0, x1) + _SLACK_CELLS,
                             np.maximum(y0, y1) + _SLACK_CELLS,
                             (own[0][pair], own[1][pair]), spare[pair])
        keep = ~clear
        pair, t0, t1 = pair[keep], t0[keep], t1[keep]
        tm = 0.5 * (t0 + t1)
        mx, my = ax[pair] + tm * dx[pair], ay[pair] + tm * dy[pair]
        cx, cy = np.floor(mx), np.floor(my)
        depth = np.minimum(np.minimum(mx - cx, cx + 1.0 - mx), np.minimum(my - cy, cy + 1.0 - my))
        far = (cx != own_c[pair]) | (cy != own_r[pair])  # not the spared cell
        hit = obstacles[cy.astype(np.intp), cx.astype(np.intp)] & (depth > _SLACK_CELLS) & far
        blocked[pair[hit]] = True
        keep = ~blocked[pair]
        pair, t0, t1, tm = pair[keep], t0[keep], t1[keep], tm[keep]
        if level == SIGHT_LEVELS or pair.size == 0:
            break
        # Halve the pieces that are neither cleared nor proved blocking.
        pair = np.repeat(pair, 2)
        t0, t1 = np.stack([t0, tm], 1).ravel(), np.stack([tm, t1], 1).ravel()
    settled[pair] = True  # pieces left: unsure
    state[~settled & ~blocked] = 1
    state[blocked] = 0
    return state


def line_of_sight(world, centres, points) -> np.ndarray:
    """
    Return World.sees for pairs of camera centres and points: 1[line of sight].

    Equal to ``world.sees(centres, points)``: the pairs that _sight_shortcut settles skip
    the segment test (module docstring). A world that is not backed by an OccupancyMap
    (``world.map``) is asked for every pair.

    :param world: a World (or any object with ``sees(camera, points)``).
    :param centres: (..., 2) camera centres, broadcast against the points.
    :param points: (..., 2) world points.
    :return: bool array of the broadcast shape without the last axis.
    """
    a, b = np.broadcast_arrays(np.asarray(centres, dtype=float),
                               np.asarray(points, dtype=float))
    shape = a.shape[:-1]
    a, b = a.reshape(-1, 2), b.reshape(-1, 2)
    occupancy = getattr(world, 'map', None)
    if not isinstance(occupancy, OccupancyMap) or not np.all(np.isfinite(a)) or \
            not np.all(np.isfinite(b)):
        # World.sees names what is wrong with non-finite input.
        return np.asarray(world.sees(a, b), dtype=bool).reshape(shape)
    state = _sight_shortcut(occupancy, a, b)
    seen = state == 1
    rest = np.flatnonzero(state < 0)
    if rest.size:
        seen[rest] = world.sees(a[rest], b[rest])
    return seen.reshape(shape)


def _occlude(prob, world, centres, points, where) -> None:
    """Set prob to 0 in place where `where` and the pair centre-point has no line of sight."""
    pairs = np.nonzero(where)
    if pairs[0].size == 0:
        return
    hidden = ~line_of_sight(world, centres[pairs], points[pairs])
    prob[tuple(axis[hidden] for axis in pairs)] = 0.0


def detection_probability(stereo: StereoModel, points, centre, heading, mode: str,
                          dropout: float = 0.0, world=None) -> np.ndarray:
    """
    Return p_d(x | c, h), the probability that targets at `points` are measured.

    :param stereo: the rig's stereo model.
    :param points: world points (..., N, 2) (or (N, 2)).
    :param centre: rig centres (..., 2), broadcast against the points' leading axes.
    :param heading: rig headings (...,) in rad.
    :param mode: 'gaussian' or 'pixel' (see the module docstring).
    :param dropout: probability in [0, 1] that a measurable target yields nothing.
    :param world: the World whose obstacles hide targets (p_d times 1[line of sight]), or
        None for free space.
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
    if world is not None:
        # p_d 1[line of sight], the segment test only where p_d > 0
        shape = prob.shape + (2,)
        _occlude(prob, world, np.broadcast_to(c, shape), np.broadcast_to(p, shape),
                 prob > 0.0)
    if dropout:
        prob *= 1.0 - dropout
    return prob


def fan_detection_probability(stereo: StereoModel, points, positions, headings, mode: str,
                              dropout: float = 0.0, world=None) -> np.ndarray:
    """
    Return p_d for a fan of headings at each of several positions: (P, H, N).

    The model of :func:`detection_probability`, arranged for the search without
    trigonometry on the P x H x N pairs: with d = x - c and r = |d|, the depth along heading
    h is Z = d . (cos h, sin h), and the point is inside the field of view when
    Z >= r cos(FOV/2) (FOV < 180 deg), in front when Z > 0, and within the disparity limit
    when f b >= d_min Z. Equal to :func:`detection_probability` up to rounding exactly on a
    boundary, and several times faster. With a world the line of sight, which does not
    depend on the heading, is tested once per position and point that some heading of the
    fan may detect.

    :param points: (N, 2) world points; positions: (P, 2); headings: (P, H) in rad.
    :param world: the World whose obstacles hide targets, or None for free space.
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
    if world is not None:
        # p_d 1[line of sight]; one segment test per (position, point) any heading detects
        shape = (c.shape[0], p.shape[0], 2)
        seen = np.ones(shape[:2])
        _occlude(seen, world, np.broadcast_to(c[:, None, :], shape),
                 np.broadcast_to(p[None, :, :], shape), np.any(visible, axis=1))
        prob *= seen[:, None, :]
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
