"""
`activeloc bench planners`: every planner on the same seeds through the direct loop.

Each noise mode runs with the estimator made for it (gaussian: the world-frame KF; pixel:
the pixel-space filter), as `activeloc sim` does. Same seeds means the same true targets
(``draw_truths(mission, seed, mode=truths)``: by default from the whole prior, ``full``;
``truncated`` within 1.5 sigma as the presets' were; ``offset:K`` exactly K sigma away) and
the same noise streams (one generator per target, so a target's n-th measurement draws the
same noise whichever planner asked for it). With ``layout='random:M'`` seed s runs on its
own mission, ``random_layout_mission(M, seed=s, base=mission)``, with its own policy. The
direct loop runs the same cycle as the nodes (a test checks it gives the same result for a
seed).
"""

import json
import math
from pathlib import Path
import sys
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.layouts import parse_layout, random_layout_mission
from activeloc_ros.mission.model import Mission
from activeloc_ros.mission.scenarios import parse_truths
from activeloc_ros.offline import cached_policy
from activeloc_ros.planners.registry import make_planner, PLANNERS
from activeloc_ros.solver.policy import Policy
import numpy as np
from scipy import stats

METRICS = (
    ('objective_H', 'H', '{:.4f}'),
    ('sum_rmse_m', 'sum final RMSE (m)', '{:.4f}'),
    ('max_error_m', 'max final error (m)', '{:.4f}'),
    ('distance_m', 'distance (m)', '{:.1f}'),
    ('measurements', 'measurements', '{:.1f}'),
    ('misses_per_target', 'misses / target', '{:.2f}'),
    ('decision_ms', 'ms / decision', '{:.3f}'),
    ('failed', 'failed targets', '{:.2f}'),
    ('unreachable', 'unreachable goals', '{:.2f}'),
)


def run_metrics(result) -> Dict[str, float]:
    """Reduce one MissionResult to the benchmark's per-run metrics."""
    errors = [t.error_m for t in result.targets]
    seconds = np.asarray(result.decision_seconds, dtype=float)
    search = np.zeros(seconds.size, dtype=bool)
    search[:len(result.search_decisions)] = result.search_decisions
    return {
        'objective_H': result.objective_H,
        'sum_rmse_m': float(sum(errors)),
        'max_error_m': float(max(errors)),
        'distance_m': result.distance_m,
        'measurements': float(sum(t.measurements for t in result.targets)),
        'decision_ms': 1e3 * float(np.mean(result.decision_seconds)),
        'misses_per_target': float(np.mean([t.misses for t in result.targets])),
        'search_seconds': seconds[search].tolist(),
        'localize_seconds': seconds[~search].tolist(),
        'failed': float(sum(t.status == 'failed' for t in result.targets)),
        'unreachable': float(result.unreachable),
        'failures': [{'target': t.name, 'reason': t.reason, 'misses': t.misses}
                     for t in result.targets if t.status == 'failed'],
    }


def mean_ci(values: Sequence[float], level: float = 0.95):
    """Return (mean, half-width) of the Student-t confidence interval of the mean."""
    x = np.asarray(values, dtype=float)
    if x.size < 2:
        return float(x.mean()), math.nan
    half = stats.t.ppf(0.5 + level / 2.0, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)
    return float(x.mean()), float(half)


def _log(message: str) -> None:
    print(message, file=sys.stderr)


def seed_missions(base: Mission, layout: str, seeds: int, truths: str, need_policy: bool
                  ) -> Iterator[Tuple[int, Mission, Optional[Policy], np.ndarray]]:
    """
    Yield (seed, mission, policy or None, truths) for seeds 0..seeds-1.

    ``layout='preset'``: `base` on every seed, solved once; ``'random:M'``: seed s on
    ``random_layout_mission(M, seed=s, base=base)``, each solved (or read from the policy
    cache) on its own.
    """
    m = parse_layout(layout)
    policy = cached_policy(base, log=_log) if need_policy and m is None else None
    for seed in range(seeds):
        mission = base if m is None else random_layout_mission(m, seed, base=base)
        if need_policy and m is not None:
            policy = cached_policy(mission, log=_log)
        yield seed, mission, policy, draw_truths(mission, seed, mode=truths)


