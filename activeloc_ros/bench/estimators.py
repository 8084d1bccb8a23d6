"""
`activeloc bench estimators`: world-frame KF against the pixel-space estimators, closed loop.

Every estimator runs the whole mission loop (the DP policy reads the filter's own covariance,
so each estimator gets the views its own estimates lead to) on the same seeds: the same true
targets (``draw_truths(mission, seed, mode=truths)``; by default ``full``, from the whole
prior), the same DP policy (``cached_policy``) and the same noise streams. Reported per
estimator, over the final estimates of every target of every seed: the NEES e^T P^-1 e
(e = estimate - truth; chi-square(2) for a consistent filter: median 1.386, mean 2), the
mean with its chi-square 95 % band (n targets: n * mean NEES ~ chi2(2n)), the fractions
beyond the 95 % and 99.9 % ellipses (with a Clopper-Pearson 95 % interval for the 99.9 %
one), lost targets (error > 1 m), the final error, measurements and misses per target.

Pose noise (``--pose-noise SX,SY,SYAW``: white, per picture; ``--pose-bias-stddev``: a
constant bias per mission; ``--pose-told``: the standard deviations the filters are told,
default the white noise's; ``--pose-told-bias``: tell the bias's variance too, as extra
white noise) runs every mission with :class:`~activeloc_ros.direct_loop.PoseNoise`: the
picture from the true pose, the filters given the believed one.
"""

import json
import math
from pathlib import Path
import sys
import time
from typing import List, Optional, Sequence

from activeloc_ros.direct_loop import draw_truths, PoseNoise, run_mission
from activeloc_ros.estimation.pixel_filter import ESTIMATORS
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.scenarios import parse_truths
from activeloc_ros.offline import cached_policy
from activeloc_ros.planners.registry import make_planner
from activeloc_ros.plotting import pyplot
import numpy as np
from scipy import stats

DEFAULT_ESTIMATORS = ('world', 'pixel_iekf', 'pixel')
LOST_ERROR_M = 1.0
CHI2_MEDIAN_2DOF = float(stats.chi2.ppf(0.5, 2))  # 2 ln 2 = 1.386
CHI2_95 = float(stats.chi2.ppf(0.95, 2))
CHI2_999 = float(stats.chi2.ppf(0.999, 2))

COLUMNS = (
    ('targets', 'targets', '{:d}'),
    ('nees_median', 'NEES median', '{:.3f}'),
    ('nees_mean', 'NEES mean', '{:.3f}'),
    ('nees_mean_band', 'chi2 95 % band of the mean', '[{:.2f}, {:.2f}]'),
    ('beyond_95', '> 95 % ellipse', '{:.1%}'),
    ('beyond_999', '> 99.9 % ellipse', '{:.1%}'),
    ('beyond_999_ci', '95 % CI of > 99.9 %', '[{:.1%}, {:.1%}]'),
    ('nees_mean_ci', '95 % CI of the NEES mean', '[{:.2f}, {:.2f}]'),
    ('nees_median_measured', 'NEES median, measured targets', '{:.3f}'),
    ('beyond_999_measured', '> 99.9 %, measured targets', '{:.1%}'),
    ('lost', 'lost (> 1 m)', '{:d}'),
    ('failed', 'failed', '{:d}'),
    ('error_mean_m', 'error mean (m)', '{:.3f}'),
    ('error_max_m', 'error max (m)', '{:.2f}'),
    ('measurements', 'measurements / target', '{:.2f}'),
    ('misses', 'misses / target', '{:.2f}'),
)


def binomial_interval(k: int, n: int, level: float = 0.95) -> List[float]:
    """Return the Clopper-Pearson interval [low, high] of a proportion k / n."""
    alpha = 1.0 - level
    low = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2.0, k, n - k + 1))
    high = 1.0 if k == n else float(stats.beta.ppf(1.0 - alpha / 2.0, k + 1, n - k))
    return [low, high]


