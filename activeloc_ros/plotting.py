"""
Figures with matplotlib (Agg backend, no display needed): missions and benchmark plots.

Style of the paper's figures: the robot starts at a square and ends at a triangle; 95 %
confidence ellipses of priors (dashed) and final estimates (solid); true targets as x. A
mission with a map is drawn on it: obstacles dark grey, the margin the robot keeps from them
(the inflation by its radius) light grey, free cells white.
"""

import textwrap
from typing import Optional, Tuple

from activeloc_ros.solver.covspace import ellipse_points
import numpy as np

OBSTACLE_GREY = 0.25
"""Grey level (0 black, 1 white) of obstacle cells."""
MARGIN_GREY = 0.75
"""Grey level of the inflated margin: cells the robot may not stand in that are not obstacles."""


def pyplot():
    """Return matplotlib.pyplot on the Agg backend (files only, no display needed)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def map_image(occupancy) -> np.ndarray:
    """
    Return the RGBA image (H, W, 4) of an OccupancyMap, row 0 at its origin.

    Obstacles OBSTACLE_GREY, the inflated margin MARGIN_GREY, both opaque; free cells
    transparent, so the axes' background (white) shows.
    """
    image = np.zeros(occupancy.shape + (4,))
    margin = occupancy.inflated & ~occupancy.obstacles
    image[margin] = (MARGIN_GREY, MARGIN_GREY, MARGIN_GREY, 1.0)
    image[occupancy.obstacles] = (OBSTACLE_GREY, OBSTACLE_GREY, OBSTACLE_GREY, 1.0)
    return image


def draw_map(ax, occupancy) -> None:
    """Draw an OccupancyMap under everything else on the Axes, in world coordinates."""
    from matplotlib.transforms import Affine2D
    height, width = occupancy.shape
    x, y, yaw = occupancy.origin
    res = occupancy.resolution
    image = ax.imshow(map_image(occupancy), origin='lower', interpolation='nearest',
                      extent=(x, x + width * res, y, y + height * res), zorder=0)
    if yaw != 0.0:
        image.set_transform(Affine2D().rotate_around(x, y, yaw) + ax.transData)
        corners = occupancy.grid_to_world(np.array(
            [[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]]))
        ax.update_datalim(corners)


def mission_map(mission) -> Tuple[Optional[object], str]:
    """
    Return (the mission's OccupancyMap or None, why it is missing or '').

    A mission without a map gives (None, ''); a map that cannot be read (files moved or
    changed since the mission was loaded, a mission read from a policy file) gives None and
    the reason, so that the figure is drawn without it and says so.
    """
    if getattr(mission, 'map', None) is None:
        return None, ''
    from activeloc_ros.world.world import World
    try:
        return World.from_mission(mission).map, ''
    except (ValueError, OSError) as exc:
        return None, str(exc)


def draw_mission(ax, mission, result, title: str = ''):
    """
    Draw one mission result on a matplotlib Axes: its map (if any), path, targets, ellipses.

    :return: the OccupancyMap drawn, or None (a free-space mission, or a map that cannot be
        read: the title then says so and why).
    """
    occupancy, missing = mission_map(mission)
    if occupancy is not None:
        draw_map(ax, occupancy)
    path = np.asarray(result.path, dtype=float)
    for t, r in zip(mission.targets, result.targets):
        prior = ellipse_points(t.prior_mean, t.prior_cov)
        ax.plot(prior[:, 0], prior[:, 1], '--', color='0.6', lw=0.8)
        final = ellipse_points(r.final_estimate, r.covariance)
        colour = {'localized': 'tab:blue', 'failed': 'tab:red'}.get(r.status, 'tab:gray')
        ax.plot(final[:, 0], final[:, 1], '-', color=colour, lw=1.2)
        ax.plot(*r.true_position, 'x', color='k', ms=5)
        ax.plot(*r.final_estimate, '.', color=colour, ms=4)
        ax.annotate(r.name, r.true_position, textcoords='offset points', xytext=(4, 4),
                    fontsize=7)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], '-', color='tab:orange', lw=1.0, alpha=0.9)
        # Dots where pictures were taken (a driven path's waypoints are only corners);
        # a result without that record (summary.json of the nodes) dots every vertex.
        shots = np.asarray([p[:2] for p in getattr(result, 'pictures', None) or []],
                           dtype=float).reshape(-1, 2)
        dots = shots if len(shots) else path
        ax.plot(dots[:, 0], dots[:, 1], '.', color='tab:orange', ms=3)
        ax.plot(path[0, 0], path[0, 1], 's', color='k', ms=7, mfc='none')
        ax.plot(path[-1, 0], path[-1, 1], '^', color='k', ms=7, mfc='none')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    worst = max((r.error_m for r in result.targets), default=0.0)
    title = title or (
        f'{mission.name}: {result.planner}, rho = {mission.planner.rho:g}, '
        f'H = {result.objective_H:.3f}, distance {result.distance_m:.0f} m, '
        f'max error {worst:.3f} m')
    if missing:
        note = textwrap.fill(f'map not drawn: {missing}', width=110, max_lines=3,
                             placeholder=' ...')
        title += '\n' + note
    ax.set_title(title, fontsize=8)
    ax.grid(True, lw=0.3)
    return occupancy


def save_figure(fig, out_png) -> None:
    """Lay out, write and close a matplotlib Figure."""
    fig.tight_layout()
    fig.savefig(out_png)
    pyplot().close(fig)


def plot_mission(mission, result, out_png) -> None:
    """Write a mission figure (like the paper's Fig. 3) to `out_png`."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    occupancy = draw_mission(ax, mission, result)
    ax.plot([], [], '--', color='0.6', label='prior 95 %')
    ax.plot([], [], '-', color='tab:blue', label='final 95 % (tiny at this scale)')
    ax.plot([], [], 'x', color='k', label='true target')
    ax.plot([], [], '-', color='tab:orange', label='robot path')
    if occupancy is not None:
        ax.fill([], [], color=str(OBSTACLE_GREY), label='obstacle')
        if np.any(occupancy.inflated & ~occupancy.obstacles):
            ax.fill([], [], color=str(MARGIN_GREY), label='robot radius margin')
    ax.legend(loc='best', fontsize=7)
    save_figure(fig, out_png)
