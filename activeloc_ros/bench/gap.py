"""
`activeloc bench gap`: the approximate global planner against the exact one, mission by mission.

The missions are those the exact DP can solve: hexagonal lattices (``make_hex_mission(M)``,
one policy per M, run on `seeds` truth seeds) and random layouts (``random_layout_mission(M,
seed=s)`` for s < `seeds`, each with its own policy and run on seed s, as ``bench planners
--layout random:M`` does). Truths come from the whole prior (``draw_truths(mission, seed,
mode='full')``), the same for every planner, and so do the noise streams (one per target).
The approximate planner's window is W = min(window, M - 1), always smaller than the
mission, unless ``cap=False``.

Per mission: the closed-loop H of the exact plan and of the approximate one (the direct
loop, each noise mode with its estimator), whether their decisions were identical (the same
pictures, pose for pose: then the outcome is identical too), localized targets; and per
layout the plans followed in the DP's own noise-free model
(:func:`~activeloc_ros.solver.window_dp.rollout`: the model value, a discounted return
whose most is the exact DP's value at start, and the model's H).

The control (``control=EPS``): the exact DP of the same mission with the driving weight
rho scaled by (1 + EPS), a plan whose decisions differ from the exact ones only where their
value differs by a negligible amount (its model value, scored with the mission's own rho, is
reported beside it). Its closed-loop gap to the exact plan is the noise floor: how far a
planner that is as good as exact in the model but not decision-identical lands from exact
in closed loop, because a different decision order takes different pictures.

Output (``out``): ``gap.jsonl``, one line per mission (:func:`mission_row`), written as
the missions finish; ``gap.json`` (options, summary, model rows) and ``gap.md`` (tables).
"""

import json
import math
from pathlib import Path
import sys
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

from activeloc_ros.bench.planners import mean_ci, provenance
from activeloc_ros.direct_loop import draw_truths, run_mission
from activeloc_ros.mission.config import mission_from_dict, mission_to_dict
from activeloc_ros.mission.layouts import random_layout_mission
from activeloc_ros.mission.model import Mission
from activeloc_ros.mission.scenarios import make_hex_mission
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.precompute import precompute
from activeloc_ros.solver.window_dp import (
    check_window, DEFAULT_WINDOW, MAX_WINDOW, rollout, tables_from_arrays,
)

#: The defaults of the issue's measurement: hex M, random M, seeds (layouts) per M.
HEX_RANGE = tuple(range(4, 15))
RANDOM_RANGE = tuple(range(6, 13))
SEEDS = 10

#: The control's relative change of rho (module docstring).
CONTROL_EPS = 1e-3

#: ``--quick``: a few small missions, for a test or a smoke run (seconds).
QUICK = {'hex': (3, 4), 'random': (4,), 'seeds': 2}

NOISES = ('gaussian', 'pixel')
PLANS = ('exact', 'approx', 'control')


def window_for(m: int, window: int = DEFAULT_WINDOW, cap: bool = True) -> int:
    """Return the approximate planner's window of an M-target mission: min(W, M - 1)."""
    w = check_window(window)
    return check_window(min(w, m - 1)) if cap else w


def check_m(m: int) -> int:
    """Return M if the exact DP takes it and a smaller window exists (2..MAX_WINDOW)."""
    if isinstance(m, bool) or not isinstance(m, int) or not 2 <= m <= MAX_WINDOW:
        raise ValueError(f'M must be an int in 2..{MAX_WINDOW} (the exact DP solves it and '
                         f'a window smaller than M exists), got {m!r}')
    return m


def layouts(hex_ms: Sequence[int], random_ms: Sequence[int], seeds: int
            ) -> Iterator[Tuple[str, int, Mission, List[int]]]:
    """
    Yield (kind, M, mission, truth seeds) of every layout.

    ``hex``: one mission per M, run on seeds 0..seeds-1; ``random``: layout s of M targets
    for s < seeds, run on seed s.
    """
    for m in hex_ms:
        yield 'hex', check_m(m), make_hex_mission(m), list(range(seeds))
    for m in random_ms:
        for s in range(seeds):
            yield 'random', check_m(m), random_layout_mission(m, s), [s]


