"""
Tests of state files: exact round trips, every refusal, and writers killed mid-write.

A refused file raises StateFileError naming the file and the reason; a writer SIGKILLed at
seeded moments of a loop of writes never leaves a corrupt target file (the last complete
state reads back, and the temporary file it left is removed by the next read).
"""

import hashlib
import json
import math
import subprocess
import sys
import time

from activeloc_ros import persistence
from activeloc_ros.estimation.kalman import chi2_gate
from activeloc_ros.estimation.target_belief import belief_seed, TargetBelief
from activeloc_ros.mission.config import load_mission
from activeloc_ros.persistence import (
    decode_array, encode_array, kf_payload, planner_payload, read_state,
    remove_stale_temp_files, restore_kf, restore_planner, restored_or_fresh, stale_temp_files,
    StateError, StateFileError, to_json, write_state,
)
import numpy as np
import pytest

SHA = hashlib.sha256(b'mission').hexdigest()
OTHER_SHA = hashlib.sha256(b'another mission').hexdigest()
TRICKY = [0.1, 1.0 / 3.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, -0.0,
          math.pi, 123456789.123456789, -1e-300]


def _payload():
    rng = np.random.default_rng(4)
    return {'x': rng.standard_normal((7, 2)) * 1e3, 'tricky': np.array(TRICKY),
            'empty': np.zeros((0, 2)), 'cube': rng.random((2, 3, 4)),
            'ints': np.arange(-3, 4), 'scalar': np.float64(TRICKY[1]), 'count': np.int64(7),
            'flag': np.bool_(True), 'floats': TRICKY, 'nested': {'a': [1, None, 'text']},
            'tuple': (1, 2.5)}


def _same(a, b):
    assert type(a) is type(b) or isinstance(a, np.ndarray), (a, b)
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    elif isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, list):
        assert len(a) == len(b)
        for u, v in zip(a, b):
            _same(u, v)
    elif isinstance(a, float):
        assert math.copysign(1.0, a) == math.copysign(1.0, b) and a == b
    else:
        assert a == b


