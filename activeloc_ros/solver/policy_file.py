"""
Policy files: one .npz, written atomically, read without pickle and validated whole.

The file carries `format_version`, the mission's canonical YAML (`mission_yaml`) and its
sha256 (`mission_sha256`) beside the arrays of :class:`~activeloc_ros.solver.precompute.Policy`.
Loading checks every array's dtype, shape, finiteness and index ranges against the mission
embedded in the file, and, when the caller passes the mission it expects, the hash.
"""

import hashlib
import io
from pathlib import Path
import zipfile

from activeloc_ros.mission.config import load_mission_text
from activeloc_ros.mission.model import Mission
from activeloc_ros.persistence import atomic_write
from activeloc_ros.solver.policy import Policy
from activeloc_ros.solver.window_dp import MAX_WINDOW
import numpy as np

FORMAT_VERSION = 2
"""Version 2 added the global planner's mode and window (`global_mode`, `window_size`,
`window_targets`, `tail_target`); a version 1 file is an exact policy and still loads."""
READABLE_VERSIONS = (1, 2)

GLOBAL_MODES = ('exact', 'approx')

# name: (dtype kind, shape spec); shape letters are resolved from the mission/arrays:
# G local problems, V views, C covariances, E entries, M targets, K1 = K + 1; the global
# DP's window: WT targets (window_targets), WD = WT + 1 with a tail (tail_target >= 0),
# else WT, S = 2^WD (exact: WT = WD = M).
SCHEMA = {
    'views': ('f', ('G', 'V', 2)),
    'covariances': ('f', ('G', 'C', 2, 2)),
    'local_beta': ('f', ('G',)),
    'local_value': ('f', ('G', 'V', 'C')),
    'local_policy': ('i', ('G', 'V', 'C')),
    'local_next_cov': ('i', ('G', 'C', 'V')),
    'entry_views': ('i', ('E',)),
    'target_local': ('i', ('M',)),
    'target_centers': ('f', ('M', 2)),
    'entry_cov': ('i', ('M',)),
    'trajectory_view': ('i', ('M', 'E', 'K1')),
    'trajectory_cov': ('i', ('M', 'E', 'K1')),
    'trajectory_steps': ('i', ('M', 'E')),
    'global_value': ('f', ('S', 'WD', 'E', 'K1')),
    'global_policy': ('i', ('S', 'WD', 'E', 'K1')),
    'value_at_start': ('f', ()),
    'start_target': ('i', ()),
    'start_entry': ('i', ()),
    'window_size': ('i', ()),
    'window_targets': ('i', ('WT',)),
    'tail_target': ('i', ()),
}

# Integer arrays and the exclusive upper bound of their values.
RANGES = {
    'local_policy': 'V',
    'local_next_cov': 'C',
    'entry_views': 'V',
    'target_local': 'G',
    'entry_cov': 'C',
    'trajectory_view': 'V',
    'trajectory_cov': 'C',
    'trajectory_steps': 'K1',
    'global_policy': 'WD1',
    'start_target': 'M',
    'start_entry': 'E',
    'window_targets': 'M',
}


class PolicyFileError(ValueError):
    """A policy file that is missing, corrupt, or does not match the expected mission."""


