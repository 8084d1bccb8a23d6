"""
Memory of the exact global DP, estimated before it is solved, and memory sizes as text.

The exact global DP (:func:`~activeloc_ros.solver.global_dp.solve_global`) holds its values
(float64) and policy (int8) over all S = 2^M M E (K + 1) states: 9 bytes a state. Beside
them it allocates the transition tables (a few arrays of M E (K + 1) M entries, and in free
space the (M E (K + 1), M E) distances on the way) and, per target of a popcount level, the
switch options of that target's visitation vectors: with nb vectors, the gathered k = 0
values (nb, M E) and the switch values (nb, E, K + 1, M) in float64, with the best action
and value, the values before the sweep (closed targets) and the backward pass's outputs.
nb is largest at the middle level, C(M - 1, floor((M - 1) / 2)), and up to `workers`
targets are in flight at once. :func:`global_dp_bytes` counts these arrays one by one
(``test/test_memory_estimate.py`` checks the total against tracemalloc's peak of real
solves); it is an upper bound that assumes every worker at its peak at the same moment.
"""

from dataclasses import dataclass
from math import comb
import os
import re
from typing import Dict, Optional

F8 = 8
I8 = 8  # numpy's default integer (argmin, argmax, index arithmetic)
I1 = 1  # the policy's int8
SMALL_MARGIN = 0.01

_UNITS = {
    '': 1, 'b': 1,
    'k': 1000, 'kb': 1000, 'm': 1000 ** 2, 'mb': 1000 ** 2, 'g': 1000 ** 3, 'gb': 1000 ** 3,
    't': 1000 ** 4, 'tb': 1000 ** 4,
    'kib': 1024, 'mib': 1024 ** 2, 'gib': 1024 ** 3, 'tib': 1024 ** 4,
}
_SIZE_RE = re.compile(r'^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*([A-Za-z]*)\s*$')


def parse_size(text) -> int:
    """
    Return the bytes of a memory size such as '4GB', '512MB', '1.5 GiB' or '2000000'.

    Units (case-insensitive): B, KB, MB, GB, TB (powers of 1000; K, M, G, T alike) and
    KiB, MiB, GiB, TiB (powers of 1024); no unit: bytes.

    :raises ValueError: naming the text, for anything else or a size below one byte.
    """
    if not isinstance(text, str):
        raise ValueError(f'memory size must be text such as 4GB or 512MB, got {text!r}')
    match = _SIZE_RE.match(text)
    unit = match.group(2).lower() if match else None
    if match is None or unit not in _UNITS:
        raise ValueError(f'memory size {text!r}: expected a number and a unit, e.g. 4GB, '
                         '512MB, 1.5GiB (B, KB, MB, GB, TB, KiB, MiB, GiB, TiB)')
    size = int(float(match.group(1)) * _UNITS[unit])
    if size < 1:
        raise ValueError(f'memory size {text!r} is below one byte')
    return size


def format_size(n_bytes: float) -> str:
    """Return a size in the largest binary unit that keeps it >= 1, e.g. '1.30 GiB'."""
    value = float(n_bytes)
    for unit in ('B', 'KiB', 'MiB', 'GiB'):
        if abs(value) < 1024.0:
            return f'{value:.0f} B' if unit == 'B' else f'{value:.2f} {unit}'
        value /= 1024.0
    return f'{value:.2f} TiB'


def physical_memory_bytes() -> int:
    """Return this machine's physical memory (bytes), from sysconf."""
    return int(os.sysconf('SC_PAGE_SIZE')) * int(os.sysconf('SC_PHYS_PAGES'))


def default_workers() -> int:
    """Return the threads solve_global uses by default (up to 4, by cores)."""
    return min(4, os.cpu_count() or 1)


@dataclass(frozen=True)
class GlobalMemory:
    """Bytes of the exact global DP: `arrays` by name, their `peak` and the state count."""

    states: int
    arrays: Dict[str, int]
    peak: int


