"""Tests of policy files: round trip, atomic writes and every documented way to be refused."""

import hashlib
import os

from activeloc_ros.mission.config import dump_mission, load_mission_text, mission_from_dict
from activeloc_ros.solver import policy_file
from activeloc_ros.solver.policy_file import load_policy, PolicyFileError, save_policy
from activeloc_ros.solver.precompute import precompute
import numpy as np
import pytest
from tiny_missions import tiny


def _mission(name='tiny_file', rho=0.02):
    return mission_from_dict({
        'name': name,
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 3},
        'covariance_space': {'n_lambda': 3, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 6.0, 'kappa_alpha': 3.0},
        'planner': {'rho': rho, 'gamma_local': 0.9, 'gamma_global': 0.99},
        'robot': {'start': [-30.0, 0.0]},
        'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[100.0, 0.0], [0.0, 100.0]]},
            {'name': 'b', 'prior_mean': [60.0, 0.0], 'prior_cov': [[50.0, 5.0], [5.0, 20.0]]},
        ],
    }, name)


@pytest.fixture(scope='module')
def policy():
    return precompute(_mission())


@pytest.fixture
def saved(policy, tmp_path):
    path = tmp_path / 'policy.npz'
    save_policy(policy, path)
    return path


def _raw(path):
    with np.load(path, allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


def _rewrite(path, **changes):
    """Rewrite the npz at `path` with entries replaced (None removes an entry)."""
    data = _raw(path)
    for key, value in changes.items():
        if value is None:
            data.pop(key, None)
        else:
            data[key] = value
    with open(path, 'wb') as fh:
        np.savez(fh, **data)


def _refused(path, *words, expected=None):
    with pytest.raises(PolicyFileError) as info:
        load_policy(path, expected=expected)
    message = str(info.value)
    assert str(path) in message, message
    for word in words:
        assert word in message, (word, message)
    return message


# ---------------------------------------------------------------------------------------------
# round trip and atomic writes


def test_round_trip(policy, saved):
    loaded = load_policy(saved)
    assert sorted(loaded.arrays) == sorted(policy.arrays) == \
        sorted(list(policy_file.SCHEMA) + ['global_mode'])
    assert str(loaded.arrays['global_mode']) == 'exact'
    for name, arr in policy.arrays.items():
        got = loaded.arrays[name]
        assert got.shape == np.asarray(arr).shape, name
        assert got.dtype == np.asarray(arr).dtype, name
        np.testing.assert_array_equal(got, arr, err_msg=name)
    assert loaded.mission.sha256 == policy.mission.sha256
    assert loaded.mission.canonical_yaml == policy.mission.canonical_yaml
    assert loaded.horizon == policy.horizon
    # with the expected mission, that very object is attached
    again = load_policy(saved, expected=policy.mission)
    assert again.mission is policy.mission
    # the file holds the mission text and its digest
    raw = _raw(saved)
    assert str(raw['mission_yaml'][()]) == policy.mission.canonical_yaml
    assert str(raw['mission_sha256'][()]) == hashlib.sha256(
        policy.mission.canonical_yaml.encode('utf-8')).hexdigest()
    assert int(raw['format_version']) == policy_file.FORMAT_VERSION


def test_save_creates_folders_and_leaves_no_temp_files(policy, tmp_path):
    path = tmp_path / 'a' / 'b' / 'p.npz'
    assert save_policy(policy, path) == path
    assert sorted(os.listdir(path.parent)) == ['p.npz']
    save_policy(policy, path)  # overwrite in place
    assert sorted(os.listdir(path.parent)) == ['p.npz']
    load_policy(path)


def test_failed_write_keeps_old_file_and_removes_temp(policy, saved, monkeypatch):
    before = saved.read_bytes()

    def broken_savez(fh, **payload):
        fh.write(b'partial garbage')
        raise OSError('disk full')

    monkeypatch.setattr(policy_file.np, 'savez', broken_savez)
    with pytest.raises(OSError, match='disk full'):
        save_policy(policy, saved)
    monkeypatch.undo()
    assert saved.read_bytes() == before
    assert sorted(os.listdir(saved.parent)) == [saved.name]
    load_policy(saved)


# ---------------------------------------------------------------------------------------------
# unreadable files


def test_missing_file(tmp_path):
    _refused(tmp_path / 'nope.npz', 'not found')


def test_empty_file(tmp_path):
    path = tmp_path / 'empty.npz'
    path.write_bytes(b'')
    _refused(path, 'empty')


@pytest.mark.parametrize('fraction', [0.5, 0.9, 0.99])
def test_truncated_file(saved, fraction):
    data = saved.read_bytes()
    saved.write_bytes(data[:int(len(data) * fraction)])
    _refused(saved)


def test_random_bytes(tmp_path):
    path = tmp_path / 'random.npz'
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    _refused(path, 'not an .npz')


def test_directory_instead_of_file(tmp_path):
    _refused(tmp_path, 'cannot read')


def _load_or_refuse(path, original):
    """Load a corrupted file: either PolicyFileError, or arrays identical to the original."""
    try:
        loaded = load_policy(path)
    except PolicyFileError as exc:
        assert str(path) in str(exc)
        return 'refused'
    for name, arr in original.arrays.items():
        np.testing.assert_array_equal(loaded.arrays[name], arr, err_msg=name)
    return 'loaded'


def test_flipped_zip_header_fields_refused(saved, policy):
    """Corrupt version, flag and method fields of the zip directory: PolicyFileError only."""
    data = saved.read_bytes()
    starts = []
    pos = data.find(b'PK\x01\x02')
    while pos >= 0:
        starts.append(pos)
        pos = data.find(b'PK\x01\x02', pos + 4)
    assert len(starts) == len(policy.arrays) + 3  # + format_version, mission_yaml, sha256
    outcomes = []
    for start in starts[:4]:
        # offsets 4..11: version made by, version needed to extract, flags, method
        for offset in range(4, 12):
            corrupt = bytearray(data)
            corrupt[start + offset] ^= 0xFF
            saved.write_bytes(bytes(corrupt))
            outcomes.append(_load_or_refuse(saved, policy))
    assert 'refused' in outcomes


def test_flipped_bytes_anywhere_refused_or_harmless(saved, policy):
    data = saved.read_bytes()
    outcomes = []
    for pos in range(0, len(data), 41):
        corrupt = bytearray(data)
        corrupt[pos] ^= 0xFF
        saved.write_bytes(bytes(corrupt))
        outcomes.append(_load_or_refuse(saved, policy))
    assert outcomes.count('refused') > len(outcomes) // 2


def test_object_array_refused(saved):
    data = _raw(saved)
    data['global_value'] = np.array([{'evil': 1}, None], dtype=object)
    with open(saved, 'wb') as fh:
        np.savez(fh, **data)  # np.savez pickles object arrays
    _refused(saved, 'pickle')


# ---------------------------------------------------------------------------------------------
# version and mission checks


@pytest.mark.parametrize('version', [0, 3, 99])
def test_wrong_format_version(saved, version):
    _rewrite(saved, format_version=np.array(version, dtype=np.int64))
    _refused(saved, 'format_version', str(version))


def test_format_version_missing_or_not_integer(saved):
    _rewrite(saved, format_version=np.array(1.0))
    _refused(saved, 'format_version')
    _rewrite(saved, format_version=None)
    _refused(saved, 'format_version')


def test_mismatched_expected_mission(saved):
    other = _mission(rho=0.03)
    assert other.sha256 != _mission().sha256
    _refused(saved, 'sha256', 'precompute', expected=other)


def test_tampered_embedded_mission(saved):
    text = str(_raw(saved)['mission_yaml'][()])
    tampered = text.replace('rho: 0.02', 'rho: 0.5')
    assert tampered != text
    _rewrite(saved, mission_yaml=np.array(tampered))
    _refused(saved, 'does not match its sha256')


def test_tampered_mission_with_consistent_digest(saved, policy):
    """A different but self-consistent embedded mission is refused by shape checks."""
    mission = _mission()
    data = mission_from_dict({
        'name': 'bigger',
        'grid': {'radius_m': 20.0, 'rings': 2, 'bearings': 4},
        'covariance_space': {'n_lambda': 3, 'n_alpha': 2, 'n_theta': 3,
                             'kappa_lambda': 6.0, 'kappa_alpha': 3.0},
        'targets': [{'name': 'a', 'prior_mean': [0.0, 0.0],
                     'prior_cov': [[1.0, 0.0], [0.0, 1.0]]}],
    }, 'bigger')
    text = dump_mission(data)
    _rewrite(saved, mission_yaml=np.array(text),
             mission_sha256=np.array(hashlib.sha256(text.encode('utf-8')).hexdigest()))
    _refused(saved, 'shape')
    # and the expected-mission check names both
    _refused(saved, 'sha256', expected=mission)


def test_embedded_mission_invalid(saved):
    text = 'name: broken\ntargets: []\n'
    _rewrite(saved, mission_yaml=np.array(text),
             mission_sha256=np.array(hashlib.sha256(text.encode('utf-8')).hexdigest()))
    _refused(saved, 'embedded mission is invalid')
    with pytest.raises(ValueError):
        load_mission_text(text)


# ---------------------------------------------------------------------------------------------
# array checks


def test_wrong_shape(saved, policy):
    gv = policy.arrays['global_value']
    _rewrite(saved, global_value=gv[:, :, :, :-1].copy())
    _refused(saved, 'global_value', 'shape')


def test_wrong_shape_local(saved, policy):
    lv = policy.arrays['local_value']
    _rewrite(saved, local_value=lv[:, :-1].copy())
    _refused(saved, 'local_value', 'shape')


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_non_finite_global_value(saved, policy, bad):
    gv = policy.arrays['global_value'].copy()
    gv[1, 0, 0, 0] = bad
    _rewrite(saved, global_value=gv)
    _refused(saved, 'global_value', 'non-finite')


@pytest.mark.parametrize('name,delta', [('local_policy', 0), ('global_policy', 0),
                                        ('local_next_cov', 0), ('trajectory_view', 0),
                                        ('local_policy', -1), ('global_policy', -1)])
def test_out_of_range_index(saved, policy, name, delta):
    arr = policy.arrays[name].copy()
    mission = policy.mission
    bound = {'local_policy': mission.grid.n_views, 'global_policy': mission.n_targets + 1,
             'local_next_cov': mission.cov_space.size,
             'trajectory_view': mission.grid.n_views}[name]
    flat = arr.reshape(-1)
    flat[len(flat) // 2] = bound if delta == 0 else -1
    _rewrite(saved, **{name: arr})
    _refused(saved, name, 'outside')


def test_largest_valid_index_accepted(saved, policy):
    arr = policy.arrays['global_policy'].copy()
    arr.reshape(-1)[0] = policy.mission.n_targets
    _rewrite(saved, global_policy=arr)
    load_policy(saved)


def test_wrong_dtype(saved, policy):
    _rewrite(saved, local_policy=policy.arrays['local_policy'].astype(float))
    _refused(saved, 'local_policy', 'dtype')


def test_missing_and_unexpected_arrays(saved, policy):
    _rewrite(saved, trajectory_cov=None)
    _refused(saved, 'missing', 'trajectory_cov')
    _rewrite(saved, trajectory_cov=policy.arrays['trajectory_cov'], extra=np.zeros(3))
    _refused(saved, 'unexpected', 'extra')


def test_start_target_out_of_range(saved, policy):
    _rewrite(saved, start_target=np.array(policy.mission.n_targets, dtype=np.int64))
    _refused(saved, 'start_target', 'outside')


# ---------------------------------------------------------------------------------------------
# format version 2: the global planner's mode and window


def _four(name='tiny_four'):
    return tiny([[60.0 * i, 10.0 * (i % 2)] for i in range(4)], rho=0.02, start=(-30.0, 0.0),
                name=name)


@pytest.fixture(scope='module')
def approx_policy():
    from activeloc_ros.solver import window_dp
    saved, window_dp.USE_TAIL = window_dp.USE_TAIL, True  # the tail's arrays too
    try:
        return precompute(_four(), global_mode='approx', window=2)
    finally:
        window_dp.USE_TAIL = saved


def test_an_exact_policy_holds_every_target_as_its_window(policy):
    a = policy.arrays
    m = policy.mission.n_targets
    assert str(a['global_mode']) == 'exact' and int(a['window_size']) == m
    np.testing.assert_array_equal(a['window_targets'], np.arange(m))
    assert int(a['tail_target']) == -1


def test_approx_round_trip(approx_policy, tmp_path):
    path = save_policy(approx_policy, tmp_path / 'approx.npz')
    loaded = load_policy(path, expected=approx_policy.mission)
    assert sorted(loaded.arrays) == sorted(approx_policy.arrays)
    for name, arr in approx_policy.arrays.items():
        np.testing.assert_array_equal(loaded.arrays[name], arr, err_msg=name)
    a = loaded.arrays
    assert str(a['global_mode']) == 'approx' and int(a['window_size']) == 2
    # two window targets and the tail: a DP over 3 targets
    n_e, k1 = a['entry_views'].size, a['trajectory_view'].shape[-1]
    assert a['global_value'].shape == (8, 3, n_e, k1)
    assert a['window_targets'].shape == (2,)
    assert 0 <= int(a['tail_target']) < 4
    assert int(a['tail_target']) not in a['window_targets'].tolist()


def test_a_version_1_file_loads_as_an_exact_policy(saved, policy):
    data = _raw(saved)
    for name in ('global_mode', 'window_size', 'window_targets', 'tail_target'):
        data.pop(name)
    data['format_version'] = np.array(1, dtype=np.int64)
    with open(saved, 'wb') as fh:
        np.savez(fh, **data)
    loaded = load_policy(saved, expected=policy.mission)
    for name, arr in policy.arrays.items():
        np.testing.assert_array_equal(loaded.arrays[name], arr, err_msg=name)


def test_a_version_1_file_with_version_2_arrays_refused(saved):
    _rewrite(saved, format_version=np.array(1, dtype=np.int64))
    _refused(saved, 'unexpected', 'version 1')


@pytest.mark.parametrize('value', ['bogus', 3])
def test_a_bad_global_mode_refused(saved, value):
    _rewrite(saved, global_mode=np.array(value))
    _refused(saved, 'global_mode')


def test_an_exact_policy_with_a_partial_window_refused(saved, policy):
    # two targets: a window of one with the other as its tail is not an exact policy
    a = policy.arrays
    _rewrite(saved, window_targets=np.array([0], dtype=np.int64),
             tail_target=np.array(1, dtype=np.int64), window_size=np.array(1, dtype=np.int64))
    _refused(saved, 'exact', 'window')
    assert a['global_value'].shape[1] == 2


@pytest.mark.parametrize('change, words', [
    ({'window_targets': np.array([3, 1], dtype=np.int64)}, ('window_targets', 'increasing')),
    ({'window_targets': np.array([1, 1], dtype=np.int64)}, ('window_targets', 'increasing')),
    ({'window_size': np.array(1, dtype=np.int64)}, ('window_targets',)),
    ({'window_size': np.array(0, dtype=np.int64)}, ('window_size',)),
    ({'window_size': np.array(17, dtype=np.int64)}, ('window_size',)),
    ({'window_targets': np.array([0, 4], dtype=np.int64)}, ('window_targets', 'outside')),
])
def test_a_bad_approx_window_refused(approx_policy, tmp_path, change, words):
    path = save_policy(approx_policy, tmp_path / 'approx.npz')
    _rewrite(path, **change)
    _refused(path, *words)


def test_an_approx_tail_inside_its_window_refused(approx_policy, tmp_path):
    path = save_policy(approx_policy, tmp_path / 'approx.npz')
    first = int(approx_policy.arrays['window_targets'][0])
    _rewrite(path, tail_target=np.array(first, dtype=np.int64))
    _refused(path, 'tail_target')
