"""
`activeloc bench solver`: states, seconds and peak memory of the solves over M targets.

Each M runs in a fresh process so that its peak RSS is its own; timings exclude process
start-up and imports (they are the `total_seconds` of the precompute itself).
"""

from concurrent.futures import ProcessPoolExecutor
import json
import multiprocessing
from pathlib import Path
import statistics
import sys
from typing import List

from activeloc_ros.mission.scenarios import make_hex_mission
from activeloc_ros.offline import peak_rss_mb
from activeloc_ros.solver.precompute import precompute


def _measure(m: int) -> dict:
    mission = make_hex_mission(m)
    policy = precompute(mission)
    s = policy.stats
    return {
        'M': m,
        'local_states': s['local']['states'],
        'local_seconds': s['local']['seconds'],
        'global_states': s['global']['states'],
        'global_seconds': s['global']['seconds'],
        'global_iterations': s['global']['iterations'],
        'K': max(s['local']['K']),
        'total_seconds': s['total_seconds'],
        'peak_rss_mb': peak_rss_mb(),
    }


def run(ms: List[int], repeats: int = 1) -> List[dict]:
    """Measure each M `repeats` times (fresh process each) and keep the median run."""
    ctx = multiprocessing.get_context('spawn')
    rows = []
    for m in ms:
        runs = []
        for _ in range(repeats):
            with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                runs.append(pool.submit(_measure, m).result())
        runs.sort(key=lambda r: r['total_seconds'])
        row = dict(runs[len(runs) // 2])
        row['repeats'] = repeats
        row['total_seconds_all'] = [r['total_seconds'] for r in runs]
        row['median_total_seconds'] = statistics.median(row['total_seconds_all'])
        rows.append(row)
        print(format_row(row), file=sys.stderr, flush=True)
    return rows


HEADER = ('|  M | local states | local s | global states | global s | sweeps | '
          'total s (median) | peak MiB |\n'
          '|---:|---:|---:|---:|---:|---:|---:|---:|')


def format_row(r: dict) -> str:
    """Return one markdown table row."""
    return (f"| {r['M']:2d} | {r['local_states']:,} | {r['local_seconds']:.3f} | "
            f"{r['global_states']:,} | {r['global_seconds']:.3f} | {r['global_iterations']} | "
            f"{r['median_total_seconds']:.3f} | {r['peak_rss_mb']:.0f} |")


def main(ms: List[int], repeats: int, out: Path) -> int:
    """Run the benchmark, print a markdown table and write JSON to `out`."""
    rows = run(ms, repeats)
    table = '\n'.join([HEADER] + [format_row(r) for r in rows])
    print(table)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({'rows': rows}, indent=2) + '\n')
    print(f'wrote {out}', file=sys.stderr)
    return 0
