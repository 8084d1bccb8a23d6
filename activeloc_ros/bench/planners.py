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

Equal compute (``budgets``): 'arvi' runs once per wall-clock budget a decision (label
``arvi@<B>s``), and the report puts its H, distance, final errors, failures and real
decision times (median, p99) and expansions per second beside dp's.

Every mission is also one JSON line (``planners.jsonl`` beside the report; schema
:func:`mission_line`): planner, options, seed, noise, the truths, the mission (argument,
canonical YAML, sha256), git revision, package versions, per-decision seconds, arvi's
per-decision expansions and the outcome with its sha256. :func:`replay` runs each line
again and checks that the outcome is bit-identical. A wall-clock-budgeted arvi decision is
not repeatable as such (the machine decides how far it gets), so it is replayed with the
expansions it recorded as its expansion budgets, decision by decision: the search then
stops exactly where it stopped, and the replay is deterministic.
"""

import hashlib
from importlib import metadata
import json
import math
from pathlib import Path
import platform
import subprocess
import sys
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import load_mission, load_mission_text
from activeloc_ros.mission.layouts import parse_layout, random_layout_mission
from activeloc_ros.mission.model import Mission
from activeloc_ros.mission.scenarios import parse_truths
from activeloc_ros.offline import cached_policy
from activeloc_ros.planners.registry import available_planners, make_planner, PLANNERS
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
        'decision_seconds': seconds.tolist(),
    }


def expansion_metrics(metrics: dict, planner, result) -> None:
    """Add an arvi run's expansions and the seconds of the decisions that searched."""
    log = np.asarray(getattr(planner, 'expansion_log', []), dtype=float)
    seconds = np.asarray(result.decision_seconds, dtype=float)
    if log.size != seconds.size:
        return
    metrics['expansions'] = float(log.sum())
    metrics['expansion_seconds'] = float(seconds[log > 0].sum())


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


def planner_runs(planners: Sequence[str], budgets: Optional[Sequence[float]] = None
                 ) -> List[Tuple[str, str, dict]]:
    """Return (label, planner, options) of each run: arvi once per budget, if any."""
    runs = []
    for kind in planners:
        if kind == 'arvi' and budgets:
            runs += [(f'arvi@{b:g}s', 'arvi', {'budget_s': float(b)}) for b in budgets]
        else:
            runs.append((kind, kind, {}))
    return runs


def provenance() -> dict:
    """Return the git revision of this package's checkout (or None) and the versions."""
    root = Path(__file__).resolve().parents[2]
    revision = None
    try:
        head = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'],
                              capture_output=True, text=True, timeout=10)
        if head.returncode == 0:
            dirty = subprocess.run(['git', '-C', str(root), 'status', '--porcelain',
                                    '--untracked-files=no'],
                                   capture_output=True, text=True, timeout=10)
            revision = head.stdout.strip() + ('+dirty' if dirty.stdout.strip() else '')
    except (OSError, subprocess.SubprocessError):
        pass
    versions = {'python': platform.python_version()}
    for dist in ('activeloc_ros', 'numpy', 'scipy'):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return {'git_revision': revision, 'versions': versions}


def outcome(result) -> dict:
    """Return what a replay must reproduce bit for bit (no wall-clock times)."""
    return {
        'planner': result.planner, 'objective_H': result.objective_H,
        'distance_m': result.distance_m, 'steps': result.steps,
        'completed': result.completed, 'done_reason': result.done_reason,
        'unreachable': result.unreachable, 'path': result.path, 'pictures': result.pictures,
        'targets': [{'name': t.name, 'status': t.status, 'reason': t.reason,
                     'final_estimate': t.final_estimate, 'covariance': t.covariance,
                     'error_m': t.error_m, 'measurements': t.measurements,
                     'misses': t.misses} for t in result.targets],
    }


def digest(tree) -> str:
    """Return the sha256 of a JSON tree (sorted keys; floats as repr, which reads back)."""
    text = json.dumps(tree, sort_keys=True, separators=(',', ':'))
    return hashlib.sha256(text.encode('utf-8')).hexdigest()


def mission_line(label: str, kind: str, options: dict, seed: int, noise: str,
                 truths: str, truth, layout: str, mission_arg, mission: Mission, planner,
                 result, origin: dict) -> dict:
    """
    Return one mission's JSON line.

    ``{"planner": label, "kind", "options", "seed", "noise", "estimator", "truths" (mode),
    "truth_positions" [[x, y], ...], "layout", "mission" (the argument), "mission_name",
    "mission_sha256", "mission_yaml" (canonical), "git_revision", "versions",
    "decision_seconds" [...], "expansions" (arvi: per decision, else null), "outcome",
    "outcome_sha256"}``.
    """
    result_tree = outcome(result)
    log = getattr(planner, 'expansion_log', None)
    return {
        'planner': label, 'kind': kind, 'options': options, 'seed': int(seed),
        'noise': noise, 'estimator': 'pixel' if noise == 'pixel' else 'world',
        'truths': truths, 'truth_positions': np.asarray(truth, dtype=float).tolist(),
        'layout': layout, 'mission': str(mission_arg), 'mission_name': mission.name,
        'mission_sha256': mission.sha256, 'mission_yaml': mission.canonical_yaml,
        **origin, 'decision_seconds': list(map(float, result.decision_seconds)),
        'expansions': None if log is None else [int(n) for n in log],
        'outcome': result_tree, 'outcome_sha256': digest(result_tree),
    }


