"""
Draw one large mission beyond exact reach: docs/figures/random50_mission.png.

Run from the repository root: ``python tools/plot_large_mission.py [--targets 50]
[--seed 0] [--out docs/figures/random50_mission.png]``. The mission is
``random_layout_mission(M, seed)`` (truths from its whole priors), planned by
``precompute(mission)`` (auto: the approximate receding window beyond the memory budget, or
exact where it fits) and run in the direct loop with pixel noise and the pixel filter; the
figure is the mission's map of priors, final ellipses, truths and the robot's path, and the
command prints the mission's outcome.
"""

import argparse
import time

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.layouts import random_layout_mission
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.plotting import draw_mission, pyplot, save_figure
from activeloc_ros.solver.precompute import precompute


def main(argv=None) -> int:
    """Plan, run and draw the mission; print its outcome."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--targets', type=int, default=50)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', default='docs/figures/random50_mission.png')
    args = parser.parse_args(argv)
    mission = random_layout_mission(args.targets, args.seed)
    tic = time.perf_counter()
    policy = precompute(mission)
    planned = time.perf_counter() - tic
    result = run_mission(mission, make_planner('dp', mission, policy), seed=args.seed,
                         noise='pixel', estimator='pixel',
                         truths=draw_truths(mission, args.seed, mode='full'))
    localized = sum(t.status == 'localized' for t in result.targets)
    worst = max(t.error_m for t in result.targets)
    mode = str(policy.arrays.get('global_mode', 'exact'))
    print(f'{mission.name}: planned in {planned:.2f} s ({mode}), '
          f'{localized}/{len(result.targets)} localized, H {result.objective_H:.3f}, '
          f'{result.steps} pictures, {result.distance_m:.0f} m, worst error {worst:.3f} m')
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 8), dpi=100)
    draw_mission(ax, mission, result)
    save_figure(fig, args.out)
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
