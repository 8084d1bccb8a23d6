"""
`activeloc bench solver`: states, seconds, peak memory and global mode of the solves over M.

Each M runs in a fresh process so that its peak RSS is its own; timings exclude process
start-up and imports (they are the `total_seconds` of the precompute itself). Missions are
hexagonal lattices (``make_hex_mission(M)``) or random layouts (``random_layout_mission(M,
seed=0)``), solved with the global mode asked for (``auto``: exact within the memory
budget, approximate beyond it); each row says which mode ran and the exact DP's estimated
memory, so a row that ran approx shows what exact would have needed.
"""

from concurrent.futures import ProcessPoolExecutor
import json
import multiprocessing
from pathlib import Path
import statistics
import sys
from typing import List, Optional

from activeloc_ros.mission.layouts import random_layout_mission
from activeloc_ros.mission.scenarios import make_hex_mission
from activeloc_ros.offline import peak_rss_mb
from activeloc_ros.solver.precompute import precompute

LAYOUTS = ('hex', 'random')


def bench_mission(m: int, layout: str = 'hex'):
    """Return the benchmark's mission of M targets: a hex lattice or random layout seed 0."""
    if layout not in LAYOUTS:
        raise ValueError(f'layout must be one of {", ".join(LAYOUTS)}, got {layout!r}')
    return make_hex_mission(m) if layout == 'hex' else random_layout_mission(m, 0)


def _measure(m: int, layout: str = 'hex', global_mode: str = 'auto',
             max_memory: Optional[int] = None, window: Optional[int] = None) -> dict:
    mission = bench_mission(m, layout)
    policy = precompute(mission, global_mode=global_mode, max_memory=max_memory,
                        window=window)
    s = policy.stats
    return {
        'M': m,
        'layout': layout,
        'mode': s['global']['mode'],
        'window': s['global']['window'],
        'local_states': s['local']['states'],
        'local_seconds': s['local']['seconds'],
        'global_states': s['global']['states'],
        'global_seconds': s['global']['seconds'],
        'global_iterations': s['global']['iterations'],
        'exact_states': s['memory']['states'],
        'exact_estimate_mb': s['memory']['exact_bytes'] / 2 ** 20,
        'budget_mb': s['memory']['budget_bytes'] / 2 ** 20,
        'K': max(s['local']['K']),
        'total_seconds': s['total_seconds'],
        'peak_rss_mb': peak_rss_mb(),
    }


def run(ms: List[int], repeats: int = 1, layout: str = 'hex', global_mode: str = 'auto',
        max_memory: Optional[int] = None, window: Optional[int] = None) -> List[dict]:
    """Measure each M `repeats` times (fresh process each) and keep the median run."""
    ctx = multiprocessing.get_context('spawn')
    rows = []
    for m in ms:
        runs = []
        for _ in range(repeats):
            with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                runs.append(pool.submit(_measure, m, layout, global_mode, max_memory,
                                        window).result())
        runs.sort(key=lambda r: r['total_seconds'])
        row = dict(runs[len(runs) // 2])
        row['repeats'] = repeats
        row['total_seconds_all'] = [r['total_seconds'] for r in runs]
        row['median_total_seconds'] = statistics.median(row['total_seconds_all'])
        rows.append(row)
        print(format_row(row), file=sys.stderr, flush=True)
    return rows


HEADER = ('|  M | mode | local states | local s | global states | global s | sweeps | '
          'total s (median) | peak MiB | exact states | exact estimate MiB |\n'
          '|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|')


def _count(x: float) -> str:
    """Return a count with thousands separators, or in e-notation beyond 10^12."""
    return f'{x:,.0f}' if x < 1e12 else f'{x:.2e}'


def format_row(r: dict) -> str:
    """Return one markdown table row."""
    mode = r['mode'] if r['mode'] == 'exact' else f"approx W={r['window']}"
    return (f"| {r['M']:2d} | {mode} | {r['local_states']:,} | {r['local_seconds']:.3f} | "
            f"{r['global_states']:,} | {r['global_seconds']:.3f} | {r['global_iterations']} | "
            f"{r['median_total_seconds']:.3f} | {r['peak_rss_mb']:.0f} | "
            f"{_count(r['exact_states'])} | {_count(r['exact_estimate_mb'])} |")


def main(ms: List[int], repeats: int, out: Path, layout: str = 'hex',
         global_mode: str = 'auto', max_memory: Optional[int] = None,
         window: Optional[int] = None) -> int:
    """Run the benchmark, print a markdown table and write JSON to `out`."""
    rows = run(ms, repeats, layout, global_mode, max_memory, window)
    table = '\n'.join([HEADER] + [format_row(r) for r in rows])
    print(table)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({'rows': rows}, indent=2) + '\n')
    print(f'wrote {out}', file=sys.stderr)
    return 0