def perturbed(mission: Mission, eps: float) -> Mission:
    """Return `mission` with rho scaled by (1 + eps) (named ``<name>_rho+<eps>``)."""
    data = mission_to_dict(mission)
    rho = float(data['planner']['rho']) * (1.0 + float(eps))
    if not 0.0 <= rho <= 1.0:
        raise ValueError(f'control: rho (1 + {eps!r}) = {rho!r} is outside [0, 1]')
    data['planner']['rho'] = rho
    data['name'] = f'{mission.name}_rho+{eps:g}'
    return mission_from_dict(data, f'perturbed({mission.source}, {eps!r})')


def solve_plans(mission: Mission, window: int, control: Optional[float]) -> Dict[str, Policy]:
    """Return the policies {'exact', 'approx' (window W), 'control' (if asked)}."""
    plans = {'exact': precompute(mission, global_mode='exact'),
             'approx': precompute(mission, global_mode='approx', window=window)}
    if control:
        plans['control'] = precompute(perturbed(mission, control), global_mode='exact')
    return plans


def model_plans(mission: Mission, plans: Dict[str, Policy], window: int) -> Dict[str, dict]:
    """
    Follow each plan in the DP's own model (no noise), scored with the mission's rho.

    :return: per plan {value, objective, distance, order, legs, solves}.
    """
    rho, start = mission.planner.rho, mission.robot.start
    out = {}
    for name, policy in plans.items():
        p = policy.mission.planner
        tables = tables_from_arrays(policy.arrays, p.rho, p.gamma_global)
        size = window if name == 'approx' else mission.n_targets
        r = rollout(tables, start, size, score_rho=rho)
        out[name] = {'value': r.value, 'objective': r.objective, 'distance': r.distance,
                     'order': [int(t) for t in r.order], 'solves': r.solves,
                     'legs': [[int(t), int(j), int(k), float(d)] for t, j, k, d in r.legs]}
    return out


def pct(a: float, b: float) -> float:
    """Return the relative difference of a against b, in percent."""
    return 100.0 * (a / b - 1.0)


def model_row(kind: str, m: int, window: int, mission: Mission, model: Dict[str, dict],
              control: Optional[float]) -> dict:
    """Return one layout's model line: each plan's model value and H, and the gaps (%)."""
    ex = model['exact']
    row = {'layout': kind, 'M': m, 'W': window, 'mission': mission.name,
           'mission_sha256': mission.sha256, 'control_eps': control, 'model': model}
    for name in PLANS[1:]:
        if name in model:
            row[f'{name}_model_gap_pct'] = pct(model[name]['objective'], ex['objective'])
            row[f'{name}_model_value_loss_pct'] = -pct(model[name]['value'], ex['value'])
            row[f'{name}_model_identical'] = model[name]['legs'] == ex['legs']
    return row


def closed_loop(mission: Mission, policy: Policy, seed: int, noise: str, truths):
    """Run the DP planner of `policy` on `mission` (its rho scores H) in the direct loop."""
    return run_mission(mission, DPPlanner(policy), seed=seed, noise=noise, truths=truths,
                       estimator='pixel' if noise == 'pixel' else 'world')


def mission_row(base: dict, seed: int, noise: str, results: dict) -> dict:
    """
    Return one mission's line: the layout's model line with the closed loop of each plan.

    ``<plan>_H``, ``<plan>_distance_m``, ``<plan>_pictures``, ``<plan>_localized`` (targets),
    ``<plan>_completed``; ``approx_gap_pct`` and ``control_gap_pct`` (H against exact's, %);
    ``approx_identical``, ``control_identical``: the same pictures as exact's.
    """
    row = {k: v for k, v in base.items() if k != 'model'}
    row.update(seed=int(seed), noise=noise)
    ex = results['exact']
    for name, r in results.items():
        row[f'{name}_H'] = r.objective_H
        row[f'{name}_distance_m'] = r.distance_m
        row[f'{name}_pictures'] = len(r.pictures)
        row[f'{name}_localized'] = sum(t.status == 'localized' for t in r.targets)
        row[f'{name}_completed'] = r.completed
        if name != 'exact':
            row[f'{name}_gap_pct'] = pct(r.objective_H, ex.objective_H)
            row[f'{name}_identical'] = r.pictures == ex.pictures
    row['targets'] = len(ex.targets)
    return row


