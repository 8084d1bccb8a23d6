"""
Mission files and presets (``mission/config.py``, ``presets``, ``scenarios``, ``cli``).

The presets and the scenarios that make them, the canonical YAML and its sha256, files
that are not a mission at all, the ``activeloc config`` CLI, and where presets are found
in installed layouts. Missions are loaded from presets or from YAML written to tmp_path
(the minimal mission and its variants: conftest ``minimal_mission``, ``mission_with``,
``write_yaml``). Plain pytest, no rclpy. The rules for each field:
``test_mission_validation.py``.
"""

import copy
import dataclasses
import math
import pathlib
import pickle
import sys

from activeloc_ros import cli
from activeloc_ros.mission import config
from activeloc_ros.mission import presets
from activeloc_ros.mission import scenarios
from activeloc_ros.mission.config import MissionError
import numpy as np
import pytest
import yaml

HEX_ROW = 50.0 * math.sqrt(3.0)


# --- presets and scenarios -------------------------------------------------------------------
def test_presets_are_listed_and_resolved():
    assert {'hex10', 'paper_single'} <= set(config.list_presets())
    assert config.preset_path('hex10').name == 'hex10.yaml'
    assert config.load_mission().source == 'preset:hex10'


def _assert_paper_settings(mission):
    s, g, c = mission.sensor, mission.grid, mission.cov_space
    assert (s.image_width_px, s.baseline_m, s.pixel_sigma_px, s.min_disparity_px) == (
        1024.0, 0.05, 1.0, 1.0)
    assert s.fov_rad == math.radians(70.0)
    assert (g.radius_m, g.rings, g.bearings) == (36.0, 10, 10)
    assert (c.n_lambda, c.n_alpha, c.n_theta, c.kappa_lambda, c.kappa_alpha) == (
        10, 10, 15, 15.0, 12.0)
    assert mission.planner.gamma_local == 0.9
    # f * b / R ~= 1 px: the outer ring is at the sensing limit.
    assert s.focal_px * s.baseline_m / g.radius_m == pytest.approx(1.0, abs=0.02)
    for t in mission.targets:
        np.testing.assert_array_equal(t.prior_cov, 100.0 * np.eye(2))
        assert not t.prior_cov.flags.writeable
        offset = np.linalg.solve(np.linalg.cholesky(t.prior_cov), t.true_position - t.prior_mean)
        assert np.linalg.norm(offset) <= 1.5


def test_paper_single_matches_design():
    m = config.load_mission('paper_single')
    _assert_paper_settings(m)
    assert m.name == 'paper_single' and m.source == 'preset:paper_single'
    assert [t.name for t in m.targets] == ['target0']
    np.testing.assert_array_equal(m.targets[0].prior_mean, [0.0, 0.0])
    np.testing.assert_array_equal(m.robot.start, [36.0, 0.0])
    assert m.robot.start_yaw == math.pi
    assert m.planner.rho == 5e-3
    assert m.planner.rho_sweep == (5e-2, 5e-3, 5e-4)
    assert m.planner.gamma_global == 0.9999
    assert not m.robot.start.flags.writeable