def save_policy(policy: Policy, path) -> Path:
    """
    Write a policy atomically (:func:`activeloc_ros.persistence.atomic_write`).

    :return: the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(policy.arrays)
    payload.setdefault('global_mode', np.array('exact'))
    payload['format_version'] = np.array(FORMAT_VERSION, dtype=np.int64)
    payload['mission_yaml'] = np.array(policy.mission.canonical_yaml)
    payload['mission_sha256'] = np.array(policy.mission.sha256)
    return atomic_write(path, lambda fh: np.savez(fh, **payload))


def _read_npz(path: Path) -> dict:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise PolicyFileError(f'{path}: policy file not found') from None
    except OSError as exc:
        raise PolicyFileError(f'{path}: cannot read policy file: {exc.strerror}') from None
    if not data:
        raise PolicyFileError(f'{path}: policy file is empty')
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise PolicyFileError(f'{path}: not an .npz policy file (not a zip archive; '
                              'truncated or corrupt?)')
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            return {name: npz[name] for name in npz.files}
    except ValueError as exc:
        if 'pickle' in str(exc):
            raise PolicyFileError(f'{path}: contains object (pickled) arrays, which are '
                                  'refused') from None
        raise PolicyFileError(f'{path}: corrupt array data: {exc}') from None
    except (OSError, zipfile.BadZipFile, EOFError, KeyError, NotImplementedError,
            RuntimeError) as exc:  # zipfile: unsupported method or version, encrypted
        raise PolicyFileError(f'{path}: corrupt policy file: {exc}') from None


def _text(path, arrays, name) -> str:
    arr = arrays.get(name)
    if arr is None:
        raise PolicyFileError(f'{path}: missing entry {name!r}')
    if arr.shape != () or arr.dtype.kind != 'U':
        raise PolicyFileError(f'{path}: {name} must be a text scalar, got dtype {arr.dtype} '
                              f'shape {arr.shape}')
    return str(arr[()])


def load_policy(path, expected: Mission = None) -> Policy:
    """
    Load and validate a policy file.

    :param expected: the mission the caller is about to run; its sha256 must match the
        file's. Without it the file's own embedded mission is used.
    :raises PolicyFileError: naming the file and what is wrong.
    """
    path = Path(path)
    arrays = _read_npz(path)
    version = arrays.pop('format_version', None)
    if version is None:
        raise PolicyFileError(f'{path}: missing entry format_version')
    if version.shape != () or version.dtype.kind not in 'iu':
        raise PolicyFileError(f'{path}: format_version must be an integer scalar')
    if int(version) not in READABLE_VERSIONS:
        raise PolicyFileError(f'{path}: format_version is {int(version)}, this build reads '
                              f'versions {", ".join(map(str, READABLE_VERSIONS))}; re-run '
                              'activeloc precompute')
    text = _text(path, arrays, 'mission_yaml')
    sha = _text(path, arrays, 'mission_sha256')
    arrays.pop('mission_yaml')
    arrays.pop('mission_sha256')
    if int(version) == 1:
        mode = 'exact'
        for name in ('global_mode',) + V2_ARRAYS:
            if name in arrays:
                raise PolicyFileError(f'{path}: unexpected arrays [{name!r}] in a version 1 '
                                      'file')
    else:
        mode = _text(path, arrays, 'global_mode')
        arrays.pop('global_mode')
    if hashlib.sha256(text.encode('utf-8')).hexdigest() != sha:
        raise PolicyFileError(f'{path}: embedded mission does not match its sha256 '
                              '(file edited or corrupt)')
    if expected is not None and expected.sha256 != sha:
        raise PolicyFileError(
            f'{path}: policy was computed for mission sha256 {sha[:12]}..., but the mission '
            f'{expected.name!r} ({expected.source}) has sha256 {expected.sha256[:12]}...; '
            're-run activeloc precompute')
    try:
        # A map is pinned by its sha256 in the text; its files need not be beside the policy.
        mission = load_mission_text(text, source=f'{path} (embedded mission)',
                                    base_dir=str(path.parent))
    except ValueError as exc:
        raise PolicyFileError(f'{path}: embedded mission is invalid: {exc}') from None
    if int(version) == 1:  # an exact policy: its window is every target
        m = mission.n_targets
        arrays.update(window_size=np.array(m, dtype=np.int64),
                      window_targets=np.arange(m, dtype=np.int64),
                      tail_target=np.array(-1, dtype=np.int64))
    arrays['global_mode'] = np.array(mode)
    validate_arrays(arrays, mission, str(path))
    return Policy(mission=expected or mission, arrays=arrays)


V2_ARRAYS = ('window_size', 'window_targets', 'tail_target')


def validate_arrays(arrays: dict, mission: Mission, where: str = 'policy') -> None:
    """
    Check names, dtypes, shapes, finiteness and index ranges; raise PolicyFileError.

    `arrays` holds ``global_mode`` (a text scalar) beside the arrays of SCHEMA.
    """
    arrays = dict(arrays)
    mode = arrays.pop('global_mode', None)
    if mode is None:
        raise PolicyFileError(f"{where}: missing arrays ['global_mode']")
    if mode.shape != () or mode.dtype.kind != 'U' or str(mode[()]) not in GLOBAL_MODES:
        raise PolicyFileError(f'{where}: global_mode must be one of {", ".join(GLOBAL_MODES)},'
                              f' got {mode!r}')
    mode = str(mode[()])
    missing = sorted(set(SCHEMA) - set(arrays))
    if missing:
        raise PolicyFileError(f'{where}: missing arrays {missing}')
    unknown = sorted(set(arrays) - set(SCHEMA))
    if unknown:
        raise PolicyFileError(f'{where}: unexpected arrays {unknown}')
    m = mission.n_targets
    grid = mission.grid
    views = arrays['views']
    targets, tail = arrays['window_targets'], arrays['tail_target']
    n_window = targets.shape[0] if targets.ndim == 1 else -1
    n_dp = n_window + (1 if tail.shape == () and tail.dtype.kind in 'iu' and int(tail) >= 0
                       else 0)
    dims = {
        'M': m, 'WT': n_window, 'WD': n_dp, 'WD1': n_dp + 1,
        'S': 1 << n_dp if n_dp >= 0 else -1,
        'V': grid.n_views, 'E': grid.bearings, 'C': mission.cov_space.size,
        'G': views.shape[0] if views.ndim == 3 else -1,
        'K1': arrays['trajectory_view'].shape[-1] if arrays['trajectory_view'].ndim == 3
        else -1,
    }
    for name, (kind, spec) in SCHEMA.items():
        arr = arrays[name]
        if arr.dtype.kind not in ('iu' if kind == 'i' else 'f'):
            raise PolicyFileError(f'{where}: {name} has dtype {arr.dtype}, expected '
                                  f'{"integer" if kind == "i" else "float"}')
        shape = tuple(dims[s] if isinstance(s, str) else s for s in spec)
        if arr.shape != shape:
            raise PolicyFileError(f'{where}: {name} has shape {arr.shape}, expected {shape} '
                                  f'for mission {mission.name!r}')
        if kind == 'f' and not np.all(np.isfinite(arr)):
            raise PolicyFileError(f'{where}: {name} contains non-finite values')
    for name, bound in RANGES.items():
        arr = arrays[name]
        hi = dims[bound]
        if arr.size and (arr.min() < 0 or arr.max() >= hi):
            raise PolicyFileError(f'{where}: {name} has values in [{arr.min()}, {arr.max()}],'
                                  f' outside [0, {hi - 1}]')
    if dims['G'] < 1 or dims['K1'] < 1:
        raise PolicyFileError(f'{where}: empty local problems or trajectories')
    _check_window(arrays, mode, m, where)


def _check_window(arrays: dict, mode: str, m: int, where: str) -> None:
    """Check the global DP's window: every target for exact, a valid window for approx."""
    targets = arrays['window_targets']
    tail = int(arrays['tail_target'])
    size = int(arrays['window_size'])
    if mode == 'exact':
        if size != m or not np.array_equal(targets, np.arange(m)) or tail != -1:
            raise PolicyFileError(f"{where}: an exact policy's window must be every target "
                                  f'(window_size {m}, window_targets 0..{m - 1}, tail_target '
                                  '-1)')
        return
    if not 1 <= size <= MAX_WINDOW:
        raise PolicyFileError(f'{where}: window_size is {size}, outside [1, {MAX_WINDOW}]')
    if targets.size < 1 or targets.size > size or np.any(np.diff(targets) <= 0):
        raise PolicyFileError(f'{where}: window_targets must be 1..{size} distinct targets in '
                              'increasing order')
    if not -1 <= tail < m or tail in targets.tolist():
        raise PolicyFileError(f'{where}: tail_target {tail} must be -1 or a target outside '
                              'the window')
