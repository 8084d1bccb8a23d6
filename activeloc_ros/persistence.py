"""
Crash-safe state files: what a node has fused or finished survives a SIGKILL.

A state file is one JSON document::

    {"format": "activeloc_ros state", "version": 1, "kind": "kf" | "planner" | ...,
     "mission_sha256": "<64 hex>", "payload_sha256": "<64 hex>", "payload": {...}}

`payload` is a JSON tree: objects, lists, strings, booleans, null, integers and finite
floats (written with ``repr``, so they read back bit for bit). Numpy arrays are stored as
``{"array": "float64" | "int64", "shape": [...], "base64": "<raw little-endian bytes>"}``,
which is exact, half the size and about 15 times faster to write than lists of ``repr``
numbers (measured on the samples of a hex10 kf state, 10 beliefs of 1000: 1.4 ms against
23 ms). NaN and infinity are refused on both
sides. `payload_sha256` is the sha256 of the payload's canonical JSON (sorted keys, no
spaces), so a file edited or damaged inside a base64 string is refused as well.

:func:`write_state` writes atomically: a temporary file in the same folder, written,
flushed and fsynced, renamed over the target with ``os.replace`` and the folder fsynced,
so at every moment the target is either the previous complete state or the new one.
:func:`read_state` checks everything (JSON, format, version, kind, the mission's sha256,
the payload hash, then the payload itself through the caller's `restore`) and raises
:class:`StateFileError` naming the file and what is wrong; a missing file is None (start
fresh). Temporary files left by a killed writer are never read, and read_state deletes them.

Payload layouts (the objects' own ``state()`` methods define the inner trees):

* ``kf``: ``{"targets": [{"name": str, "belief": TargetBelief.state(), "counters":
  {str: int}}, ...]}`` in the mission's target order (:func:`kf_payload`,
  :func:`restore_kf`).
* ``planner``: ``{"planner": Planner.state(), "node": {...}}``, `node` free for the planner
  node's own JSON fields (:func:`planner_payload`, :func:`restore_planner`).

Validation of a payload goes through :class:`StateReader`, which names the offending field
by its path (``kf.targets[3].belief.samples.x: shape (999, 2), expected (1000, 2)``). This
module imports nothing else of the package, so every layer may use it.
"""

import base64
import binascii
import hashlib
import json
import math
import os
from pathlib import Path
import tempfile
from typing import (
    Any, BinaryIO, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple,
)

import numpy as np

FORMAT = 'activeloc_ros state'
VERSION = 1
MAX_STATE_BYTES = 256 * 1024 * 1024
"""A state file larger than this is refused unread (a hex10 kf state is about 1 MB)."""

_DTYPES = {'float64': np.dtype('<f8'), 'int64': np.dtype('<i8')}
_SHA256_HEX = frozenset('0123456789abcdef')
_TEMP_SUFFIX = '.tmp'


class StateError(ValueError):
    """A state payload that is malformed, or does not fit the object it would restore."""


class StateFileError(StateError):
    """A state file that is unreadable, corrupt, foreign, or holds an invalid payload."""