def gap_stats(rows: Sequence[dict], plan: str) -> dict:
    """
    Return a plan's closed-loop gap to exact over `rows` (missions of one noise mode).

    mean_gap_pct and ci95_pct (Student t), summed_gap_pct (sum of H against exact's sum),
    worst_gap_pct with worst_mission (name, seed), best_gap_pct, identical_share, the
    missions with every target localized (exact's and the plan's) and the localized targets.
    """
    gaps = [r[f'{plan}_gap_pct'] for r in rows]
    mean, half = mean_ci(gaps)
    worst = max(range(len(rows)), key=lambda n: gaps[n])
    differ = [g for g, r in zip(gaps, rows) if not r[f'{plan}_identical']]
    return {
        'differing': {'missions': len(differ),
                      'mean_gap_pct': sum(differ) / len(differ) if differ else math.nan,
                      'mean_abs_gap_pct': sum(map(abs, differ)) / len(differ) if differ
                      else math.nan,
                      'over_3pct': sum(g > 3.0 for g in differ)},
        'missions': len(rows), 'mean_gap_pct': mean, 'ci95_pct': half,
        'summed_gap_pct': pct(sum(r[f'{plan}_H'] for r in rows),
                              sum(r['exact_H'] for r in rows)),
        'worst_gap_pct': gaps[worst],
        'worst_mission': {'mission': rows[worst]['mission'], 'seed': rows[worst]['seed']},
        'best_gap_pct': min(gaps),
        'identical_share': sum(bool(r[f'{plan}_identical']) for r in rows) / len(rows),
        'all_localized': {p: sum(r[f'{p}_localized'] == r['targets'] for r in rows)
                          for p in ('exact', plan)},
        'localized_targets': {p: sum(r[f'{p}_localized'] for r in rows)
                              for p in ('exact', plan)},
        'targets': sum(r['targets'] for r in rows),
    }


def model_stats(models: Sequence[dict], plan: str) -> dict:
    """Return a plan's model gap over the layouts: H mean / worst (%), value loss, identical."""
    gaps = [r[f'{plan}_model_gap_pct'] for r in models]
    loss = [r[f'{plan}_model_value_loss_pct'] for r in models]
    worst = max(range(len(models)), key=lambda n: gaps[n])
    return {'layouts': len(models), 'mean_gap_pct': float(sum(gaps) / len(gaps)),
            'worst_gap_pct': gaps[worst], 'worst_layout': models[worst]['mission'],
            'mean_value_loss_pct': float(sum(loss) / len(loss)),
            'worst_value_loss_pct': max(loss),
            'identical_share': sum(bool(r[f'{plan}_model_identical']) for r in models)
            / len(models)}


def summarize(rows: Sequence[dict], models: Sequence[dict]) -> dict:
    """Return {'model': {plan: model_stats}, 'closed_loop': {noise: {plan: gap_stats}}}."""
    plans = [p for p in PLANS[1:] if models and f'{p}_model_gap_pct' in models[0]]
    out = {'model': {p: model_stats(models, p) for p in plans}, 'closed_loop': {}}
    for noise in NOISES:
        sel = [r for r in rows if r['noise'] == noise]
        if sel:
            out['closed_loop'][noise] = {p: gap_stats(sel, p) for p in plans}
    return out


def _f(x: float, fmt: str = '{:+.2f} %') -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return 'n/a'
    text = fmt.format(x)
    return fmt.format(0.0) if float(text.split()[0]) == 0.0 else text  # no '-0.00'


def markdown(summary: dict, options: dict) -> str:
    """Return the summary as markdown: the closed-loop table, then the model table."""
    lines = [f"hex M = {_ranges(options['hex'])}, random M = {_ranges(options['random'])}, "
             f"{options['seeds']} seeds (layouts) per M, W = min({options['window']}, M - 1)"
             + ('' if options['cap'] else ' (uncapped)') + ', truths from the whole prior'
             + (f", control: exact with rho x (1 + {options['control']:g})"
                if options['control'] else ''), '']
    if summary['closed_loop']:
        lines += ['| noise | plan | missions | mean H gap (95 % CI) | summed H | worst mission '
                  '| decisions identical to exact | every target localized (exact / plan) |',
                  '|---|---|---:|---:|---:|---:|---:|---:|']
        for noise, plans in summary['closed_loop'].items():
            for plan, s in plans.items():
                w = s['worst_mission']
                lines.append(
                    f"| {noise} | {plan} | {s['missions']} | {_f(s['mean_gap_pct'])} "
                    f"(± {_f(s['ci95_pct'], '{:.2f}')}) | {_f(s['summed_gap_pct'])} | "
                    f"{_f(s['worst_gap_pct'])} ({w['mission']}, seed {w['seed']}) | "
                    f"{100 * s['identical_share']:.0f} % | {s['all_localized']['exact']} / "
                    f"{s['all_localized'][plan]} |")
        lines.append('')
    lines += ["Model (each plan followed in the DP's noise-free model, per layout):", '',
              '| plan | layouts | mean H gap | worst H gap | mean value loss | worst value loss '
              '| plans identical to exact |', '|---|---:|---:|---:|---:|---:|---:|']
    for plan, s in summary['model'].items():
        lines.append(f"| {plan} | {s['layouts']} | {_f(s['mean_gap_pct'], '{:+.3f} %')} | "
                     f"{_f(s['worst_gap_pct'])} ({s['worst_layout']}) | "
                     f"{_f(s['mean_value_loss_pct'], '{:.4f} %')} | "
                     f"{_f(s['worst_value_loss_pct'], '{:.3f} %')} | "
                     f"{100 * s['identical_share']:.0f} % |")
    return '\n'.join(lines)