def test_hex10_matches_design():
    m = config.load_mission('hex10')
    _assert_paper_settings(m)
    assert [t.name for t in m.targets] == [f't{i}' for i in range(10)]
    assert (m.planner.rho, m.planner.gamma_global) == (5e-4, 0.9999)
    np.testing.assert_array_equal(m.robot.start, [-50.0, 0.0])
    assert m.robot.start_yaw == 0.0
    means = np.array([t.prior_mean for t in m.targets])
    expected = [(x, 0.0) for x in (0, 100, 200, 300)] + [
        (x, y) for y in (HEX_ROW, -HEX_ROW) for x in (50, 150, 250)]
    assert sorted(map(tuple, np.round(means, 4))) == sorted(
        (float(x), round(y, 4)) for x, y in expected)
    # 100 m spacing: every nearest-neighbour distance is 100 m.
    d = np.linalg.norm(means[:, None] - means[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    np.testing.assert_allclose(d.min(axis=1), 100.0, atol=1e-5)
    # 50 m outside the lattice on the -x side.
    assert means[:, 0].min() - m.robot.start[0] == 50.0


def test_preset_true_positions_are_the_documented_draws():
    hex10 = config.load_mission('hex10')
    np.testing.assert_allclose(
        scenarios.make_hex_mission(10, seed=0).targets[3].true_position,
        hex10.targets[3].true_position, atol=0)
    single = config.load_mission('paper_single')
    t = single.targets[0]
    np.testing.assert_array_equal(
        scenarios.draw_true_positions([t.prior_mean], [t.prior_cov], seed=1)[0],
        t.true_position)


def test_make_hex_mission_reproduces_hex10():
    hex10 = config.load_mission('hex10')
    made = scenarios.make_hex_mission(10, seed=0)
    assert made.sha256 == hex10.sha256
    assert made.source.startswith('make_hex_mission(')


@pytest.mark.parametrize('m', [1, 2, 5, 16, 20])
def test_make_hex_mission_sizes(m):
    mission = scenarios.make_hex_mission(m, seed=3, rho=5e-3)
    assert mission.n_targets == m and mission.name == f'hex{m}'
    assert mission.planner.rho == 5e-3
    means = np.array([t.prior_mean for t in mission.targets])
    assert len({tuple(p) for p in means}) == m
    if m > 1:
        d = np.linalg.norm(means[:, None] - means[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        np.testing.assert_allclose(d.min(axis=1), 100.0, atol=1e-5)
    assert mission.robot.start[0] == means[:, 0].min() - 50.0
    for t in mission.targets:
        assert np.linalg.norm(t.true_position - t.prior_mean) <= 15.0


def test_hex_lattice_prefixes_are_compact():
    points = scenarios.hex_lattice(16)
    np.testing.assert_array_equal(points[:10], scenarios.hex_lattice(10))
    radii = np.linalg.norm(points - [150.0, 0.0], axis=1)
    assert np.all(np.diff(radii) >= -1e-6)
    with pytest.raises(ValueError):
        scenarios.hex_lattice(0)


def test_make_hex_mission_rejects_too_many_targets():
    with pytest.raises(MissionError, match='targets'):
        scenarios.make_hex_mission(config.MAX_TARGETS + 1)


# --- canonical YAML and sha256 ---------------------------------------------------------------
@pytest.mark.parametrize('name', ['hex10', 'paper_single'])
def test_canonical_round_trip(name):
    m = config.load_mission(name)
    assert m.canonical_yaml == config.dump_mission(m)
    again = config.load_mission_text(m.canonical_yaml)
    assert again.canonical_yaml == m.canonical_yaml and again.sha256 == m.sha256
    data = yaml.safe_load(m.canonical_yaml)
    assert list(data) == sorted(data)
    assert data['sensor']['fov_deg'] == 70.0
    assert data['targets'][0]['grid'] is None


def test_minimal_file_gets_every_default_explicit(write_yaml, minimal_mission, tmp_path):
    m = config.load_mission(str(write_yaml(minimal_mission)))
    data = yaml.safe_load(m.canonical_yaml)
    assert set(data) == {'name', 'sensor', 'grid', 'covariance_space', 'planner', 'robot',
                         'targets'}
    assert data['planner'] == {'rho': 5e-4, 'gamma_local': 0.9, 'gamma_global': 0.9999,
                               'rho_sweep': [], 'max_misses': 60}
    assert data['robot']['start'] == [36.0, 0.0]
    assert data['targets'][0]['true_position'] is None
    assert m.targets[0].true_position is None
    assert m.source == str(tmp_path / 'mission.yaml')


def test_round_trip_of_awkward_floats(mission_with, write_yaml):
    data = mission_with([
        (('sensor', 'fov_deg'), 61.123456789012345),
        (('planner', 'rho'), 1e-300),
        (('robot', 'start'), [0.1 + 0.2, -1e16]),
        (('grid', 'radius_m'), 1 / 3),
    ])
    data['targets'][1]['grid'] = {'radius_m': 12.5}
    m = config.load_mission(str(write_yaml(data)))
    again = config.load_mission_text(m.canonical_yaml)
    assert again.canonical_yaml == m.canonical_yaml
    assert again.sensor.fov_rad == m.sensor.fov_rad
    assert again.robot.start[0] == 0.1 + 0.2
    assert again.target_grid(1).radius_m == 12.5 and again.targets[0].grid is None


def test_sha256_is_stable_and_tracks_content(write_yaml, minimal_mission, mission_with):
    a = config.load_mission(str(write_yaml(minimal_mission, 'a.yaml')))
    b = config.load_mission(str(write_yaml(minimal_mission, 'b.yaml')))
    assert a.sha256 == b.sha256
    assert len(a.sha256) == 64
    # Comments, key order and explicit defaults do not change the mission.
    text = ('# comment\n' + yaml.safe_dump(minimal_mission, sort_keys=False)
            + 'planner: {rho: 5e-4}\n')
    assert config.load_mission_text(text).sha256 == a.sha256
    c = config.load_mission(str(write_yaml(mission_with([(('planner', 'rho'), 6e-4)]))))
    assert c.sha256 != a.sha256
    d = copy.deepcopy(minimal_mission)
    d['targets'][1]['true_position'] = [101.0, -2.000001]
    assert config.mission_from_dict(d, 'd').sha256 != a.sha256


def test_seal_mission_refreshes_digest():
    m = config.load_mission('hex10')
    changed = dataclasses.replace(m, planner=dataclasses.replace(m.planner, rho=5e-3))
    sealed = config.seal_mission(changed)
    assert sealed.planner.rho == 5e-3 and sealed.sha256 != m.sha256
    assert sealed.source == 'preset:hex10'
    bad = dataclasses.replace(m, planner=dataclasses.replace(m.planner, rho=2.0))
    with pytest.raises(MissionError, match='planner.rho'):
        config.seal_mission(bad)


def test_yaml12_floats_are_numbers(minimal_mission):
    m = config.load_mission_text(yaml.safe_dump(minimal_mission) + 'planner: {rho: 5e-3}\n')
    assert m.planner.rho == 5e-3


def test_mission_name_with_a_next_line_character_round_trips(mission_with):
    # U+0085 (NEL) used to come back from the canonical YAML as a space ('a b'), so the
    # canonical text described another mission; it is written double-quoted ("\N") now.
    m = config.load_mission_text(yaml.safe_dump(mission_with([(('name',), 'a\x85b')])))
    assert m.name == 'a\x85b'
    again = config.load_mission_text(m.canonical_yaml)
    assert (again.name, again.sha256) == ('a\x85b', m.sha256)


def test_target_grid_override_keeps_mission_grid_counts(mission_with, write_yaml):
    data = mission_with([(('grid',), {'radius_m': 50.0, 'rings': 4})])
    data['targets'][0]['grid'] = {}
    data['targets'][1]['grid'] = {'radius_m': 20.0}
    m = config.load_mission(str(write_yaml(data)))
    assert m.targets[0].grid is None and m.target_grid(0).radius_m == 50.0
    assert m.target_grid(1).radius_m == 20.0 and m.target_grid(1).rings == 4


# --- files that are not a mission ------------------------------------------------------------
def test_duplicate_yaml_key(write_yaml, minimal_mission):
    path = write_yaml(yaml.safe_dump(minimal_mission) + 'name: again\n')
    with pytest.raises(MissionError, match='duplicate key') as info:
        config.load_mission(str(path))
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    path = tmp_path / 'absent.yaml'
    with pytest.raises(MissionError, match='does not exist') as info:
        config.load_mission(str(path))
    assert str(info.value).startswith(str(path))


def test_not_yaml(write_yaml):
    path = write_yaml('name: [unclosed\n  targets: {{\n')
    with pytest.raises(MissionError, match='not valid YAML') as info:
        config.load_mission(str(path))
    assert str(info.value).startswith(str(path))


def test_binary_file(tmp_path):
    path = tmp_path / 'binary.yaml'
    path.write_bytes(b'\xff\xfe\x00\x81')
    with pytest.raises(MissionError, match=str(path)):
        config.load_mission(str(path))


@pytest.mark.parametrize('text', ['- a\n- b\n', '42\n', ''])
def test_yaml_not_a_mapping(write_yaml, text):
    path = write_yaml(text)
    with pytest.raises(MissionError, match='mapping') as info:
        config.load_mission(str(path))
    assert str(info.value).startswith(str(path))


def test_unknown_preset():
    with pytest.raises(MissionError, match='unknown preset'):
        config.load_mission('no_such_preset')


def test_mission_error_parts_and_pickling():
    error = MissionError('a.yaml', 'grid.rings', 'must be >= 1, got 0')
    assert str(error) == 'a.yaml: grid.rings: must be >= 1, got 0'
    assert error.source == 'a.yaml' and error.field == 'grid.rings'
    assert error.reason == 'must be >= 1, got 0'
    assert str(pickle.loads(pickle.dumps(error))) == str(error)
    assert isinstance(error, ValueError)


# --- CLI -------------------------------------------------------------------------------------
def test_cli_config_show(capsys):
    assert cli.main(['config', 'show', 'hex10']) == 0
    out = capsys.readouterr().out
    hex10 = config.load_mission('hex10')
    assert '# source: preset:hex10' in out
    assert f'# sha256: {hex10.sha256}' in out
    assert out.endswith(hex10.canonical_yaml)
    # The output is itself a mission file with the same digest.
    assert config.load_mission_text(out).sha256 == hex10.sha256


def test_cli_config_show_file_and_default(write_yaml, minimal_mission, capsys):
    path = write_yaml(minimal_mission)
    assert cli.main(['config', 'show', str(path)]) == 0
    assert f'# source: {path}' in capsys.readouterr().out
    assert cli.main(['config', 'show']) == 0
    assert '# source: preset:hex10' in capsys.readouterr().out


def test_cli_config_list(capsys):
    assert cli.main(['config', 'list']) == 0
    names = [line.split()[0] for line in capsys.readouterr().out.splitlines()]
    assert {'hex10', 'paper_single'} <= set(names)


def test_cli_bad_file_exits_2(write_yaml, mission_with, capsys):
    path = write_yaml(mission_with([(('sensor', 'baseline_m'), -0.05)]))
    assert cli.main(['config', 'show', str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    assert captured.err == f'error: {path}: sensor.baseline_m: must be > 0, got -0.05\n'
    assert 'Traceback' not in captured.err


def test_cli_help_and_usage_errors(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(['--help'])
    assert info.value.code == 0
    assert 'config' in capsys.readouterr().out
    with pytest.raises(SystemExit) as info:
        cli.main([])
    assert info.value.code == 2


# --- preset resolution in installed layouts --------------------------------------------------
def _fake_install(root, names=('hex10',)):
    directory = root / 'share' / 'activeloc_ros' / 'config'
    directory.mkdir(parents=True)
    for name in names:
        (directory / f'{name}.yaml').write_text(
            config.preset_path(name).read_text(encoding='utf-8'), encoding='utf-8')
    return directory


def test_presets_resolve_from_sys_prefix(tmp_path, monkeypatch):
    directory = _fake_install(tmp_path / 'prefix')
    monkeypatch.setattr(presets, '_source_tree_config_dir', lambda: None)
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    monkeypatch.setattr(sys, 'prefix', str(tmp_path / 'prefix'))
    assert config.preset_path('hex10') == directory.resolve() / 'hex10.yaml'
    assert config.load_mission('hex10').source == 'preset:hex10'


def test_presets_resolve_from_ament_index(tmp_path, monkeypatch):
    pytest.importorskip('ament_index_python')
    directory = _fake_install(tmp_path / 'ament')
    index = tmp_path / 'ament' / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'activeloc_ros').write_text('', encoding='utf-8')
    monkeypatch.setattr(presets, '_source_tree_config_dir', lambda: None)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path / 'ament'))
    assert config.preset_dirs()[0] == directory.resolve()
    assert config.preset_path('hex10') == directory.resolve() / 'hex10.yaml'


def test_source_tree_comes_first_when_running_from_it(tmp_path, monkeypatch):
    _fake_install(tmp_path / 'prefix')
    monkeypatch.setattr(sys, 'prefix', str(tmp_path / 'prefix'))
    source_tree = pathlib.Path(config.__file__).resolve().parents[2] / 'config'
    assert config.preset_dirs()[0] == source_tree.resolve()