# --- JSON encoding -----------------------------------------------------------------------
def to_json(value, where: str = 'state') -> Any:
    """
    Return `value` as a JSON tree that reads back exactly.

    Numpy float and integer arrays become base64 array objects (module docstring), numpy
    scalars plain numbers, tuples lists; dicts need string keys. Raises StateError naming
    the path of a NaN/infinite number or of a value JSON cannot hold.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        if not math.isfinite(number):
            raise StateError(f'{where}: non-finite number {number!r} cannot be stored')
        return number
    if isinstance(value, np.ndarray):
        return encode_array(value, where)
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise StateError(f'{where}: key {key!r} is not a string')
            out[key] = to_json(item, f'{where}.{key}')
        return out
    if isinstance(value, (list, tuple)):
        return [to_json(item, f'{where}[{k}]') for k, item in enumerate(value)]
    raise StateError(f'{where}: a {type(value).__name__} cannot be stored in a state file')


def encode_array(array, where: str = 'array') -> dict:
    """
    Return the JSON object of a float or integer array: dtype, shape, base64 of its bytes.

    Floats are stored as float64, integers as int64, little-endian, C order. Raises
    StateError for non-finite floats or another dtype.
    """
    arr = np.asarray(array)
    if arr.dtype.kind == 'f':
        name = 'float64'
        if not np.all(np.isfinite(arr)):
            raise StateError(f'{where}: non-finite values cannot be stored')
    elif arr.dtype.kind in 'iu' or arr.dtype.kind == 'b':
        name = 'int64'
    else:
        raise StateError(f'{where}: arrays of dtype {arr.dtype} cannot be stored')
    data = np.ascontiguousarray(arr, dtype=_DTYPES[name]).tobytes()
    return {'array': name, 'shape': list(arr.shape),
            'base64': base64.b64encode(data).decode('ascii')}


def decode_array(obj, where: str = 'array', shape: Optional[Sequence[Optional[int]]] = None,
                 dtype: str = 'float64') -> np.ndarray:
    """
    Return the array (a fresh, writable, C-ordered copy) of a JSON array object.

    :param shape: the expected shape; None entries accept any length on that axis.
    :param dtype: 'float64' (every value must be finite) or 'int64'.
    :raises StateError: naming `where` and what is wrong.
    """
    if not isinstance(obj, dict) or set(obj) != {'array', 'shape', 'base64'}:
        raise StateError(f'{where}: expected an array object with keys array, shape and '
                         f'base64, got {_describe(obj)}')
    if obj['array'] != dtype:
        raise StateError(f'{where}: array of {obj["array"]!r}, expected {dtype!r}')
    dims = obj['shape']
    if not isinstance(dims, list) or not all(_is_int(d) and d >= 0 for d in dims) \
            or len(dims) > 8:
        raise StateError(f'{where}: shape must be a list of at most 8 non-negative '
                         f'integers, got {dims!r}')
    if shape is not None and (len(dims) != len(shape) or any(
            s is not None and d != s for d, s in zip(dims, shape))):
        want = tuple('N' if s is None else s for s in shape)
        raise StateError(f'{where}: shape {tuple(dims)}, expected {want}'.replace("'", ''))
    if not isinstance(obj['base64'], str):
        raise StateError(f'{where}: base64 must be a string')
    try:
        data = base64.b64decode(obj['base64'].encode('ascii'), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise StateError(f'{where}: base64 data is corrupt') from None
    itemsize = _DTYPES[dtype].itemsize
    count = math.prod(dims)
    if len(data) != count * itemsize:
        raise StateError(f'{where}: {len(data)} bytes of data for shape {tuple(dims)} '
                         f'({count * itemsize} expected)')
    arr = np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(dims).astype(dtype, copy=True)
    if dtype == 'float64' and not np.all(np.isfinite(arr)):
        raise StateError(f'{where}: contains non-finite values')
    return arr


def canonical_json(tree) -> str:
    """Return the canonical JSON text of a tree: sorted keys, no spaces, NaN refused."""
    return json.dumps(tree, sort_keys=True, separators=(',', ':'), allow_nan=False)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _describe(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + '...'


# --- reading a payload -------------------------------------------------------------------
class StateReader:
    """
    Typed, validating access to one JSON object of a payload; errors name the field path.

    :param tree: the JSON object (dict) to read.
    :param where: its path, for error messages (e.g. 'kf.targets[2].belief').
    """

    def __init__(self, tree, where: str = 'state'):
        if not isinstance(tree, dict):
            raise StateError(f'{where}: expected an object, got {_describe(tree)}')
        self.tree = tree
        self.where = where

    def path(self, key: str) -> str:
        """Return the path of field `key`."""
        return f'{self.where}.{key}'

    def raw(self, key: str):
        """Return field `key` as it is; raise StateError if it is missing."""
        if key not in self.tree:
            raise StateError(f'{self.where}: missing field {key!r}')
        return self.tree[key]

    def is_null(self, key: str) -> bool:
        """Return True if field `key` is null (it must be present)."""
        return self.raw(key) is None

    def sub(self, key: str) -> 'StateReader':
        """Return a reader of the object in field `key`."""
        return StateReader(self.raw(key), self.path(key))

    def items(self, key: str, length: Optional[int] = None,
              max_length: Optional[int] = None) -> List[Any]:
        """Return the list in field `key` (of `length` items, or at most `max_length`)."""
        value = self.raw(key)
        if not isinstance(value, list):
            raise StateError(f'{self.path(key)}: expected a list, got {_describe(value)}')
        if length is not None and len(value) != length:
            raise StateError(f'{self.path(key)}: {len(value)} items, expected {length}')
        if max_length is not None and len(value) > max_length:
            raise StateError(f'{self.path(key)}: {len(value)} items, at most {max_length} '
                             f'expected')
        return value

    def readers(self, key: str, length: Optional[int] = None) -> List['StateReader']:
        """Return readers of the objects listed in field `key`."""
        return [StateReader(item, f'{self.path(key)}[{k}]')
                for k, item in enumerate(self.items(key, length))]

    def integer(self, key: str, lo: Optional[int] = None, hi: Optional[int] = None,
                optional: bool = False) -> Optional[int]:
        """Return integer field `key`, lo <= value <= hi (None when optional and null)."""
        value = self.raw(key)
        if value is None and optional:
            return None
        return self.check_int(value, self.path(key), lo, hi)

    @staticmethod
    def check_int(value, where: str, lo: Optional[int] = None,
                  hi: Optional[int] = None) -> int:
        """Return `value` if it is an integer within [lo, hi], else raise StateError."""
        if not _is_int(value):
            raise StateError(f'{where}: expected an integer, got {_describe(value)}')
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise StateError(f'{where}: {value} is outside [{lo}, {hi}]'.replace('None', ''))
        return value

    def number(self, key: str, optional: bool = False) -> Optional[float]:
        """Return the finite number in field `key` (None when optional and null)."""
        value = self.raw(key)
        if value is None and optional:
            return None
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise StateError(f'{self.path(key)}: expected a number, got {_describe(value)}')
        value = float(value)
        if not math.isfinite(value):
            raise StateError(f'{self.path(key)}: non-finite number {value!r}')
        return value

    def flag(self, key: str) -> bool:
        """Return boolean field `key`."""
        value = self.raw(key)
        if not isinstance(value, bool):
            raise StateError(f'{self.path(key)}: expected true or false, got '
                             f'{_describe(value)}')
        return value

    def text(self, key: str, choices: Optional[Iterable[str]] = None,
             optional: bool = False) -> Optional[str]:
        """Return string field `key` (one of `choices` if given)."""
        value = self.raw(key)
        if value is None and optional:
            return None
        if not isinstance(value, str):
            raise StateError(f'{self.path(key)}: expected a string, got {_describe(value)}')
        if choices is not None and value not in tuple(choices):
            raise StateError(f'{self.path(key)}: {value!r} is not one of {tuple(choices)}')
        return value

    def array(self, key: str, shape: Optional[Sequence[Optional[int]]] = None,
              dtype: str = 'float64') -> np.ndarray:
        """Return the array in field `key` (see :func:`decode_array`)."""
        return decode_array(self.raw(key), self.path(key), shape, dtype)

    def numbers(self, key: str, shape: Sequence[int], optional: bool = False):
        """
        Return the nested list of finite numbers in field `key` as a float array of `shape`.

        For small vectors and matrices (an estimate, a covariance), kept readable in the
        file; ``repr`` floats read back exactly. None when optional and null.
        """
        value = self.raw(key)
        if value is None and optional:
            return None
        where = self.path(key)

        def flat(item, depth):
            if depth == len(shape):
                if not isinstance(item, (int, float)) or isinstance(item, bool):
                    raise StateError(f'{where}: expected numbers, got {_describe(item)}')
                return [item]
            if not isinstance(item, list) or len(item) != shape[depth]:
                raise StateError(f'{where}: expected a nested list of shape {tuple(shape)}, '
                                 f'got {_describe(value)}')
            return [x for part in item for x in flat(part, depth + 1)]
        arr = np.array(flat(value, 0), dtype=float).reshape(tuple(shape))
        if not np.all(np.isfinite(arr)):
            raise StateError(f'{where}: contains non-finite values')
        return arr

    def same(self, key: str, expected, what: str = '') -> None:
        """
        Check that field `key` equals what this object is configured with.

        For configuration a state must match (the filter type, the sample count, ...):
        restoring it into a differently configured object would not continue the run.
        """
        value = self.raw(key)
        if isinstance(expected, float) and isinstance(value, (int, float)) \
                and not isinstance(value, bool):
            equal = float(value) == expected
        else:
            equal = type(value) is type(expected) and value == expected
        if not equal:
            raise StateError(f'{self.path(key)}: the state has {_describe(value)}, but '
                             f'{what or "this object"} is configured with '
                             f'{_describe(expected)}')


def rng_state(rng: np.random.Generator) -> dict:
    """Return the JSON tree of a PCG64 Generator's bit_generator state (128-bit ints as hex)."""
    state = rng.bit_generator.state
    if state.get('bit_generator') != 'PCG64':
        raise StateError(f'only PCG64 generators can be stored, got '
                         f'{state.get("bit_generator")!r}')
    return {'bit_generator': 'PCG64', 'state': hex(state['state']['state']),
            'inc': hex(state['state']['inc']), 'has_uint32': int(state['has_uint32']),
            'uinteger': int(state['uinteger'])}