def _ranges(ms: Sequence[int]) -> str:
    ms = list(ms)
    if not ms:
        return 'none'
    if ms == list(range(ms[0], ms[-1] + 1)):
        return f'{ms[0]}..{ms[-1]}' if len(ms) > 1 else str(ms[0])
    return ','.join(map(str, ms))


def run(hex_ms: Sequence[int] = HEX_RANGE, random_ms: Sequence[int] = RANDOM_RANGE,
        seeds: int = SEEDS, noises: Sequence[str] = NOISES, window: int = DEFAULT_WINDOW,
        control: Optional[float] = CONTROL_EPS, *, cap: bool = True, model_only: bool = False,
        jsonl=None, progress: bool = True) -> dict:
    """
    Run the gap benchmark (module docstring); return {'options', 'summary', 'models', 'rows'}.

    :param control: EPS of the control (None or 0: no control).
    :param cap: W = min(window, M - 1); False: the window as given (W >= M is the exact DP).
    :param model_only: the model rows only, no closed loop.
    :param jsonl: a text file for one JSON line per mission (per layout if model_only).
    """
    for noise in noises:
        if noise not in NOISES:
            raise ValueError(f'noise must be one of {", ".join(NOISES)}, got {noise!r}')
    if seeds < 1:
        raise ValueError(f'seeds must be >= 1, got {seeds!r}')
    control = float(control) if control else None
    all_layouts = list(layouts(hex_ms, random_ms, seeds))
    runs = 0 if model_only else sum(len(s) for _, _, _, s in all_layouts) * len(noises)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(all_layouts) + runs, desc='layouts + missions', file=sys.stderr,
                   leave=False, delay=1.0)
    options = {'hex': list(hex_ms), 'random': list(random_ms), 'seeds': seeds,
               'noises': list(noises), 'window': window, 'cap': cap, 'control': control,
               'model_only': model_only, 'truths': 'full', **provenance()}
    models, rows = [], []
    for kind, m, mission, truth_seeds in all_layouts:
        w = window_for(m, window, cap)
        plans = solve_plans(mission, w, control)
        model = model_row(kind, m, w, mission, model_plans(mission, plans, w), control)
        models.append(model)
        if model_only and jsonl is not None:
            jsonl.write(json.dumps(model) + '\n')
            jsonl.flush()
        if bar is not None:
            bar.update(1)
        if model_only:
            continue
        for seed in truth_seeds:
            truths = draw_truths(mission, seed, mode='full')
            for noise in noises:
                results = {name: closed_loop(mission, policy, seed, noise, truths)
                           for name, policy in plans.items()}
                row = mission_row(model, seed, noise, results)
                rows.append(row)
                if jsonl is not None:
                    jsonl.write(json.dumps(row) + '\n')
                    jsonl.flush()
                if bar is not None:
                    bar.update(1)
    if bar is not None:
        bar.close()
    return {'options': options, 'summary': summarize(rows, models), 'models': models,
            'rows': rows}


def main(out: Path, **kwargs) -> int:
    """Run the benchmark, print the tables, write gap.jsonl, gap.json and gap.md to `out`."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / 'gap.jsonl', 'w', encoding='utf-8') as jsonl:
        report = run(jsonl=jsonl, **kwargs)
    table = markdown(report['summary'], report['options'])
    (out / 'gap.json').write_text(json.dumps(
        {k: report[k] for k in ('options', 'summary', 'models')}, indent=1) + '\n')
    (out / 'gap.md').write_text(table + '\n')
    print(table)
    print(f'wrote {out}/gap.jsonl, {out}/gap.json, {out}/gap.md', file=sys.stderr)
    return 0