def run(mission_arg, seeds: int, noises: List[str], planners: List[str],
        progress: bool = True, *, truths: str = 'full', layout: str = 'preset',
        budgets: Optional[Sequence[float]] = None, jsonl=None) -> dict:
    """
    Run every planner x noise mode over seeds 0..seeds-1; return the JSON report.

    :param truths: truth mode (``full``, ``truncated`` or ``offset:K``).
    :param layout: ``preset`` (the mission itself) or ``random:M`` (a random layout per
        seed, with the mission as its base).
    :param budgets: arvi's wall-clock seconds a decision, one run each (default: its 1 s).
    :param jsonl: a text file to write one JSON line per mission to (:func:`mission_line`).
    :return: the report; it names its ``truths`` and ``layout``, and with a random layout
        lists every seed's mission (name, sha256) under ``layouts``.
    """
    truths = str(parse_truths(truths))
    parse_layout(layout)
    base = load_mission(mission_arg)
    report = {'mission': base.name, 'mission_sha256': base.sha256, 'seeds': seeds,
              'rho': base.planner.rho, 'truths': truths, 'layout': layout,
              'budgets': list(budgets or []), 'results': []}
    if layout != 'preset':
        report['layouts'] = []
    runs_of = planner_runs(planners, budgets)
    origin = provenance()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=seeds * len(noises) * len(runs_of), desc='missions',
                   file=sys.stderr, leave=False, delay=1.0)
    runs = {(noise, label): [] for noise in noises for label, _, _ in runs_of}
    # dp needs the policy; an entry-point planner gets it too (registry docstring)
    need_policy = any(kind == 'dp' or kind not in PLANNERS for kind in planners)
    for seed, mission, policy, truth in seed_missions(base, layout, seeds, truths,
                                                      need_policy):
        if layout != 'preset':
            report['layouts'].append({'seed': seed, 'mission': mission.name,
                                      'mission_sha256': mission.sha256})
        for noise in noises:
            for label, kind, options in runs_of:
                planner = make_planner(kind, mission, policy, seed=seed, **options)
                # Each noise mode with the estimator made for it, as activeloc sim does.
                result = run_mission(mission, planner, seed=seed, noise=noise, truths=truth,
                                     estimator='pixel' if noise == 'pixel' else 'world')
                metrics = run_metrics(result)
                expansion_metrics(metrics, planner, result)
                runs[noise, label].append(metrics)
                if jsonl is not None:
                    line = mission_line(label, kind, options, seed, noise, truths, truth,
                                        layout, mission_arg, mission, planner, result, origin)
                    jsonl.write(json.dumps(line) + '\n')
                    jsonl.flush()
                if bar is not None:
                    bar.update(1)
    for (noise, label), rows in runs.items():
        summary = {}
        for key, _, _ in METRICS:
            mean, half = mean_ci([r[key] for r in rows])
            summary[key] = {'mean': mean, 'ci95': half}
        for phase in ('search', 'localize'):
            pooled = np.concatenate([r.pop(f'{phase}_seconds') for r in rows])
            summary[f'{phase}_p99_ms'] = (1e3 * float(np.percentile(pooled, 99))
                                          if pooled.size else math.nan)
        pooled = np.concatenate([r.pop('decision_seconds') for r in rows])
        summary['decision_median_ms'] = 1e3 * float(np.median(pooled)) if pooled.size \
            else math.nan
        summary['decision_p99_ms'] = 1e3 * float(np.percentile(pooled, 99)) if pooled.size \
            else math.nan
        if rows and all('expansions' in r for r in rows):
            seconds = sum(r['expansion_seconds'] for r in rows)
            summary['expansions_per_s'] = sum(r['expansions'] for r in rows) / seconds \
                if seconds > 0.0 else math.nan
        kind, options = next((k, o) for lb, k, o in runs_of if lb == label)
        report['results'].append({
            'planner': label, 'kind': kind, 'options': options, 'noise': noise,
            'summary': summary, 'runs': rows,
            'estimator': 'pixel' if noise == 'pixel' else 'world'})
    if bar is not None:
        bar.close()
    return report


