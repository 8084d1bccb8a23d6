"""
`activeloc bench frontend`: the stereo front end against the planner-told-which-target mode.

Every configuration runs whole missions with the DP policy (direct loop) on the same seeds
and truths, drawn from the whole prior:

* ``requested``: today's sensor, told which target to look at; a picture measures that
  target or misses it (no clutter: it knows what it looks at);
* ``all/<association>/<clutter rate>``: a camera that reports every target in view without
  its name, plus a Poisson number of false detections per picture, through the front end
  (:mod:`activeloc_ros.perception`), jpda or gnn.

Layouts: a preset (``preset``: the mission given, e.g. hex10) or ``close:M``
(:func:`~activeloc_ros.mission.layouts.close_layout_mission`: M targets whose priors overlap,
one layout per seed). Reported per configuration, over every target of every seed:

* by name: localized (measured, not given up, final error within LOST_ERROR_M of its own
  truth) and NEES beyond the 99.9 % ellipse;
* as objects: the same after matching the final estimates to the truths (least total NEES,
  :func:`relabelling`): whether the mission found every object, whatever it called it.
  ``renamed`` counts the targets whose estimate holds another's truth, and in brackets
  those of them that are *ambiguous*: the most likely assignment of the truths to the priors
  (linear_sum_assignment on -log N(truth; prior)) is not the identity, so no front end
  without appearance can name them right (the told-which-target sensor knows the names);
* H and pictures per mission;
* over every detection, scored against the objects (a detection is right if it went to the
  target whose final estimate holds its truth, clutter if it was clutter): mis-associated
  hard decisions (the target's belief was tight, a filter, and took the detection, or
  clutter), over those decisions and over all detections; the labels of searching beliefs
  (those fuse the association's mixture: a label commits nothing); the labels under the
  mission's final beliefs (``StereoFrontEnd.labels``); and the calibration of the
  association probabilities beta;
* the hard decisions scored against the object each filter followed at the time instead
  (``DetectionCounts.tracked_wrong``: the association's errors, the renames apart), and
  those by kind (``tracked_kinds``, listed under the table), per mission
  (``per_mission``), and the 95 % bootstrap interval of their share of all detections over
  the missions (``mis_decided_tracked_ci95``: the layouts differ more than most changes of
  the front end do).
"""

import json
import math
from pathlib import Path
import sys
import time
from typing import List, Sequence

from activeloc_ros.direct_loop import DetectionCounts, draw_truths, run_mission, WRONG_KINDS
from activeloc_ros.mission.config import load_mission
from activeloc_ros.mission.layouts import close_layout_mission, parse_layout
from activeloc_ros.offline import cached_policy
from activeloc_ros.planners.registry import make_planner
import numpy as np
from scipy import stats
from scipy.optimize import linear_sum_assignment

LOST_ERROR_M = 1.0
RELABEL_NEES_CAP = 1e3
"""NEES beyond which an estimate is not of that truth at all (chi^2_2(0.999) is 13.8)."""
CHI2_999 = float(stats.chi2.ppf(0.999, 2))
DEFAULT_LAYOUTS = ('preset', 'close:6')
DEFAULT_CLUTTER = (0.0, 1.0, 5.0)
DEFAULT_ASSOCIATIONS = ('jpda', 'gnn')


def layout_missions(layout: str, mission_arg: str, seeds: int, first_seed: int = 0):
    """
    Return [(mission, truths (M, 2))] per seed of a layout ('preset' or 'close:M').

    Seeds first_seed .. first_seed + seeds - 1: a run can extend an earlier one.
    """
    m = parse_layout(layout, kinds=('close',))
    chosen = range(first_seed, first_seed + seeds)
    if m is None:
        mission = load_mission(mission_arg)
        return [(mission, draw_truths(mission, s, mode='full')) for s in chosen]
    out = []
    for s in chosen:
        mission = close_layout_mission(m, s)
        out.append((mission, np.array([t.true_position for t in mission.targets])))
    return out


