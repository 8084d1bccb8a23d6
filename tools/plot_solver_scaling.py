"""
Draw the solver's time and memory against M for both global modes: solver_scaling.png.

Run from the repository root after ``activeloc bench solver`` has written one JSON per mode,
e.g.::

    activeloc bench solver --targets 2-16 --global exact --layout random -o bench/exact.json
    activeloc bench solver --targets 4-100 --global approx --layout random -o bench/approx.json
    python tools/plot_solver_scaling.py bench/exact.json bench/approx.json

Each file's rows (M, mode, median total seconds, peak RSS) become one line per mode on two
log-scale panels; the exact solve's own estimate of its memory is drawn dashed beyond the
rows that ran, where it would not fit.
"""

import argparse
import json

from activeloc_ros.plotting import pyplot, save_figure


def main(argv=None) -> int:
    """Read the bench solver JSON files and write the figure."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('files', nargs='+', help='bench solver JSON outputs')
    parser.add_argument('--out', default='docs/figures/solver_scaling.png')
    args = parser.parse_args(argv)
    rows = [r for f in args.files for r in json.load(open(f))['rows']]
    plt = pyplot()
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    for mode, style in (('exact', 'o-'), ('approx', 's-')):
        sel = sorted((r for r in rows if r['mode'] == mode), key=lambda r: r['M'])
        if not sel:
            continue
        label = mode if mode == 'exact' else f"approx (W = {sel[0]['window']})"
        ms = [r['M'] for r in sel]
        ax_t.plot(ms, [r['median_total_seconds'] for r in sel], style, ms=4, label=label)
        ax_m.plot(ms, [r['peak_rss_mb'] for r in sel], style, ms=4, label=label)
    estimate = sorted(rows, key=lambda r: r['M'])
    ax_m.plot([r['M'] for r in estimate], [r['exact_estimate_mb'] for r in estimate], '--',
              color='0.5', label='exact: estimated memory')
    for ax, what in ((ax_t, 'planning time (s)'), (ax_m, 'peak memory (MiB)')):
        ax.set_yscale('log')
        ax.set_xlabel('targets M')
        ax.set_ylabel(what)
        ax.grid(True, which='both', lw=0.3)
        ax.legend(fontsize=8)
    ax_m.set_ylim(50, 1e5)
    save_figure(fig, args.out)
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