def global_dp_bytes(m: int, n_entries: int, n_steps: int, workers: Optional[int] = None,
                    obstacles: bool = False) -> GlobalMemory:
    """
    Return the bytes solve_global allocates for M targets, E entries and K + 1 steps.

    :param n_steps: K + 1, the length of the padded trajectories.
    :param workers: threads sharing a level (solve_global's default when None).
    :param obstacles: switch lengths given (no straight-line distance table on the way).
    """
    for name, value in (('m', m), ('n_entries', n_entries), ('n_steps', n_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f'{name} must be an int >= 1, got {value!r}')
    workers = default_workers() if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f'workers must be an int >= 1, got {workers!r}')
    e, k1 = n_entries, n_steps
    states = (1 << m) * m * e * k1
    row = m * e * k1  # (M, E, K + 1)
    pair = row * m  # (M, E, K + 1, M)
    arrays = {
        'value': states * F8,
        'policy': states * I1,
        # rewards open / closed, the switch entry and its distance, the flat switch index,
        # the switch rewards (kept), and while they are made: the step lengths, the gains,
        # and one more switch reward table (-rho d before np.where)
        'tables': 2 * row * F8 + pair * (I8 + F8 + I8 + F8),
        'tables_transient': 2 * row * F8 + pair * F8,
    }
    # Free space: (M E (K + 1), M E, 2) differences, their squares and the distances.
    distances = 0 if obstacles else row * m * e * (2 * F8 + 2 * F8 + F8)
    nb = comb(m - 1, (m - 1) // 2)  # the most vectors of one target at one level
    # A closed target's sweep: the values before it (nb, E, K + 1) and the gathered k = 0
    # values (nb, M E); then the switch values (nb, E, K + 1, M), which argmax copies once
    # more while it finds the best action (nb, E, K + 1); after it, the best value and the
    # action index + 1 beside the switch values. The backward pass needs less (its outputs,
    # f8 and i1, beside the switch value and action).
    before, gathered = e * k1 * F8, m * e * F8
    q, small = e * k1 * m * F8, e * k1 * F8
    per_target = nb * (before + gathered + max(2 * q + small, q + 3 * small))
    # The level's vectors (int64), the mask of a target's bit, and a target's own vectors
    # and their switch destinations (int64).
    per_level = comb(m, m // 2) * (I8 + 1) + 2 * nb * I8
    arrays['level_scratch'] = min(workers, m) * per_target + per_level
    arrays['distances_transient'] = distances
    kept = arrays['tables']
    peak = max(kept + arrays['tables_transient'] + distances,
               arrays['value'] + arrays['policy'] + kept + arrays['level_scratch'])
    # Small temporaries not counted above (the backward pass's per-step rows, index arrays
    # of take_along_axis): measured well below 1 % of the peak.
    peak = int(peak * (1.0 + SMALL_MARGIN))
    return GlobalMemory(states=states, arrays=arrays, peak=peak)


class MemoryBudgetError(ValueError):
    """An exact global DP whose estimated memory exceeds the budget (or ran out of it)."""


def limit_bytes() -> int:
    """
    Return the memory this process may use: physical memory, or less under a limit.

    The least of physical memory, the cgroup's limit (v2 ``memory.max``, v1
    ``memory.limit_in_bytes``) and the soft RLIMIT_AS / RLIMIT_DATA (``ulimit -v`` / ``-d``).
    """
    import resource
    limits = [physical_memory_bytes()]
    for path in ('/sys/fs/cgroup/memory.max', '/sys/fs/cgroup/memory/memory.limit_in_bytes'):
        try:
            with open(path, encoding='ascii') as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit():
            limits.append(int(text))
    for which in (resource.RLIMIT_AS, resource.RLIMIT_DATA):
        soft, _ = resource.getrlimit(which)
        if soft != resource.RLIM_INFINITY and soft > 0:
            limits.append(int(soft))
    return min(limits)


def current_rss_bytes() -> int:
    """Return this process's resident memory now (bytes; /proc/self/statm), 0 if unknown."""
    try:
        with open('/proc/self/statm', encoding='ascii') as fh:
            pages = int(fh.read().split()[1])
    except (OSError, ValueError, IndexError):
        return 0
    return pages * int(os.sysconf('SC_PAGE_SIZE'))


def budget_bytes(max_memory=None) -> int:
    """
    Return the memory budget in bytes: `max_memory` as bytes (int) or text ('4GB'), or None.

    None: half of :func:`limit_bytes` (physical memory unless a cgroup or ulimit says less).

    :raises ValueError: naming the value, for anything that is not a size of at least 1 B.
    """
    if max_memory is None:
        return limit_bytes() // 2
    if isinstance(max_memory, str):
        return parse_size(max_memory)
    if isinstance(max_memory, bool) or not isinstance(max_memory, int) or max_memory < 1:
        raise ValueError(f'max_memory must be a size such as 4GB or a number of bytes >= 1, '
                         f'got {max_memory!r}')
    return int(max_memory)