def ambiguous_targets(mission, truths) -> List[bool]:
    """Return per target whether the priors' most likely labelling of the truths is not its own."""
    cost = np.empty((mission.n_targets, len(truths)))
    for i, t in enumerate(mission.targets):
        d = np.asarray(truths) - np.asarray(t.prior_mean)
        P = np.asarray(t.prior_cov)
        cost[i] = 0.5 * np.einsum('ni,ij,nj->n', d, np.linalg.inv(P), d) + \
            0.5 * math.log(np.linalg.det(P))  # -log N(truth_j; prior_i) + const
    rows, cols = linear_sum_assignment(cost)
    return [bool(c != r) for r, c in zip(rows, cols)]


def relabelling(result, truths) -> List[int]:
    """
    Return sigma: the truth each target's final estimate is of, by least total NEES.

    linear_sum_assignment on NEES(estimate_i, truth_j), capped at RELABEL_NEES_CAP, plus
    the distance in metres: the objects the mission localized, whatever their names.
    sigma(i) != i is a target localized under another's name. Beyond the cap an estimate
    is of no object (each such pair costs the same, and the distance decides among them):
    with NEES uncapped (or capped at 1e9) a sum of four wrong pairs of sure estimates, NEES
    about 1e8 each, beat one pair at the cap, and hex10 seed 17 had four targets sitting on
    their own truths scored 100-200 m off because one had failed.
    """
    cost = np.empty((len(result.targets), len(truths)))
    for i, t in enumerate(result.targets):
        d = np.asarray(truths) - np.asarray(t.final_estimate)
        cost[i] = np.minimum(np.einsum('ni,ij,nj->n', d, np.linalg.inv(t.covariance), d),
                             RELABEL_NEES_CAP) + np.linalg.norm(d, axis=1)
    rows, cols = linear_sum_assignment(cost)
    sigma = [0] * len(rows)
    for r, c in zip(rows, cols):
        sigma[r] = int(c)
    return sigma


def rescored(records, final, sigma) -> dict:
    """
    Return the detection counts with true labels mapped to the targets sigma says hold them.

    :param final: every detection's label under the mission's final beliefs.
    """
    holder = {truth: i for i, truth in enumerate(sigma)}
    mapped = DetectionCounts(records=[(holder[t] if t >= 0 else t, g, hard)
                                      for t, g, hard in records], final=final)
    return {'targets': mapped.targets, 'clutter': mapped.clutter,
            'wrong': mapped.mis_associated,
            'tight': mapped.tight_targets + mapped.tight_clutter,
            'tight_wrong': mapped.tight_wrong, 'final_wrong': mapped.final_wrong}


def configurations(clutter: Sequence[float], associations: Sequence[str]):
    """Return [(label, run_mission keyword arguments)]: requested, then all modes."""
    out = [('requested', {'detections': 'requested'})]
    for rate in clutter:
        for assoc in associations:
            out.append((f'all/{assoc}/{rate:g}', {'detections': 'all', 'clutter_rate': rate,
                                                  'association': assoc}))
    return out


def mission_interval(wrong, total, confidence: float = 0.95, resamples: int = 9999,
                     seed: int = 0) -> List[float]:
    """
    Return [low, high]: the percentile bootstrap interval of sum(wrong) / sum(total).

    wrong, total (M,): one mission's counts each; the missions are resampled, since the
    decisions of one mission are not independent (one wrong filter makes several). [nan,
    nan] for fewer than two missions or no detections.
    """
    wrong, total = np.asarray(wrong, dtype=float), np.asarray(total, dtype=float)
    if len(wrong) < 2 or not np.sum(total) > 0.0:
        return [math.nan, math.nan]

    def share(w, t, axis=-1):
        with np.errstate(invalid='ignore', divide='ignore'):
            return np.sum(w, axis=axis) / np.sum(t, axis=axis)

    ci = stats.bootstrap((wrong, total), share, paired=True, vectorized=True,
                         n_resamples=resamples, confidence_level=confidence,
                         method='percentile',
                         random_state=np.random.default_rng(seed)).confidence_interval
    return [float(ci.low), float(ci.high)]


