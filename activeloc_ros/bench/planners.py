"""
`activeloc bench planners`: every planner on the same seeds through the direct loop.

Each noise mode runs with the estimator made for it (gaussian: the world-frame KF; pixel:
the pixel-space filter), as `activeloc sim` does. Same seeds means the same true targets
(drawn from the priors within 1.5 sigma, as the presets' were) and the same noise streams
(one generator per target, so a target's n-th measurement draws the same noise whichever
planner asked for it). The direct loop runs the same cycle as the nodes (a test checks it
gives the same result for a seed).
"""

import json
import math
from pathlib import Path
import sys
from typing import Dict, List, Sequence

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import load_mission
from activeloc_ros.offline import cached_policy
from activeloc_ros.planners.registry import make_planner, PLANNERS
import numpy as np
from scipy import stats

METRICS = (
    ('objective_H', 'H', '{:.4f}'),
    ('sum_rmse_m', 'sum final RMSE (m)', '{:.4f}'),
    ('max_error_m', 'max final error (m)', '{:.4f}'),
    ('distance_m', 'distance (m)', '{:.1f}'),
    ('measurements', 'measurements', '{:.1f}'),
    ('decision_ms', 'ms / decision', '{:.3f}'),
    ('failed', 'failed targets', '{:.2f}'),
)


def run_metrics(result) -> Dict[str, float]:
    """Reduce one MissionResult to the benchmark's per-run metrics."""
    errors = [t.error_m for t in result.targets]
    return {
        'objective_H': result.objective_H,
        'sum_rmse_m': float(sum(errors)),
        'max_error_m': float(max(errors)),
        'distance_m': result.distance_m,
        'measurements': float(sum(t.measurements for t in result.targets)),
        'decision_ms': 1e3 * float(np.mean(result.decision_seconds)),
        'decision_seconds': list(result.decision_seconds),
        'failed': float(sum(t.status == 'failed' for t in result.targets)),
    }


def mean_ci(values: Sequence[float], level: float = 0.95):
    """Return (mean, half-width) of the Student-t confidence interval of the mean."""
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return float(x.mean()), math.nan
    half = stats.t.ppf(0.5 + level / 2.0, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(half)


def run(mission_arg, seeds: int, noises: List[str], planners: List[str],
        progress: bool = True) -> dict:
    """Run every planner x noise mode over seeds 0..seeds-1; return the JSON report."""
    mission = load_mission(mission_arg)
    policy = cached_policy(mission, log=lambda m: print(m, file=sys.stderr)) \
        if 'dp' in planners else None
    truths = [draw_truths(mission, s) for s in range(seeds)]
    report = {'mission': mission.name, 'mission_sha256': mission.sha256, 'seeds': seeds,
              'rho': mission.planner.rho, 'results': []}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=seeds * len(noises) * len(planners), desc='missions',
                   file=sys.stderr, leave=False, delay=1.0)
    for noise in noises:
        for kind in planners:
            runs = []
            for seed in range(seeds):
                planner = make_planner(kind, mission, policy, seed=seed)
                # Each noise mode with the estimator made for it, as activeloc sim does.
                result = run_mission(mission, planner, seed=seed, noise=noise,
                                     truths=truths[seed],
                                     estimator='pixel' if noise == 'pixel' else 'world')
                runs.append(run_metrics(result))
                if bar is not None:
                    bar.update(1)
            summary = {}
            for key, _, _ in METRICS:
                mean, half = mean_ci([r[key] for r in runs])
                summary[key] = {'mean': mean, 'ci95': half}
            pooled = np.concatenate([r.pop('decision_seconds') for r in runs])
            summary['decision_p99_ms'] = 1e3 * float(np.percentile(pooled, 99))
            report['results'].append({
                'planner': kind, 'noise': noise, 'summary': summary, 'runs': runs,
                'estimator': 'pixel' if noise == 'pixel' else 'world'})
    if bar is not None:
        bar.close()
    return report


def markdown(report: dict) -> str:
    """Return the report as a markdown table (mean +- 95 % CI half-width)."""
    head = ('| noise | planner | ' + ' | '.join(label for _, label, _ in METRICS)
            + ' | p99 ms / decision |')
    rule = '|---|---|' + '---:|' * (len(METRICS) + 1)
    rows = [head, rule]
    for res in report['results']:
        cells = []
        for key, _, fmt in METRICS:
            s = res['summary'][key]
            ci = '' if math.isnan(s['ci95']) else ' ± ' + fmt.format(s['ci95'])
            cells.append(fmt.format(s['mean']) + ci)
        cells.append(f"{res['summary']['decision_p99_ms']:.3f}")
        rows.append(f"| {res['noise']} | {res['planner']} | " + ' | '.join(cells) + ' |')
    return '\n'.join(rows)


def verdict(report: dict, noise: str = 'gaussian') -> str:
    """Say whether DP's mean H is below every baseline's with non-overlapping 95 % CIs."""
    res = {r['planner']: r['summary']['objective_H'] for r in report['results']
           if r['noise'] == noise}
    if 'dp' not in res:
        return ''
    dp = res['dp']
    lines = []
    for kind, s in res.items():
        if kind == 'dp':
            continue
        separated = dp['mean'] + dp['ci95'] < s['mean'] - s['ci95']
        lines.append(f"{noise}: dp H {dp['mean']:.4f} ± {dp['ci95']:.4f} vs {kind} "
                     f"{s['mean']:.4f} ± {s['ci95']:.4f}: "
                     f"{'lower, CIs do not overlap' if separated else 'NOT separated'}")
    return '\n'.join(lines)


def main(mission_arg, seeds: int, noise: str, planners: List[str], out: Path) -> int:
    """Run the comparison, print the table and write JSON + markdown to `out`."""
    for p in planners:
        if p not in PLANNERS:
            raise ValueError(f'unknown planner {p!r}; choose from {PLANNERS}')
    noises = ['gaussian', 'pixel'] if noise == 'both' else [noise]
    report = run(mission_arg, seeds, noises, planners)
    table = markdown(report)
    verdicts = '\n'.join(verdict(report, n) for n in noises)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'planners.json').write_text(json.dumps(report, indent=1) + '\n')
    (out / 'planners.md').write_text(
        f"{report['mission']}, {seeds} seeds, rho = {report['rho']:g}\n\n{table}\n\n"
        f'{verdicts}\n')
    print(table)
    print(verdicts)
    print(f'wrote {out}/planners.json and {out}/planners.md', file=sys.stderr)
    return 0
