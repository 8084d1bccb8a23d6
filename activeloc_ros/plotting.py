"""
Figures with matplotlib (Agg backend, no display needed): missions and benchmark plots.

Style of the paper's figures: the robot starts at a square and ends at a triangle; 95 %
confidence ellipses of priors (dashed) and final estimates (solid); true targets as x.
"""

from activeloc_ros.solver.covspace import ellipse_points
import numpy as np


def pyplot():
    """Return matplotlib.pyplot on the Agg backend (files only, no display needed)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def draw_mission(ax, mission, result, title: str = '') -> None:
    """Draw one mission result on a matplotlib Axes."""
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
        ax.plot(path[:, 0], path[:, 1], '.', color='tab:orange', ms=3)
        ax.plot(path[0, 0], path[0, 1], 's', color='k', ms=7, mfc='none')
        ax.plot(path[-1, 0], path[-1, 1], '^', color='k', ms=7, mfc='none')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    worst = max((r.error_m for r in result.targets), default=0.0)
    ax.set_title(title or (
        f'{mission.name}: {result.planner}, rho = {mission.planner.rho:g}, '
        f'H = {result.objective_H:.3f}, distance {result.distance_m:.0f} m, '
        f'max error {worst:.3f} m'), fontsize=8)
    ax.grid(True, lw=0.3)


def plot_mission(mission, result, out_png) -> None:
    """Write a mission figure (like the paper's Fig. 3) to `out_png`."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 6), dpi=110)
    draw_mission(ax, mission, result)
    ax.plot([], [], '--', color='0.6', label='prior 95 %')
    ax.plot([], [], '-', color='tab:blue', label='final 95 % (tiny at this scale)')
    ax.plot([], [], 'x', color='k', label='true target')
    ax.plot([], [], '-', color='tab:orange', label='robot path')
    ax.legend(loc='best', fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)
