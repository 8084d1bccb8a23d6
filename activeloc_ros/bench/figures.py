"""
`activeloc bench figures OUTDIR`: the paper's figures regenerated with this package.

* fig1_single_rho.png: single-target trajectories for rho = 5e-2, 5e-3, 5e-4 with 95 %
  ellipses (paper Fig. 1);
* fig2_rho_sweep.png: terminal error and distance travelled against rho (paper Fig. 2),
  mean over seeds with 95 % confidence intervals;
* fig3_hex10.png: the hex10 mission (paper Fig. 3);
* fig4_hex10_rho.png: hex10 for the three rho values (paper Fig. 4).

Every mission runs through the direct loop with the DP planner (the same code path as the
nodes); truths and noise are seeded.
"""

import dataclasses
from pathlib import Path
import sys
from typing import List

from activeloc_ros.bench.planners import mean_ci
from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import load_mission, seal_mission
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.plotting import draw_mission, pyplot
from activeloc_ros.solver.covspace import ellipse_points
from activeloc_ros.solver.grid import ViewGrid
from activeloc_ros.solver.precompute import precompute
import numpy as np

RHOS = (5e-2, 5e-3, 5e-4)


def with_rho(mission, rho: float):
    """Return the mission with another rho (validated and re-hashed)."""
    planner = dataclasses.replace(mission.planner, rho=float(rho))
    return seal_mission(dataclasses.replace(mission, planner=planner))


def _dp_run(mission, seed: int, truths=None):
    policy = precompute(mission)
    return run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                       truths=truths)


def _zoom_inset(ax, result, half: float = 0.25) -> None:
    """Inset around the first target showing its final 95 % ellipse at centimetre scale."""
    t = result.targets[0]
    inset = ax.inset_axes([0.03, 0.03, 0.34, 0.34])
    e = ellipse_points(t.final_estimate, t.covariance)
    inset.plot(e[:, 0], e[:, 1], '-', color='tab:blue')
    inset.plot(*t.true_position, 'kx')
    inset.plot(*t.final_estimate, '.', color='tab:blue')
    inset.set_xlim(t.true_position[0] - half, t.true_position[0] + half)
    inset.set_ylim(t.true_position[1] - half, t.true_position[1] + half)
    inset.set_aspect('equal')
    inset.tick_params(labelsize=6)
    inset.set_title(f'final 95 % (±{half} m)', fontsize=6)


def fig1(out: Path, seed: int = 0) -> Path:
    """Draw the single-target DP trajectories for three rho values."""
    plt = pyplot()
    base = load_mission('paper_single')
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.6), dpi=110)
    for ax, rho in zip(axes, RHOS):
        mission = with_rho(base, rho)
        result = _dp_run(mission, seed)
        views = ViewGrid(mission.grid).positions(mission.targets[0].prior_mean)
        ax.plot(views[:, 0], views[:, 1], '.', color='0.8', ms=2, zorder=0)
        draw_mission(ax, mission, result, title=(
            f'rho = {rho:g}: {result.steps} pictures, {result.distance_m:.1f} m, '
            f'error {result.targets[0].error_m * 100:.1f} cm'))
        _zoom_inset(ax, result)
    fig.suptitle('paper_single: DP trajectories (start square, end triangle)', fontsize=9)
    fig.tight_layout()
    path = out / 'fig1_single_rho.png'
    fig.savefig(path)
    plt.close(fig)
    return path


def fig2(out: Path, seeds: int = 20, n_rho: int = 10) -> Path:
    """Plot terminal error and distance against rho (mean, 95 % CI over seeds)."""
    plt = pyplot()
    base = load_mission('paper_single')
    rhos = np.logspace(-4, -1, n_rho)
    err, dist = [], []
    for rho in rhos:
        mission = with_rho(base, rho)
        policy = precompute(mission)
        e, d = [], []
        for seed in range(seeds):
            r = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                            truths=draw_truths(mission, seed))
            e.append(r.targets[0].error_m)
            d.append(r.distance_m)
        err.append(mean_ci(e))
        dist.append(mean_ci(d))
        print(f'rho {rho:.2e}: error {err[-1][0]:.4f} m, distance {dist[-1][0]:.1f} m',
              file=sys.stderr)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6, 6), dpi=110, sharex=True)
    for ax, vals, label, scale in ((a1, err, 'terminal error (cm)', 100.0),
                                   (a2, dist, 'distance travelled (m)', 1.0)):
        mean = np.array([v[0] for v in vals]) * scale
        half = np.array([v[1] for v in vals]) * scale
        ax.errorbar(rhos, mean, yerr=half, fmt='o-', capsize=3)
        ax.set_xscale('log')
        ax.set_ylabel(label)
        ax.grid(True, lw=0.3)
    a2.set_xlabel('rho')
    a1.set_title(f'paper_single, DP planner, {seeds} seeds per rho (mean, 95 % CI)',
                 fontsize=9)
    fig.tight_layout()
    path = out / 'fig2_rho_sweep.png'
    fig.savefig(path)
    plt.close(fig)
    return path


def fig3(out: Path, seed: int = 0) -> Path:
    """Draw the hex10 mission."""
    plt = pyplot()
    mission = load_mission('hex10')
    result = _dp_run(mission, seed)
    fig, ax = plt.subplots(figsize=(9, 6.5), dpi=110)
    draw_mission(ax, mission, result)
    fig.tight_layout()
    path = out / 'fig3_hex10.png'
    fig.savefig(path)
    plt.close(fig)
    return path


def fig4(out: Path, seed: int = 0) -> Path:
    """Draw hex10 for the three rho values."""
    plt = pyplot()
    base = load_mission('hex10')
    fig, axes = plt.subplots(3, 1, figsize=(8, 15), dpi=100)
    for ax, rho in zip(axes, RHOS):
        mission = with_rho(base, rho)
        result = _dp_run(mission, seed)
        draw_mission(ax, mission, result)
    fig.tight_layout()
    path = out / 'fig4_hex10_rho.png'
    fig.savefig(path)
    plt.close(fig)
    return path


def main(out: Path, seeds: int = 20) -> List[Path]:
    """Write all four figures into `out`."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [fig1(out), fig2(out, seeds=seeds), fig3(out), fig4(out)]
    for p in paths:
        print(p)
    return paths
