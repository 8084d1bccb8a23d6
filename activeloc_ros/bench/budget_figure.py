"""
The equal-compute figure of `bench planners --budgets`: arvi's H against its decision budget.

One panel per noise mode of a report: arvi's mean H at each budget with its 95 % CI (error
bars, log budget axis), the DP as a horizontal line with its CI as a band (its decisions
take well under a millisecond: its compute is the offline solve), and greedy, when the
report has it, as a dashed line. Written as ``budgets.png`` beside the report.
"""

from pathlib import Path
from typing import Dict, List, Optional

from activeloc_ros.plotting import pyplot


def budget_series(report: dict, noise: str) -> Dict[str, object]:
    """
    Return what the panel of `noise` plots, read from a bench planners report.

    :return: {'budgets': [s, ...] ascending, 'arvi': [(mean H, ci95), ...] per budget,
        'dp': (mean, ci95) or None, 'greedy': (mean, ci95) or None}.
    :raises ValueError: when the report has no arvi result for that noise mode.
    """
    arvi, fixed = {}, {}
    for res in report.get('results', []):
        if res.get('noise') != noise:
            continue
        h = res['summary']['objective_H']
        pair = (float(h['mean']), float(h['ci95']))
        if res['kind'] == 'arvi':
            arvi[float(res['options']['budget_s'])] = pair
        elif res['kind'] in ('dp', 'greedy'):
            fixed[res['kind']] = pair
    if not arvi:
        raise ValueError(f'report of {report.get("mission")!r} has no arvi result for noise '
                         f'{noise!r}: run bench planners with --budgets')
    budgets = sorted(arvi)
    return {'budgets': budgets, 'arvi': [arvi[b] for b in budgets],
            'dp': fixed.get('dp'), 'greedy': fixed.get('greedy')}


def budget_figure(report: dict, out: Path, noises: Optional[List[str]] = None) -> Path:
    """
    Write the figure of `report` to `out` (PNG); return its path.

    :param noises: the noise modes to draw (default: every mode with an arvi result).
    """
    if noises is None:
        noises = sorted({r['noise'] for r in report.get('results', [])
                         if r.get('kind') == 'arvi'})
    series = [budget_series(report, n) for n in noises]  # raises before drawing
    plt = pyplot()
    fig, axes = plt.subplots(1, len(series), figsize=(5.0 * len(series), 3.8), squeeze=False)
    for ax, noise, s in zip(axes[0], noises, series):
        budgets = s['budgets']
        low, high = min(budgets) / 2.0, max(budgets) * 2.0
        if s['dp'] is not None:
            mean, ci = s['dp']
            ax.axhline(mean, color='tab:blue', label='dp (offline policy)')
            ax.axhspan(mean - ci, mean + ci, color='tab:blue', alpha=0.2, lw=0)
        if s['greedy'] is not None:
            ax.axhline(s['greedy'][0], color='tab:gray', ls='--', label='greedy')
        ax.errorbar(budgets, [m for m, _ in s['arvi']], yerr=[c for _, c in s['arvi']],
                    color='tab:red', marker='o', capsize=4, label='arvi')
        ax.set_xscale('log')
        ax.set_xlim(low, high)
        ax.set_xlabel('arvi budget per decision (s)')
        ax.set_ylabel('H (mean, 95 % CI)')
        ax.set_title(f"{report.get('mission')}, {report.get('seeds')} seeds, "
                     f"{report.get('layout', 'preset')}, {noise}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