def equal_compute(report: dict) -> str:
    """Return arvi at each budget beside dp (markdown), or '' without budgets."""
    if not report.get('budgets'):
        return ''
    head = ('| noise | planner | H | distance (m) | sum final RMSE (m) | max final error (m) '
            '| failed targets | decision median ms | decision p99 ms | expansions / s |')
    rows = [head, '|---|---|' + '---:|' * 8]
    for res in report['results']:
        if res['kind'] not in ('arvi', 'dp'):
            continue
        s = res['summary']
        cells = []
        for key, fmt in (('objective_H', '{:.4f}'), ('distance_m', '{:.1f}'),
                         ('sum_rmse_m', '{:.4f}'), ('max_error_m', '{:.4f}'),
                         ('failed', '{:.2f}')):
            ci = '' if math.isnan(s[key]['ci95']) else ' ± ' + fmt.format(s[key]['ci95'])
            cells.append(fmt.format(s[key]['mean']) + ci)
        cells += [f"{s['decision_median_ms']:.1f}", f"{s['decision_p99_ms']:.1f}",
                  f"{s['expansions_per_s']:.0f}" if 'expansions_per_s' in s else '']
        rows.append(f"| {res['noise']} | {res['planner']} | " + ' | '.join(cells) + ' |')
    return '\n'.join(rows)


def replay(path, log=print) -> int:
    """
    Run every line of a planners.jsonl again; return how many outcomes differ.

    Each line's mission is rebuilt from its argument (and layout) or, if that no longer
    gives the recorded sha256, from its canonical YAML; its truths are the recorded ones.
    An arvi run is replayed with its recorded expansions as per-decision expansion budgets
    (no wall clock), so it stops where it stopped (module docstring).
    """
    differ = 0
    lines = [ln for ln in Path(path).read_text(encoding='utf-8').splitlines() if ln.strip()]
    for n, text in enumerate(lines, 1):
        line = json.loads(text)
        mission = _replay_mission(line)
        kind, options = line['kind'], dict(line['options'])
        policy = cached_policy(mission, log=_log) \
            if kind == 'dp' or kind not in PLANNERS else None
        if kind == 'arvi' and line['expansions'] is not None and \
                'expansions' not in options:
            options.pop('budget_s', None)
            options['expansions'] = line['expansions']
        planner = make_planner(kind, mission, policy, seed=line['seed'], **options)
        result = run_mission(mission, planner, seed=line['seed'], noise=line['noise'],
                             truths=np.asarray(line['truth_positions'], dtype=float),
                             estimator=line['estimator'])
        same = digest(outcome(result)) == line['outcome_sha256']
        differ += not same
        log(f"{n}/{len(lines)} {line['planner']} seed {line['seed']} {line['noise']}: "
            f"{'identical' if same else 'DIFFERS'} (H {result.objective_H:.6f}, recorded "
            f"{line['outcome']['objective_H']:.6f})")
    return differ


def _replay_mission(line: dict) -> Mission:
    want = line['mission_sha256']
    try:
        base = load_mission(line['mission'])
        m = parse_layout(line['layout'])
        mission = base if m is None else random_layout_mission(m, line['seed'], base=base)
        if mission.sha256 == want:
            return mission
    except Exception:  # moved or changed: the recorded text below
        pass
    mission = load_mission_text(line['mission_yaml'], f"{line['mission']} (recorded)")
    if mission.sha256 != want:
        raise ValueError(f"line of {line['mission']!r}: the recorded mission has sha256 "
                         f'{mission.sha256}, the line says {want}')
    return mission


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
         truths: str = 'full', layout: str = 'preset',
         budgets: Optional[Sequence[float]] = None) -> int:
    """Run the comparison, print the tables and write JSON, markdown and JSON lines to `out`."""
    known = available_planners()
    for p in planners:
        if p not in known:
            raise ValueError(f'unknown planner {p!r}; choose from {known}')
    if budgets and 'arvi' not in planners:
        raise ValueError('budgets are for arvi: add it to the planners')
    noises = ['gaussian', 'pixel'] if noise == 'both' else [noise]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / 'planners.jsonl', 'w', encoding='utf-8') as jsonl:
        report = run(mission_arg, seeds, noises, planners, truths=truths, layout=layout,
                     budgets=budgets, jsonl=jsonl)
    table = markdown(report)
    verdicts = '\n'.join(verdict(report, n) for n in noises)
    compute = equal_compute(report)
    compute = f'\n\nEqual compute (arvi per decision budget beside dp):\n\n{compute}' \
        if compute else ''
    (out / 'planners.json').write_text(json.dumps(report, indent=1) + '\n')
    (out / 'planners.md').write_text(f'{header(report)}\n\n{table}\n\n{verdicts}{compute}\n')
    written = ['planners.json', 'planners.md', 'planners.jsonl']
    if budgets:
        from activeloc_ros.bench.budget_figure import budget_figure
        budget_figure(report, out / 'budgets.png')
        written.append('budgets.png')
    print(header(report))
    print(table)
    print(verdicts + compute)
    print(f"wrote {', '.join(f'{out}/{name}' for name in written)}", file=sys.stderr)
    return 0
