"""
Offline planning commands: `activeloc precompute` and the policy cache used by `sim`.

Progress bars (tqdm, on stderr) appear only for stages that last longer than a second,
so `--json` output on stdout stays exactly one JSON object.
"""

import json
import os
from pathlib import Path
import resource
import sys
import time

from activeloc_ros.mission.config import load_mission, MissionError
from activeloc_ros.mission.model import Mission
from activeloc_ros.solver.memory import format_size, MemoryBudgetError
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.policy_file import load_policy, PolicyFileError, save_policy
from activeloc_ros.solver.precompute import precompute


def peak_rss_mb() -> float:
    """Return this process's peak resident set size in MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class StageProgress:
    """tqdm bars per stage, shown only once a stage has run for `delay` seconds."""

    def __init__(self, enabled: bool = True, delay: float = 1.0):
        self.enabled = enabled
        self.delay = delay
        self.bars = {}

    def __call__(self, stage: str, fraction: float) -> None:
        """Update the bar of `stage` to `fraction` in [0, 1]."""
        if not self.enabled:
            return
        from tqdm import tqdm
        bar = self.bars.get(stage)
        if bar is None:
            bar = tqdm(total=1000, desc=f'{stage} DP', unit='‰', delay=self.delay,
                       leave=False, file=sys.stderr, bar_format='{desc}: {percentage:3.0f}%'
                       '|{bar}| [{elapsed}<{remaining}]')
            self.bars[stage] = bar
        target = int(round(1000 * min(max(fraction, 0.0), 1.0)))
        bar.update(target - bar.n)  # update() honours `delay`; refresh() would not
        if target >= 1000:
            bar.close()

    def close(self) -> None:
        """Close every bar still open."""
        for bar in self.bars.values():
            bar.close()


def summary_dict(policy: Policy) -> dict:
    """Return the precompute statistics with the peak memory added (JSON-ready)."""
    stats = json.loads(json.dumps(policy.stats))
    stats['mission'] = policy.mission.name
    stats['mission_sha256'] = policy.mission.sha256
    stats['peak_rss_mb'] = round(peak_rss_mb(), 1)
    return stats


def human_summary(stats: dict, out: Path) -> str:
    """Return a short human-readable report of a precompute run."""
    loc, glo, mem = stats['local'], stats['global'], stats['memory']
    k = sorted(set(loc['K']))
    if glo['mode'] == 'exact':
        how = 'exact'
    else:
        how = (f"approx (first window of {glo['window']} targets"
               f"{' + the tail' if glo['tail'] else ''}; re-solved online at each switch)")
    return '\n'.join([
        f"mission {stats['mission']} ({stats['targets']} targets), "
        f"sha256 {stats['mission_sha256'][:12]}...",
        f"local DP : {loc['problems']} problem(s), {loc['views']} views x "
        f"{loc['covariances']} covariances = {loc['states']:,} states, "
        f"{loc['iterations']} sweeps, {loc['seconds']:.3f} s, K = {k}",
        f"global DP: {how}: {glo['states']:,} states x {glo['actions']} actions, "
        f"{glo['iterations']} sweeps, {glo['seconds']:.3f} s",
        f"exact global DP: {mem['states']:,} states, estimated "
        f"{format_size(mem['exact_bytes'])} against a budget of "
        f"{format_size(mem['budget_bytes'])}",
        f"value at start {stats['value_at_start']:.6g}; total {stats['total_seconds']:.3f} s; "
        f"peak RSS {stats['peak_rss_mb']:.0f} MiB",
        f'policy written to {out}',
    ])


def run_precompute(mission_arg, out, as_json: bool = False, global_mode: str = 'auto',
                   max_memory=None, window=None) -> int:
    """
    Solve a mission and write its policy file; print a summary or one JSON object.

    :param global_mode, max_memory, window: those of :func:`precompute`.
    :raises MissionError: an exact solve over the memory budget (its estimate and the
        budget), or a bad option.
    """
    mission = load_mission(mission_arg)
    progress = StageProgress(enabled=True)
    try:
        policy = precompute(mission, progress=progress, global_mode=global_mode,
                            max_memory=max_memory, window=window)
    except MemoryBudgetError as exc:
        raise MissionError(mission.source, '--global', str(exc)) from None
    finally:
        progress.close()
    path = save_policy(policy, out)
    stats = summary_dict(policy)
    stats['policy_file'] = str(path)
    if as_json:
        sys.stdout.write(json.dumps(stats, sort_keys=True) + '\n')
    else:
        print(human_summary(stats, path))
    return 0


def cache_dir() -> Path:
    """Return the policy cache folder ($XDG_CACHE_HOME/activeloc_ros or ~/.cache/...)."""
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'activeloc_ros'


def cached_policy(mission: Mission, log=print) -> Policy:
    """
    Return the cached policy for this exact mission (by sha256), solving it if needed.

    Solved with precompute's defaults: the exact global DP when it fits in half of this
    machine's memory, the approximate planner beyond it.
    """
    path = cache_dir() / f'{mission.name}-{mission.sha256[:16]}.npz'
    if path.exists():
        try:
            return load_policy(path, expected=mission)
        except PolicyFileError as exc:
            log(f'ignoring unusable cached policy: {exc}')
    t0 = time.perf_counter()
    policy = precompute(mission, progress=StageProgress())
    try:
        save_policy(policy, path)
    except OSError as exc:
        log(f'could not cache the policy at {path}: {exc}')
    log(f'precomputed {mission.name} ({policy.stats["global"]["mode"]} global planner) in '
        f'{time.perf_counter() - t0:.2f} s')
    return policy