def restore_rng(reader: StateReader, key: str, rng: np.random.Generator) -> Callable[[], None]:
    """
    Validate the Generator state in field `key`; return the function that applies it to rng.

    Validation and the change are separate so that a restore can check every field before
    it changes anything.
    """
    sub = reader.sub(key)
    sub.text('bit_generator', ('PCG64',))
    words = []
    for name in ('state', 'inc'):
        text = sub.text(name)
        try:
            word = int(text, 16)
        except ValueError:
            raise StateError(f'{sub.path(name)}: {text!r} is not a hexadecimal integer') \
                from None
        if not 0 <= word < 1 << 128:
            raise StateError(f'{sub.path(name)}: outside the 128-bit range')
        words.append(word)
    if words[1] % 2 == 0:
        raise StateError(f'{sub.path("inc")}: a PCG64 increment is odd')  # PCG64 keeps it odd
    has_uint32 = sub.integer('has_uint32', 0, 1)
    uinteger = sub.integer('uinteger', 0, (1 << 32) - 1)
    state = {'bit_generator': 'PCG64', 'state': {'state': words[0], 'inc': words[1]},
             'has_uint32': has_uint32, 'uinteger': uinteger}

    def apply() -> None:
        rng.bit_generator.state = state
    return apply


# --- files -------------------------------------------------------------------------------
def _temp_prefix(path: Path) -> str:
    return f'.{path.name}.'