def summarize(rows: List[dict], counts: List[dict]) -> dict:
    """Return the summary of a configuration's target rows and detection counts."""
    nees = np.array([r['nees'] for r in rows])
    err = np.array([r['error_m'] for r in rows])
    localized = [r['status'] == 'localized' and r['error_m'] <= LOST_ERROR_M for r in rows]
    clear = [not r['ambiguous'] for r in rows]
    localized_set = [r['status'] != 'failed' and r['error_set_m'] <= LOST_ERROR_M
                     for r in rows]
    out = {
        'targets': len(rows),
        'localized': int(sum(localized)),
        'localized_set': int(sum(localized_set)),
        'renamed': int(sum(r['renamed'] for r in rows)),
        'renamed_ambiguous': int(sum(r['renamed'] and r['ambiguous'] for r in rows)),
        'beyond_999_set': float(np.mean(np.array([r['nees_set'] for r in rows]) > CHI2_999)),
        'failed': int(sum(r['status'] == 'failed' for r in rows)),
        'ambiguous': int(sum(not c for c in clear)),
        'localized_unambiguous': int(sum(a and c for a, c in zip(localized, clear))),
        'beyond_999': float(np.mean(nees > CHI2_999)),
        'beyond_999_unambiguous': float(np.mean(nees[np.array(clear)] > CHI2_999))
        if any(clear) else math.nan,
        'error_median_m': float(np.median(err)),
        'H_mean': float(np.mean([c['H'] for c in counts])),
        'pictures_mean': float(np.mean([c['steps'] for c in counts])),
    }
    keys = ('targets', 'clutter', 'swapped', 'lost', 'false', 'tight_targets',
            'tight_clutter', 'tight_wrong', 'fallbacks', 'tracked_hard', 'tracked_wrong')
    det = {k: int(sum(c['detections'][k] for c in counts if c['detections'])) for k in keys}
    if any(c['detections'] for c in counts):
        total = det['targets'] + det['clutter']
        wrong = det['swapped'] + det['lost'] + det['false']
        tight = det['tight_targets'] + det['tight_clutter']
        n = np.sum([c['detections']['calibration_n'] for c in counts], axis=0)
        hits = np.sum([c['detections']['calibration_hits'] for c in counts], axis=0)
        sets = {k: sum(c['detections']['set'][k] for c in counts if c['detections'])
                for k in ('targets', 'clutter', 'wrong', 'tight', 'tight_wrong',
                          'final_wrong')}
        searching = sets['targets'] + sets['clutter'] - sets['tight']
        missions = [c['detections'] for c in counts if c['detections']]
        per_mission = {'tracked_wrong': [int(m['tracked_wrong']) for m in missions],
                       'detections': [int(m['targets'] + m['clutter']) for m in missions]}
        out.update({
            'detections_set': sets,
            'mis_associated_set': sets['wrong'] / total if total else math.nan,
            'mis_associated_set_tight': sets['tight_wrong'] / sets['tight'] if sets['tight']
            else math.nan,
            'mis_associated_set_search': (sets['wrong'] - sets['tight_wrong']) / searching
            if searching else math.nan,
            'mis_associated_set_final': sets['final_wrong'] / total if total else math.nan,
            'mis_decided_set': sets['tight_wrong'] / total if total else math.nan,
            'mis_decided_tracked': det['tracked_wrong'] / total if total else math.nan,
            'mis_decided_tracked_ci95': mission_interval(per_mission['tracked_wrong'],
                                                         per_mission['detections']),
            'per_mission': per_mission,
            'mis_associated_tracked': det['tracked_wrong'] / det['tracked_hard']
            if det['tracked_hard'] else math.nan,
            'detections': det, 'mis_associated': wrong / total if total else math.nan,
            'mis_associated_tight': det['tight_wrong'] / tight if tight else math.nan,
            'mis_associated_search': (wrong - det['tight_wrong']) / (total - tight)
            if total > tight else math.nan,
            'calibration_n': n.tolist(), 'calibration_hits': hits.tolist(),
            'tracked_kinds': {k: int(sum(c['detections']['tracked_kinds'][k]
                                         for c in counts if c['detections']))
                              for k in WRONG_KINDS}})
    return out