def run(mission_arg, seeds: int, noises: List[str], planners: List[str],
        progress: bool = True, *, truths: str = 'full', layout: str = 'preset') -> dict:
    """
    Run every planner x noise mode over seeds 0..seeds-1; return the JSON report.

    :param truths: truth mode (``full``, ``truncated`` or ``offset:K``).
    :param layout: ``preset`` (the mission itself) or ``random:M`` (a random layout per
        seed, with the mission as its base).
    :return: the report; it names its ``truths`` and ``layout``, and with a random layout
        lists every seed's mission (name, sha256) under ``layouts``.
    """
    truths = str(parse_truths(truths))
    parse_layout(layout)
    base = load_mission(mission_arg)
    report = {'mission': base.name, 'mission_sha256': base.sha256, 'seeds': seeds,
              'rho': base.planner.rho, 'truths': truths, 'layout': layout, 'results': []}
    if layout != 'preset':
        report['layouts'] = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=seeds * len(noises) * len(planners), desc='missions',
                   file=sys.stderr, leave=False, delay=1.0)
    runs = {(noise, kind): [] for noise in noises for kind in planners}
    for seed, mission, policy, truth in seed_missions(base, layout, seeds, truths,
                                                      'dp' in planners):
        if layout != 'preset':
            report['layouts'].append({'seed': seed, 'mission': mission.name,
                                      'mission_sha256': mission.sha256})
        for noise in noises:
            for kind in planners:
                planner = make_planner(kind, mission, policy, seed=seed)
                # Each noise mode with the estimator made for it, as activeloc sim does.
                result = run_mission(mission, planner, seed=seed, noise=noise, truths=truth,
                                     estimator='pixel' if noise == 'pixel' else 'world')
                runs[noise, kind].append(run_metrics(result))
                if bar is not None:
                    bar.update(1)
    for (noise, kind), rows in runs.items():
        summary = {}
        for key, _, _ in METRICS:
            mean, half = mean_ci([r[key] for r in rows])
            summary[key] = {'mean': mean, 'ci95': half}
        for phase in ('search', 'localize'):
            pooled = np.concatenate([r.pop(f'{phase}_seconds') for r in rows])
            summary[f'{phase}_p99_ms'] = (1e3 * float(np.percentile(pooled, 99))
                                          if pooled.size else math.nan)
        report['results'].append({
            'planner': kind, 'noise': noise, 'summary': summary, 'runs': rows,
            'estimator': 'pixel' if noise == 'pixel' else 'world'})
    if bar is not None:
        bar.close()
    return report


def header(report: dict) -> str:
    """Return the line that says what a report measured: mission, layout, seeds, truths."""
    layout = '' if report['layout'] == 'preset' else f", layout {report['layout']}"
    return (f"{report['mission']}{layout}, {report['seeds']} seeds, truths "
            f"{report['truths']}, rho = {report['rho']:g}")


def markdown(report: dict) -> str:
    """Return the report as a markdown table (mean +- 95 % CI half-width)."""
    head = ('| noise | planner | ' + ' | '.join(label for _, label, _ in METRICS)
            + ' | p99 ms / search decision | p99 ms / localization decision |')
    rule = '|---|---|' + '---:|' * (len(METRICS) + 2)
    rows = [head, rule]
    for res in report['results']:
        cells = []
        for key, _, fmt in METRICS:
            s = res['summary'][key]
            ci = '' if math.isnan(s['ci95']) else ' ± ' + fmt.format(s['ci95'])
            cells.append(fmt.format(s['mean']) + ci)
        cells.append(f"{res['summary']['search_p99_ms']:.1f}")
        cells.append(f"{res['summary']['localize_p99_ms']:.3f}")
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


def main(mission_arg, seeds: int, noise: str, planners: List[str], out: Path, *,
         truths: str = 'full', layout: str = 'preset') -> int:
    """Run the comparison, print the table and write JSON + markdown to `out`."""
    for p in planners:
        if p not in PLANNERS:
            raise ValueError(f'unknown planner {p!r}; choose from {PLANNERS}')
    noises = ['gaussian', 'pixel'] if noise == 'both' else [noise]
    report = run(mission_arg, seeds, noises, planners, truths=truths, layout=layout)
    table = markdown(report)
    verdicts = '\n'.join(verdict(report, n) for n in noises)
    out.mkdir(parents=True, exist_ok=True)
    (out / 'planners.json').write_text(json.dumps(report, indent=1) + '\n')
    (out / 'planners.md').write_text(f'{header(report)}\n\n{table}\n\n{verdicts}\n')
    print(header(report))
    print(table)
    print(verdicts)
    print(f'wrote {out}/planners.json and {out}/planners.md', file=sys.stderr)
    return 0