def _fsync_folder(folder: Path) -> None:
    """Make a rename in `folder` durable (where the platform can open folders)."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, 'O_DIRECTORY', 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder; the rename is still atomic
    finally:
        os.close(fd)


def write_state(path, kind: str, mission_sha256: str, payload) -> Path:
    """
    Write a state file atomically (module docstring) and return its path.

    :param kind: what holds the state ('kf', 'planner', ...); read_state checks it.
    :param mission_sha256: the mission's sha256 (``Mission.sha256``).
    :param payload: a tree of dicts, lists, numbers, strings, numpy arrays and scalars
        (converted by :func:`to_json`; already converted trees pass unchanged).
    :raises StateError: for a payload JSON cannot hold exactly (NaN, inf, other objects).
    :raises OSError: if the folder is missing or not writable (the old file is kept).
    """
    path = Path(path)
    _check_header_values(kind, mission_sha256)
    tree = to_json(payload, 'payload')
    text = canonical_json(tree)
    document = {'format': FORMAT, 'version': VERSION, 'kind': kind,
                'mission_sha256': mission_sha256,
                'payload_sha256': hashlib.sha256(text.encode('utf-8')).hexdigest()}
    head = json.dumps(document, sort_keys=True)[:-1]  # the payload goes in last, as is
    data = f'{head}, "payload": {text}}}\n'.encode('utf-8')
    return atomic_write(path, lambda fh: fh.write(data), _temp_prefix(path), _TEMP_SUFFIX)


def atomic_write(path, write: Callable[[BinaryIO], Any], prefix: Optional[str] = None,
                 suffix: str = '.tmp') -> Path:
    """
    Write a file atomically and return its path.

    write(fh) fills a temporary file in the same folder, which is flushed, fsynced and
    renamed over `path`; then the folder is fsynced. A crash at any moment leaves the old
    file or the new one, never a part (the temporary file is removed on an error, left
    behind by a kill).
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path('.')
    fd, tmp = tempfile.mkstemp(prefix=prefix or path.name + '.', suffix=suffix, dir=folder)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp creates 0600; give the usual file mode
        with os.fdopen(fd, 'wb') as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_folder(folder)
    return path


def _check_header_values(kind, mission_sha256) -> None:
    if not isinstance(kind, str) or not kind:
        raise StateError(f'kind must be a non-empty string, got {kind!r}')
    if not _is_sha256(mission_sha256):
        raise StateError(f'mission_sha256 must be 64 lowercase hex digits, got '
                         f'{mission_sha256!r}')


def _is_sha256(text) -> bool:
    return isinstance(text, str) and len(text) == 64 and set(text) <= _SHA256_HEX