def summarize(rows: Sequence[dict]) -> dict:
    """
    Reduce per-target rows (keys nees, error_m, measurements, misses, status) to the summary.

    'measured' statistics leave out targets without a fused measurement, whose NEES is that
    of the prior (chi2(2) with full truths, below 2.25 with truncated ones, K^2 with
    offset:K). The band of the mean
    NEES: n * mean ~ chi2(2n) for n independent chi2(2) values, so its central 95 %
    interval is [chi2.ppf(0.025, 2n), chi2.ppf(0.975, 2n)] / n. The CI of the mean is
    the normal one, mean +- 1.96 sd / sqrt(n) (targets taken as independent; a pose bias
    shared by a mission's targets makes it too narrow).
    """
    nees = np.array([r['nees'] for r in rows], dtype=float)
    err = np.array([r['error_m'] for r in rows], dtype=float)
    n = int(nees.size)
    measured = np.array([r['nees'] for r in rows if r['measurements'] > 0], dtype=float)
    band = [float(stats.chi2.ppf(0.025, 2 * n) / n), float(stats.chi2.ppf(0.975, 2 * n) / n)]
    half = 1.96 * float(np.std(nees, ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    beyond = int(np.sum(nees > CHI2_999))
    return {
        'targets': n,
        'nees_median': float(np.median(nees)),
        'nees_mean': float(np.mean(nees)),
        'nees_mean_band': band,
        'mean_in_band': bool(band[0] <= np.mean(nees) <= band[1]),
        'beyond_95': float(np.mean(nees > CHI2_95)),
        'beyond_999': float(np.mean(nees > CHI2_999)),
        'beyond_999_ci': binomial_interval(beyond, n),
        'nees_mean_ci': [float(np.mean(nees)) - half, float(np.mean(nees)) + half],
        'measured_targets': int(measured.size),
        'nees_median_measured': float(np.median(measured)) if measured.size else math.nan,
        'beyond_999_measured': float(np.mean(measured > CHI2_999)) if measured.size
        else math.nan,
        'lost': int(np.sum(err > LOST_ERROR_M)),
        'failed': int(sum(r['status'] == 'failed' for r in rows)),
        'error_mean_m': float(np.mean(err)),
        'error_max_m': float(np.max(err)),
        'measurements': float(np.mean([r['measurements'] for r in rows])),
        'misses': float(np.mean([r['misses'] for r in rows])),
    }


def run(mission_arg, seeds: int, noise: str = 'pixel',
        estimators: Sequence[str] = DEFAULT_ESTIMATORS,
        gate_probability: Optional[float] = 0.999, progress: bool = True, *,
        truths: str = 'full', pose_noise: Optional[PoseNoise] = None) -> dict:
    """
    Run every estimator in closed loop over seeds 0..seeds-1; return the JSON report.

    :param truths: truth mode (``full``, ``truncated`` or ``offset:K``).
    :param pose_noise: rig pose noise of every mission (None: exact poses).
    """
    for est in estimators:
        if est not in ESTIMATORS:
            raise ValueError(f'unknown estimator {est!r}; choose from {tuple(ESTIMATORS)}')
    mode = str(parse_truths(truths))
    mission = load_mission(mission_arg)
    policy = cached_policy(mission, log=lambda m: print(m, file=sys.stderr))
    drawn = [draw_truths(mission, s, mode=mode) for s in range(seeds)]
    report = {'mission': mission.name, 'mission_sha256': mission.sha256, 'seeds': seeds,
              'noise': noise, 'truths': mode, 'planner': 'dp',
              'gate_probability': gate_probability, 'lost_error_m': LOST_ERROR_M,
              'pose_noise': describe_pose_noise(pose_noise), 'results': []}
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=seeds * len(estimators), desc='missions', file=sys.stderr,
                   leave=False, delay=1.0)
    for est in estimators:
        rows = []
        tic = time.perf_counter()
        for seed in range(seeds):
            result = run_mission(mission, make_planner('dp', mission, policy), seed=seed,
                                 noise=noise, truths=drawn[seed],
                                 gate_probability=gate_probability, estimator=est,
                                 pose_noise=pose_noise)
            rows.extend({'seed': seed, 'target': t.name, 'nees': t.nees, 'error_m': t.error_m,
                         'measurements': t.measurements, 'misses': t.misses,
                         'status': t.status} for t in result.targets)
            if bar is not None:
                bar.update(1)
        report['results'].append({'estimator': est, 'summary': summarize(rows),
                                  'wall_seconds': time.perf_counter() - tic, 'targets': rows})
    if bar is not None:
        bar.close()
    return report


def markdown(report: dict) -> str:
    """Return the report's summaries as a markdown table, one row per estimator."""
    head = '| estimator | ' + ' | '.join(label for _, label, _ in COLUMNS) + ' |'
    rows = [head, '|---|' + '---:|' * len(COLUMNS)]
    for res in report['results']:
        s = res['summary']
        cells = [fmt.format(*s[key]) if isinstance(s[key], list) else fmt.format(s[key])
                 for key, _, fmt in COLUMNS]
        rows.append(f"| {res['estimator']} | " + ' | '.join(cells) + ' |')
    return '\n'.join(rows)


def verdict(report: dict) -> List[str]:
    """
    Check the README's consistency targets for every pixel-space estimator (nothing is asserted).

    At most 2 % of final estimates beyond the 99.9 % ellipse, median NEES within 20 % of the
    chi-square(2) median, and no lost target.
    """
    lines = []
    for res in report['results']:
        if res['estimator'] == 'world':
            continue
        s = res['summary']
        rel = s['nees_median'] / CHI2_MEDIAN_2DOF - 1.0
        checks = [
            (s['beyond_999'] <= 0.02, f"beyond 99.9 % {s['beyond_999']:.1%} (target <= 2 %)"),
            (abs(rel) <= 0.2, f"median NEES {s['nees_median']:.3f} = {rel:+.1%} vs "
                              f'{CHI2_MEDIAN_2DOF:.3f} (target within 20 %)'),
            (s['lost'] == 0, f"lost {s['lost']} of {s['targets']} (target: none)"),
        ]
        lines.append(f"{report['mission']}, {res['estimator']}: " + '; '.join(
            f"{text} {'met' if ok else 'NOT met'}" for ok, text in checks))
    return lines


def plot_nees(report: dict, out_png) -> None:
    """Write the NEES ECDF of every estimator against the chi-square(2) CDF to `out_png`."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=110)
    values = [np.sort(np.asarray([t['nees'] for t in r['targets']], dtype=float))
              for r in report['results']]
    low = max(min(float(v[0]) for v in values), 1e-4)
    high = max(float(v[-1]) for v in values)
    grid = np.logspace(math.log10(low), math.log10(max(high, 100.0)), 400)
    ax.semilogx(grid, stats.chi2.cdf(grid, 2), '-', color='k', lw=1.5, label='chi2(2) CDF')
    for res, v in zip(report['results'], values):
        ecdf = np.arange(1, v.size + 1) / v.size
        ax.step(np.maximum(v, low), ecdf, where='post', lw=1.2,
                label=f"{res['estimator']} (median {res['summary']['nees_median']:.2f}, "
                      f"> 99.9 %: {res['summary']['beyond_999']:.1%})")
    for q, name in ((CHI2_95, '95 %'), (CHI2_999, '99.9 %')):
        ax.axvline(q, color='0.6', ls=':', lw=0.8)
        ax.annotate(name, (q, 0.02), fontsize=7, color='0.4', rotation=90)
    ax.set_xlabel('NEES of the final estimate (log scale)')
    ax.set_ylabel('fraction of targets')
    ax.set_title(f"{report['mission']}: {report['seeds']} seeds, {report['noise']} noise, "
                 f"truths {report['truths']}, DP policy, closed loop per estimator",
                 fontsize=9)
    ax.grid(True, lw=0.3)
    ax.legend(loc='upper left', fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def describe_pose_noise(pose_noise: Optional[PoseNoise]) -> Optional[dict]:
    """Return the pose noise as JSON-ready numbers (None: exact poses)."""
    if pose_noise is None:
        return None
    told = pose_noise.told()
    return {'white_stddev': [float(v) for v in pose_noise.white_stddev],
            'bias_stddev': [float(v) for v in pose_noise.bias_stddev],
            'bias': None if pose_noise.bias is None else [float(v) for v in pose_noise.bias],
            'told_cov': None if told is None else told.tolist()}


def pose_noise_from_args(args) -> Optional[PoseNoise]:
    """Return the PoseNoise of the parsed options (None: no pose noise option given)."""
    white = args.pose_noise or [0.0, 0.0, 0.0]
    bias = args.pose_bias_stddev or [0.0, 0.0, 0.0]
    if args.pose_noise is None and args.pose_bias_stddev is None and args.pose_told is None:
        return None
    told = np.array(white if args.pose_told is None else args.pose_told) ** 2
    if args.pose_told_bias:
        told = told + np.array(bias) ** 2
    return PoseNoise(white_stddev=white, bias_stddev=bias, told_cov=np.diag(told).tolist())


def main(mission_arg, seeds: int, noise: str, out: Path,
         estimators: Sequence[str] = DEFAULT_ESTIMATORS,
         gate_probability: Optional[float] = 0.999, *, truths: str = 'full',
         pose_noise: Optional[PoseNoise] = None) -> int:
    """Run the comparison; print the table; write JSON, markdown and the NEES plot to `out`."""
    report = run(mission_arg, seeds, noise, estimators, gate_probability, truths=truths,
                 pose_noise=pose_noise)
    table = markdown(report)
    verdicts = verdict(report)
    gate = 'off' if gate_probability is None else f'{gate_probability:g}'
    header = (f"{report['mission']}, {seeds} seeds, {noise} noise, truths "
              f"{report['truths']}, DP policy, gate {gate}; "
              f'NEES chi2(2) median {CHI2_MEDIAN_2DOF:.3f}, mean 2')
    stem = f"estimators_{report['mission']}_{noise}"
    if pose_noise is not None:
        described = report['pose_noise']
        told = np.sqrt(np.diag(described['told_cov'])) if described['told_cov'] else np.zeros(3)
        header += (f"; pose noise white {described['white_stddev']}, bias stddev "
                   f"{described['bias_stddev']}, told stddev {told.tolist()}")
        stem += '_pose_' + '_'.join(','.join(f'{v:g}' for v in values) for values in (
            described['white_stddev'], described['bias_stddev'], told))
    out.mkdir(parents=True, exist_ok=True)
    (out / f'{stem}.json').write_text(json.dumps(report, indent=1) + '\n')
    (out / f'{stem}.md').write_text(f'{header}\n\n{table}\n\n' + ''.join(
        f'- {line}\n' for line in verdicts))
    plot_nees(report, out / f'{stem}_nees.png')
    print(header)
    print(table)
    for line in verdicts:
        print(line)
    print(f'wrote {out}/{stem}.json, .md and _nees.png', file=sys.stderr)
    return 0