def run(mission_arg: str, seeds: int, layouts: Sequence[str] = DEFAULT_LAYOUTS,
        clutter: Sequence[float] = DEFAULT_CLUTTER,
        associations: Sequence[str] = DEFAULT_ASSOCIATIONS, noise: str = 'pixel',
        estimator: str = 'pixel', progress: bool = True, first_seed: int = 0) -> dict:
    """Run every configuration of every layout over seeds first_seed.. (seeds of them)."""
    report = {'mission': mission_arg, 'seeds': seeds, 'first_seed': first_seed, 'noise': noise,
              'estimator': estimator, 'truths': 'full', 'planner': 'dp',
              'lost_error_m': LOST_ERROR_M, 'layouts': []}
    configs = configurations(clutter, associations)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=seeds * len(configs) * len(layouts), desc='missions',
                   file=sys.stderr, leave=False, delay=1.0)
    for layout in layouts:
        missions = layout_missions(layout, mission_arg, seeds, first_seed)
        policies = {}
        entry = {'layout': layout, 'results': []}
        for label, kwargs in configs:
            rows, counts = [], []
            tic = time.perf_counter()
            for seed, (mission, truths) in enumerate(missions, start=first_seed):
                if mission.sha256 not in policies:
                    policies[mission.sha256] = cached_policy(mission, log=lambda m: None)
                result = run_mission(mission, make_planner('dp', mission,
                                                           policies[mission.sha256]),
                                     seed=seed, noise=noise, truths=truths,
                                     estimator=estimator, **kwargs)
                ambiguous = ambiguous_targets(mission, truths)
                sigma = relabelling(result, truths)
                for k, t in enumerate(result.targets):
                    e = np.asarray(t.final_estimate) - truths[sigma[k]]
                    rows.append({'seed': seed, 'target': t.name, 'nees': t.nees,
                                 'error_m': t.error_m, 'status': t.status,
                                 'ambiguous': ambiguous[k], 'renamed': sigma[k] != k,
                                 'error_set_m': float(np.linalg.norm(e)),
                                 'nees_set': float(e @ np.linalg.solve(t.covariance, e))})
                d = result.detections
                counts.append({'H': result.objective_H, 'steps': result.steps,
                               'detections': None if d is None else {
                                   **{k: getattr(d, k) for k in (
                                       'targets', 'clutter', 'swapped', 'lost', 'false',
                                       'tight_targets', 'tight_clutter', 'tight_wrong',
                                       'fallbacks', 'tracked_hard', 'tracked_wrong')},
                                   'tracked_kinds': dict(d.tracked_kinds),
                                   'calibration_n': list(d.calibration_n),
                                   'calibration_hits': list(d.calibration_hits),
                                   'set': rescored(d.records, d.final, sigma)}})
                if bar is not None:
                    bar.update(1)
            entry['results'].append({'config': label, 'summary': summarize(rows, counts),
                                     'wall_seconds': time.perf_counter() - tic,
                                     'targets': rows})
        if layout == 'preset':
            entry['layout'] = missions[0][0].name
        report['layouts'].append(entry)
    if bar is not None:
        bar.close()
    return report


COLUMNS = (
    ('localized', 'localized (names)'), ('beyond_999', '> 99.9 % (names)'),
    ('localized_set', 'localized (objects)'), ('beyond_999_set', '> 99.9 % (objects)'),
    ('renamed', 'renamed (ambiguous)'), ('H_mean', 'H'), ('pictures_mean', 'pictures'),
    ('mis_associated_set_tight', 'mis-assoc. hard'),
    ('mis_decided_set', 'hard wrong / all'),
    ('mis_decided_tracked', 'hard wrong / all, followed'),
    ('mis_associated_set_search', 'labels searching'),
    ('mis_associated_set_final', 'final labels wrong'),
)
PERCENT = ('beyond_999', 'beyond_999_set', 'mis_associated', 'mis_associated_tight',
           'mis_associated_search', 'mis_associated_set', 'mis_associated_set_tight',
           'mis_associated_set_search', 'mis_associated_set_final', 'mis_decided_set',
           'mis_decided_tracked', 'mis_associated_tracked')