def stale_temp_files(path) -> List[Path]:
    """Return the temporary files a writer of `path` left behind (killed mid-write)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path('.')
    prefix = _temp_prefix(path)
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    return sorted(folder / n for n in names if n.startswith(prefix) and n.endswith(_TEMP_SUFFIX))


def remove_stale_temp_files(path) -> None:
    """Remove the temporary files a killed writer of `path` left (call only as its writer)."""
    for tmp in stale_temp_files(path):
        try:
            tmp.unlink()
        except OSError:
            pass


def read_state(path, kind: str, mission_sha256: str,
               restore: Optional[Callable[[dict], Any]] = None):
    """
    Read and check a state file; return its payload, restore(payload), or None if absent.

    Temporary files of `path` are never read (the target file is the last complete state)
    and never removed here: one may be a live writer's (a monitor reading the file while the
    node writes it). The node itself removes its killed predecessor's at start
    (:func:`restored_or_fresh`, :func:`remove_stale_temp_files`).

    :param kind: the kind this caller writes; another node's file is refused.
    :param mission_sha256: the sha256 of the mission the caller runs; a state of another
        mission is refused.
    :param restore: called with the payload (a JSON tree); its StateError (or other
        ValueError, TypeError, KeyError, IndexError) becomes a StateFileError naming the
        file. It must leave its objects unchanged when it raises.
    :raises StateFileError: naming the file and what is wrong: unreadable, too large,
        not JSON (truncated or corrupt), wrong format or version, wrong kind, foreign
        mission, payload hash mismatch, invalid payload.
    """
    path = Path(path)
    _check_header_values(kind, mission_sha256)
    try:
        size = path.stat().st_size
        if size > MAX_STATE_BYTES:
            raise StateFileError(f'{path}: state file of {size} bytes, larger than the '
                                 f'{MAX_STATE_BYTES} accepted')
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except IsADirectoryError:
        raise StateFileError(f'{path}: is a folder, not a state file') from None
    except OSError as exc:
        raise StateFileError(f'{path}: cannot read state file: {exc.strerror}') from None
    document = _parse(path, data)
    _check_document(path, document, kind, mission_sha256)
    payload = document['payload']
    if restore is None:
        return payload
    try:
        return restore(payload)
    except StateFileError:
        raise
    except StateError as exc:
        raise StateFileError(f'{path}: invalid {kind} state: {exc}') from None
    except (ValueError, TypeError, KeyError, IndexError, OverflowError) as exc:
        raise StateFileError(f'{path}: invalid {kind} state: {type(exc).__name__}: '
                             f'{exc}') from None


def _parse(path: Path, data: bytes) -> dict:
    if not data:
        raise StateFileError(f'{path}: state file is empty')

    def refuse_constant(name):
        raise ValueError(f'{name} is not a finite number')
    try:
        document = json.loads(data.decode('utf-8'), parse_constant=refuse_constant)
    except UnicodeDecodeError:
        raise StateFileError(f'{path}: not a state file (not UTF-8 text)') from None
    except RecursionError:
        raise StateFileError(f'{path}: not a state file (JSON nested too deeply)') from None
    except ValueError as exc:
        raise StateFileError(f'{path}: not a complete JSON document (truncated or corrupt?): '
                             f'{exc}') from None
    if not isinstance(document, dict):
        raise StateFileError(f'{path}: not a state file (the JSON is not an object)')
    return document


def _check_document(path: Path, document: dict, kind: str, mission_sha256: str) -> None:
    if document.get('format') != FORMAT:
        raise StateFileError(f'{path}: not an {FORMAT!r} file (format is '
                             f'{_describe(document.get("format"))})')
    version = document.get('version')
    if version != VERSION or not _is_int(version):
        raise StateFileError(f'{path}: state format version {_describe(version)}, this build '
                             f'reads version {VERSION}')
    missing = sorted({'kind', 'mission_sha256', 'payload_sha256', 'payload'} - set(document))
    if missing:
        raise StateFileError(f'{path}: missing fields {missing}')
    if document['kind'] != kind:
        raise StateFileError(f'{path}: holds a {_describe(document["kind"])} state, not a '
                             f"{kind!r} state (another node's file?)")
    theirs = document['mission_sha256']
    if not _is_sha256(theirs):
        raise StateFileError(f'{path}: mission_sha256 is not a sha256: {_describe(theirs)}')
    if theirs != mission_sha256:
        raise StateFileError(f'{path}: state of another mission (sha256 {theirs[:12]}..., '
                             f'this mission has {mission_sha256[:12]}...)')
    try:
        text = canonical_json(document['payload'])
    except ValueError as exc:
        raise StateFileError(f'{path}: payload is not a JSON tree: {exc}') from None
    if hashlib.sha256(text.encode('utf-8')).hexdigest() != document['payload_sha256']:
        raise StateFileError(f'{path}: payload does not match its sha256 (file edited or '
                             f'corrupt)')


# --- payload layouts of the nodes --------------------------------------------------------
def saved_or_logged(save: Callable[[], Any], log) -> bool:
    """
    Run save() (a node writing its state file); on OSError log it and return False.

    A node whose disk is full or read-only goes on working: the file keeps its last
    complete state, and the error says why it is not the newest.
    """
    try:
        save()
    except OSError as exc:
        log.error(f'state file not written (it keeps the last state written): {exc}')
        return False
    return True


def restored_or_fresh(path: str, load: Callable[[], Any], log) -> Any:
    """
    Return load() (a node restoring itself from its state file), or None to start fresh.

    The one rule of every node: None when there is no file yet (logged at info) or when
    load() refuses it (StateError; logged as an error with the file and the reason). The
    temporary files a killed predecessor left are removed first: the caller is the writer.

    :param log: a logger with ``info`` and ``error`` (an rclpy node's logger).
    """
    remove_stale_temp_files(path)
    try:
        restored = load()
    except StateError as exc:
        log.error(f'state file refused, starting fresh: {exc}')
        return None
    if restored is None:
        log.info(f'no state file {path} yet: starting fresh')
    return restored


KF_KIND = 'kf'
PLANNER_KIND = 'planner'


def kf_payload(beliefs: Mapping[str, Any],
               counters: Optional[Mapping[str, Mapping[str, int]]] = None) -> dict:
    """
    Return the 'kf' payload: every target's belief state and the node's counters.

    :param beliefs: target name -> TargetBelief, in the mission's order.
    :param counters: target name -> {counter name: integer} (e.g. fused, rejected).
    """
    counters = counters or {}
    return {'targets': [{'name': name, 'belief': belief.state(),
                         'counters': {k: int(v) for k, v in counters.get(name, {}).items()}}
                        for name, belief in beliefs.items()]}


def restore_kf(payload, beliefs: Mapping[str, Any],
               counter_names: Sequence[str] = ()) -> Dict[str, Dict[str, int]]:
    """
    Restore every belief of a 'kf' payload; return the counters per target name.

    All or nothing: if any target's state is invalid, the beliefs restored before it are
    put back as they were, and StateError names what is wrong.

    :param beliefs: target name -> TargetBelief; the payload must list the same names in
        the same order.
    :param counter_names: counters each target must carry (integers).
    """
    reader = StateReader(payload, 'kf')
    targets = reader.readers('targets')
    names = [t.text('name') for t in targets]
    if names != list(beliefs):
        raise StateError(f'kf.targets: the state holds targets {names}, the mission has '
                         f'{list(beliefs)}')
    counters = {}
    for name, target in zip(names, targets):
        sub = target.sub('counters')
        counters[name] = {k: StateReader.check_int(v, sub.path(k)) for k, v in sub.tree.items()}
        missing = [c for c in counter_names if c not in counters[name]]
        if missing:
            raise StateError(f'{sub.where}: missing counters {missing}')
    before: List[Tuple[Any, dict]] = []
    try:
        for name, target in zip(names, targets):
            belief = beliefs[name]
            snapshot = belief.state()
            belief.restore(target.raw('belief'), where=f'{target.where}.belief')
            before.append((belief, snapshot))
    except BaseException:
        for belief, snapshot in reversed(before):
            belief.restore(snapshot)
        raise
    return counters


def planner_payload(planner, node: Optional[Mapping[str, Any]] = None) -> dict:
    """Return the 'planner' payload: the planner's state and the node's own fields."""
    return {'planner': planner.state(), 'node': to_json(dict(node or {}), 'planner.node')}


def restore_planner(payload, planner,
                    read_node: Optional[Callable[[StateReader, bool], Any]] = None) -> Any:
    """
    Restore the planner from a 'planner' payload; return the node's own fields.

    :param read_node: read_node(reader of the node's fields, whether the planner's part
        holds a last action) checks and returns them (default: the JSON tree as it is). It
        runs first, so a refused node part leaves the planner unchanged; the planner's
        restore checks its whole state before it changes anything.
    """
    reader = StateReader(payload, 'planner')
    node = reader.sub('node')
    fields = node.tree if read_node is None else read_node(
        node, not reader.sub('planner').is_null('last'))
    planner.restore(reader.raw('planner'), where='planner.planner')
    return fields