def _decoded(tree):
    """Decode the array objects of a read payload, independently of the module's readers."""
    if isinstance(tree, dict) and set(tree) == {'array', 'shape', 'base64'}:
        return decode_array(tree, dtype=tree['array'])
    if isinstance(tree, dict):
        return {k: _decoded(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_decoded(v) for v in tree]
    return tree


def test_round_trip_is_exact(tmp_path):
    path = tmp_path / 'state.json'
    payload = _payload()
    write_state(path, 'kf', SHA, payload)
    back = _decoded(read_state(path, 'kf', SHA))
    expected = {k: (np.asarray(v, dtype=np.int64) if k == 'ints' else v)
                for k, v in payload.items()}
    expected.update(scalar=TRICKY[1], count=7, flag=True, tuple=[1, 2.5])
    _same(back, expected)
    # the file is plain JSON that any reader can open
    document = json.loads(path.read_text())
    assert document['format'] == 'activeloc_ros state' and document['version'] == 1
    assert document['kind'] == 'kf' and document['mission_sha256'] == SHA
    # the same values as repr floats, checked against the bytes of the array
    assert np.frombuffer(__import__('base64').b64decode(document['payload']['tricky']
                                                        ['base64']), '<f8').tolist() == TRICKY


def test_a_missing_file_is_none_and_a_restore_result_is_returned(tmp_path):
    assert read_state(tmp_path / 'none.json', 'kf', SHA) is None
    write_state(tmp_path / 's.json', 'planner', SHA, {'a': 1})
    assert read_state(tmp_path / 's.json', 'planner', SHA, lambda p: p['a'] + 1) == 2


@pytest.mark.parametrize('value,words', [
    ({'x': math.nan}, ['payload.x', 'non-finite']),
    ({'x': [1.0, math.inf]}, ['payload.x[1]', 'non-finite']),
    ({'x': np.array([1.0, np.nan])}, ['payload.x', 'non-finite']),
    ({'x': object()}, ['payload.x', 'object']),
    ({1: 2}, ['key 1']),
    ({'x': np.array(['a'])}, ['dtype']),
])
def test_what_json_cannot_hold_exactly_is_refused_on_write(tmp_path, value, words):
    path = tmp_path / 'state.json'
    write_state(path, 'kf', SHA, {'good': 1})
    before = path.read_bytes()
    with pytest.raises(StateError) as info:
        write_state(path, 'kf', SHA, value)
    for word in words:
        assert word in str(info.value)
    assert path.read_bytes() == before and not stale_temp_files(path)


def test_bad_header_values_are_refused(tmp_path):
    with pytest.raises(StateError, match='kind'):
        write_state(tmp_path / 's.json', '', SHA, {})
    with pytest.raises(StateError, match='mission_sha256'):
        write_state(tmp_path / 's.json', 'kf', 'abc', {})
    with pytest.raises(StateError, match='mission_sha256'):
        read_state(tmp_path / 's.json', 'kf', SHA.upper())


def _document(path):
    return json.loads(path.read_text())


def _rehash(document):
    text = persistence.canonical_json(document['payload'])
    document['payload_sha256'] = hashlib.sha256(text.encode()).hexdigest()
    return document


def _write_doc(path, document):
    path.write_text(json.dumps(document))


def _bad_empty(path):
    path.write_bytes(b'')


def _bad_truncated(path):
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def _bad_binary(path):
    path.write_bytes(b'\xff\xfe\x00garbage')


def _bad_list(path):
    path.write_text('[1, 2]')


def _bad_nan(path):
    path.write_text(path.read_text().replace('"count":7', '"count":NaN'))


def _bad_deep(path):
    path.write_text('[' * 100000 + ']' * 100000)


def _edit(**changes):
    def bad(path):
        document = _document(path)
        for key, value in changes.items():
            if value is None:
                document.pop(key)
            else:
                document[key] = value
        _write_doc(path, document)
    return bad


def _bad_payload_edit(path):
    document = _document(path)
    document['payload']['count'] = 8
    _write_doc(path, document)


def _bad_base64_flip(path):
    document = _document(path)
    text = document['payload']['x']['base64']
    document['payload']['x']['base64'] = ('B' if text[0] == 'A' else 'A') + text[1:]
    _write_doc(path, document)


def _bad_folder(path):
    path.unlink()
    path.mkdir()


REFUSALS = [
    (_bad_empty, ['empty']),
    (_bad_truncated, ['not a complete JSON document', 'truncated']),
    (_bad_binary, ['UTF-8']),
    (_bad_list, ['not an object']),
    (_bad_nan, ['NaN']),
    (_bad_deep, ['nested too deeply']),
    (_edit(format='something else'), ['format']),
    (_edit(version=2), ['version 2', 'reads version 1']),
    (_edit(version='1'), ['version']),
    (_edit(kind='planner'), ["'planner' state", "not a 'kf' state"]),
    (_edit(mission_sha256=OTHER_SHA), ['another mission', OTHER_SHA[:12]]),
    (_edit(mission_sha256='x' * 64), ['not a sha256']),
    (_edit(payload=None), ['missing fields', 'payload']),
    (_edit(payload_sha256=None), ['missing fields', 'payload_sha256']),
    (_bad_payload_edit, ['does not match its sha256']),
    (_bad_base64_flip, ['does not match its sha256']),
    (_bad_folder, ['is a folder']),
]


@pytest.mark.parametrize('damage,words', REFUSALS,
                         ids=[f'{d.__name__}-{w[0]}' for d, w in REFUSALS])
def test_every_bad_file_is_refused_naming_the_file_and_the_reason(tmp_path, damage, words):
    path = tmp_path / 'kf_state.json'
    write_state(path, 'kf', SHA, _payload())
    damage(path)
    with pytest.raises(StateFileError) as info:
        read_state(path, 'kf', SHA)
    message = str(info.value)
    assert message.startswith(f'{path}: '), message
    for word in words:
        assert word in message, message


def test_a_file_too_large_is_refused_unread(tmp_path, monkeypatch):
    path = tmp_path / 's.json'
    write_state(path, 'kf', SHA, _payload())
    monkeypatch.setattr(persistence, 'MAX_STATE_BYTES', 100)
    with pytest.raises(StateFileError, match='larger than'):
        read_state(path, 'kf', SHA)


def test_an_invalid_payload_is_refused_through_restore(tmp_path):
    path = tmp_path / 's.json'
    write_state(path, 'kf', SHA, _payload())

    def restore(payload):
        return decode_array(payload['x'], 'kf.x', (8, 2))
    with pytest.raises(StateFileError) as info:
        read_state(path, 'kf', SHA, restore)
    assert str(info.value) == f'{path}: invalid kf state: kf.x: shape (7, 2), expected (8, 2)'
    with pytest.raises(StateFileError, match='KeyError'):
        read_state(path, 'kf', SHA, lambda p: p['missing'])


def test_array_objects_are_validated():
    good = encode_array(np.arange(6.0).reshape(3, 2))
    assert decode_array(good, 'a', (None, 2)).tolist() == [[0, 1], [2, 3], [4, 5]]
    cases = [({**good, 'shape': [3, -2]}, 'shape'), ({**good, 'shape': 'x'}, 'shape'),
             ({**good, 'shape': [True, 2]}, 'shape'), ({**good, 'array': 'float32'}, 'float32'),
             ({**good, 'base64': 'not base64!'}, 'corrupt'), ({**good, 'base64': 5}, 'string'),
             ({**good, 'extra': 1}, 'keys'), ([1.0], 'array object'),
             ({**good, 'shape': [2, 2]}, 'bytes')]
    for obj, word in cases:
        with pytest.raises(StateError, match=word):
            decode_array(obj, 'a')
    arr = decode_array(good)
    arr[0, 0] = 9.0  # a fresh, writable copy
    assert arr.flags.c_contiguous and arr.flags.writeable


# --- temp files and killed writers ----------------------------------------------------------
def test_a_leftover_temp_file_is_ignored_and_removed_by_the_writer_at_start(tmp_path):
    path = tmp_path / 'kf_state.json'
    write_state(path, 'kf', SHA, {'n': 1})
    tmp = tmp_path / '.kf_state.json.deadbeef.tmp'
    tmp.write_text('{"format": "activeloc_ros state", "version": 1, "ki')  # killed writer
    assert stale_temp_files(path) == [tmp]
    # A reader ignores it and leaves it: it could be a live writer's.
    assert read_state(path, 'kf', SHA) == {'n': 1}
    assert tmp.exists()
    other = tmp_path / '.other.json.x.tmp'
    other.write_text('')

    class Log:
        def __init__(self):
            self.lines = []

        def info(self, text):
            self.lines.append(('info', text))

        def error(self, text):
            self.lines.append(('error', text))
    log = Log()
    # The writer at its start removes them, then restores.
    assert restored_or_fresh(path, lambda: read_state(path, 'kf', SHA), log) == {'n': 1}
    assert not tmp.exists() and not log.lines
    assert other.exists()  # only this file's temporaries
    # No file: None and an info line; a refused file: None and an error line with the reason.
    missing = tmp_path / 'none.json'
    assert restored_or_fresh(missing, lambda: read_state(missing, 'kf', SHA), log) is None
    assert log.lines[-1][0] == 'info' and str(missing) in log.lines[-1][1]
    assert restored_or_fresh(path, lambda: read_state(path, 'planner', SHA), log) is None
    assert log.lines[-1][0] == 'error' and 'starting fresh' in log.lines[-1][1] and \
        "'kf' state, not a 'planner'" in log.lines[-1][1]


def test_a_reader_never_breaks_a_live_writer(tmp_path):
    """Reads between a writer's temporary file and its rename leave the rename possible."""
    path = tmp_path / 'kf_state.json'
    write_state(path, 'kf', SHA, {'n': 1})

    def write_and_read(fh):
        fh.write(b'partial')
        assert read_state(path, 'kf', SHA) == {'n': 1}  # a monitor reads meanwhile
    persistence.atomic_write(path, write_and_read)
    assert path.read_bytes() == b'partial'


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    path = tmp_path / 'kf_state.json'
    write_state(path, 'kf', SHA, {'n': 1})

    def broken_fsync(fd):
        raise OSError(5, 'Input/output error')
    monkeypatch.setattr(persistence.os, 'fsync', broken_fsync)
    with pytest.raises(OSError):
        write_state(path, 'kf', SHA, {'n': 2})
    monkeypatch.undo()
    assert read_state(path, 'kf', SHA) == {'n': 1}
    assert not stale_temp_files(path)


WRITER = """
import importlib.util
import os
import sys
import numpy as np
# the module alone, without the package: 20 restarts stay fast
spec = importlib.util.spec_from_file_location('persistence', sys.argv[4])
persistence = importlib.util.module_from_spec(spec)
spec.loader.exec_module(persistence)
real_fsync = os.fsync


def announced_fsync(fd):  # the parent can kill while the temporary file is being written
    print('fsync', flush=True)
    real_fsync(fd)


os.fsync = announced_fsync
path, sha = sys.argv[1], sys.argv[2]
k = int(sys.argv[3])
while True:
    k += 1
    persistence.write_state(path, 'kf', sha, {'k': k, 'data': np.full(40000, float(k))})
    print(k, flush=True)
"""


def _kill_writer(path, last, rng):
    """Start a writer, let it finish 2-3 writes, SIGKILL it; return its last reported k."""
    proc = subprocess.Popen([sys.executable, '-c', WRITER, str(path), SHA, str(last),
                             persistence.__file__],
                            stdout=subprocess.PIPE, text=True)
    try:
        stamps, writes = [], int(rng.integers(2, 4))
        while len(stamps) < writes:
            line = proc.stdout.readline()
            assert line, 'the writer died'
            if line.strip() != 'fsync':
                last = int(line)
                stamps.append(time.perf_counter())
        if rng.random() < 0.5:
            assert proc.stdout.readline().strip() == 'fsync'  # the next temp file is written
        else:
            # a seeded fraction of one write cycle more: the kill lands anywhere in it
            deadline = stamps[-1] + float(rng.uniform(0.0, stamps[-1] - stamps[-2]))
            while time.perf_counter() < deadline:
                pass
        proc.kill()
    finally:
        proc.wait(timeout=30)
        proc.stdout.close()
    return last


def test_a_writer_killed_mid_write_never_leaves_a_corrupt_file(tmp_path):
    """SIGKILL a writing process 20 times at seeded moments; the file stays complete."""
    path = tmp_path / 'kf_state.json'
    rng = np.random.default_rng(2024)
    last, leftovers = 0, 0
    for kill in range(20):
        last = _kill_writer(path, last, rng)
        leftovers += len(stale_temp_files(path))
        payload = read_state(path, 'kf', SHA)
        k = payload['k']
        assert k >= last  # at least the last write it reported
        data = decode_array(payload['data'], 'data', (40000,))
        assert np.all(data == float(k)), f'kill {kill}: a mixed or partial state'
        remove_stale_temp_files(path)  # as the next writer does at its start
        assert not stale_temp_files(path)
        last = k
    assert leftovers >= 5, f'only {leftovers} of 20 kills landed mid-write'


# --- the nodes' payloads ------------------------------------------------------------------
def _beliefs(n_samples=200):
    mission = load_mission('paper_single')
    t = mission.targets[0]
    return mission, {name: TargetBelief(t.prior_mean, t.prior_cov, mission.sensor, 'gaussian',
                                        'world', chi2_gate(0.999), seed=belief_seed(0, i),
                                        n_samples=n_samples)
                     for i, name in enumerate(('a', 'b', 'c'))}


def test_kf_payload_round_trips_through_a_file(tmp_path):
    mission, beliefs = _beliefs()
    beliefs['b'].miss(np.array([-30.0, 0.0]), 0.0)
    counters = {'a': {'fused': 2, 'rejected': 1}, 'b': {'fused': 0, 'rejected': 0},
                'c': {'fused': 5, 'rejected': 3}}
    path = tmp_path / 'kf.json'
    write_state(path, 'kf', mission.sha256, kf_payload(beliefs, counters))
    _, fresh = _beliefs()
    back = read_state(path, 'kf', mission.sha256,
                      lambda p: restore_kf(p, fresh, ('fused', 'rejected')))
    assert back == counters
    for name in beliefs:
        assert json.dumps(fresh[name].state()) == json.dumps(beliefs[name].state())
    with pytest.raises(StateFileError, match='missing counters'):
        read_state(path, 'kf', mission.sha256, lambda p: restore_kf(p, fresh, ('stamp',)))
    with pytest.raises(StateFileError, match='targets'):
        read_state(path, 'kf', mission.sha256,
                   lambda p: restore_kf(p, {'a': fresh['a'], 'b': fresh['b']}))


def test_restore_kf_is_all_or_nothing():
    mission, beliefs = _beliefs()
    payload = json.loads(json.dumps(kf_payload(beliefs)))
    payload['targets'][2]['belief']['samples']['x']['shape'] = [3, 2]  # the last is bad
    _, fresh = _beliefs()
    for belief in fresh.values():
        belief.miss(np.array([-35.0, 0.0]), 0.0)
    before = {n: json.dumps(b.state()) for n, b in fresh.items()}
    with pytest.raises(StateError, match=r'kf\.targets\[2\]\.belief\.samples\.x'):
        restore_kf(payload, fresh)
    assert {n: json.dumps(b.state()) for n, b in fresh.items()} == before


class _Planner:
    def __init__(self, value=0):
        self.value = value

    def state(self):
        return {'value': self.value}

    def restore(self, state, where='planner'):
        if not isinstance(state.get('value'), int):
            raise StateError(f'{where}.value: expected an integer')
        self.value = state['value']


def test_planner_payload_carries_the_node_fields(tmp_path):
    path = tmp_path / 'planner.json'
    write_state(path, 'planner', SHA, planner_payload(_Planner(4), {'goal': np.arange(2.0)}))
    planner = _Planner()
    node = read_state(path, 'planner', SHA, lambda p: restore_planner(p, planner))
    assert planner.value == 4 and _decoded(node)['goal'].tolist() == [0.0, 1.0]
    with pytest.raises(StateFileError, match="holds a 'planner' state"):
        read_state(path, 'kf', SHA)


def test_to_json_leaves_a_json_tree_unchanged():
    tree = {'a': [1, 2.5, 'x', None, True], 'b': {'c': []}}
    assert to_json(tree) == tree


def test_a_failed_save_is_logged_and_the_caller_goes_on(tmp_path):
    from activeloc_ros.persistence import saved_or_logged
    errors = []

    class Log:
        def error(self, text):
            errors.append(text)
    path = tmp_path / 'missing_folder' / 'kf_state.json'  # a folder that does not exist
    assert not saved_or_logged(lambda: write_state(path, 'kf', SHA, {'n': 1}), Log())
    assert len(errors) == 1 and 'state file not written' in errors[0] and \
        'missing_folder' in errors[0]
    good = tmp_path / 'kf_state.json'
    assert saved_or_logged(lambda: write_state(good, 'kf', SHA, {'n': 1}), Log())
    assert read_state(good, 'kf', SHA) == {'n': 1} and len(errors) == 1