def _cell(summary: dict, key: str) -> str:
    value = summary.get(key, math.nan)
    if key in ('localized', 'localized_set'):
        return f"{value}/{summary['targets']}"
    if key == 'renamed':
        return f"{value} ({summary['renamed_ambiguous']})"
    if key in PERCENT:
        return '' if value is None or (isinstance(value, float) and math.isnan(value)) \
            else f'{100.0 * value:.1f} %'
    return f'{value:.3f}' if key == 'H_mean' else f'{value:.1f}'


def markdown(report: dict) -> str:
    """Return one markdown table per layout, a row per configuration."""
    parts = []
    for entry in report['layouts']:
        first = report.get('first_seed', 0)
        seeds = f"{report['seeds']} seeds" + (f' from {first}' if first else '')
        rows = [f"**{entry['layout']}** ({seeds}, {report['noise']} noise, "
                f"{report['estimator']} estimator, truths from the whole prior)", '',
                '| configuration | ' + ' | '.join(label for _, label in COLUMNS) + ' |',
                '|---|' + '---:|' * len(COLUMNS)]
        for res in entry['results']:
            rows.append(f"| {res['config']} | " + ' | '.join(
                _cell(res['summary'], key) for key, _ in COLUMNS) + ' |')
        parts.append('\n'.join(rows))
    return '\n\n'.join(parts)


def calibration_lines(report: dict) -> List[str]:
    """Return, per layout and jpda configuration, hits / pairs of each tenth of beta."""
    lines = []
    for entry in report['layouts']:
        for res in entry['results']:
            s = res['summary']
            if 'calibration_n' not in s or not res['config'].startswith('all/jpda'):
                continue
            cells = [f'{h}/{n}' for h, n in zip(s['calibration_hits'], s['calibration_n'])]
            lines.append(f"{entry['layout']} {res['config']}: beta by tenth, detections that "
                         f"were the target's / pairs: " + ' '.join(cells))
    return lines


KIND_NAMES = {'took_clutter': 'a filter took clutter',
              'took_other_object': "a filter took another object's detection",
              'left_to_clutter': "a followed object's detection called clutter",
              'left_to_search': 'taken by a search',
              'left_to_named_search': 'taken by the search its prior names'}


def kind_lines(report: dict) -> List[str]:
    """Return, per layout and front-end configuration, the wrong hard decisions by kind."""
    lines = []
    for entry in report['layouts']:
        for res in entry['results']:
            s = res['summary']
            kinds = s.get('tracked_kinds')
            if kinds is None:
                continue
            det = s['detections']
            low, high = s['mis_decided_tracked_ci95']
            spread = '' if math.isnan(low) else \
                f', 95 % interval over the missions {100 * low:.2f}-{100 * high:.2f} %'
            lines.append(f"{entry['layout']} {res['config']}: wrong hard decisions against "
                         f"the followed objects, {det['tracked_wrong']} of "
                         f"{det['targets'] + det['clutter']} detections "
                         f"({100 * s['mis_decided_tracked']:.2f} %{spread}): " +
                         ', '.join(f'{KIND_NAMES[k]} {kinds[k]}' for k in WRONG_KINDS))
    return lines


def main(mission_arg: str, seeds: int, out: Path, layouts: Sequence[str] = DEFAULT_LAYOUTS,
         clutter: Sequence[float] = DEFAULT_CLUTTER,
         associations: Sequence[str] = DEFAULT_ASSOCIATIONS, noise: str = 'pixel',
         estimator: str = 'pixel', first_seed: int = 0) -> int:
    """Run the comparison; print the tables; write JSON and markdown to `out`."""
    report = run(mission_arg, seeds, layouts, clutter, associations, noise, estimator,
                 first_seed=first_seed)
    text = markdown(report) + '\n\n' + ''.join(f'- {line}\n'
                                               for line in calibration_lines(report) +
                                               kind_lines(report))
    out.mkdir(parents=True, exist_ok=True)
    stem = f'frontend_{noise}_{estimator}_{seeds}' + (f'_from{first_seed}' if first_seed else '')
    (out / f'{stem}.json').write_text(json.dumps(report, indent=1) + '\n')
    (out / f'{stem}.md').write_text(text)
    print(text)
    print(f'wrote {out}/{stem}.json and .md', file=sys.stderr)
    return 0
