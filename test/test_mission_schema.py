"""
The mission schema has one source: the field specs on the model dataclasses.

Pinned here, independently of the code: the canonical text of a small mission and the presets'
sha256 (policy files embed them), the generated schema table in docs/config_schema.md, and,
on a copy of the package with one field added to the model, that this one edit reaches
validation, the canonical YAML and the docs table. Also: mission files and the Kalman filter
share one positive-definite rule.
"""

import dataclasses
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys

from activeloc_ros.estimation.kalman import check_cov, FilterInputError
from activeloc_ros.mission import config, schema_doc
from activeloc_ros.mission.config import MissionError
import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
DOCS = REPO / 'docs' / 'config_schema.md'

# What the code before the schema refactor computed (commit 6ccb983), with one deliberate
# change since: max_misses 15 -> 60 when misses became measurements (the search gives a
# target up, max_misses is only a safety bound). A changed canonical text orphans every
# policy file made before it.
PRESET_SHA256 = {
    'hex10': '713e3a0a91f87a7018c42a0a59f7a168ca25f01ad227edfa79d2a8f4d128c204',
    'paper_single': '829501ee4040897ded136b48443bfca75e82265e365845dfe0fb69ffc781e7ff',
}

PINNED_INPUT = """\
name: pinned
sensor: {fov_deg: 61.123456789012345, image_width_px: 640}
planner: {rho: 5e-4, rho_sweep: [1e-300, 0.1], max_misses: 3}
grid: {radius_m: 20.0, rings: 2, bearings: 4}
targets:
  - name: a
    prior_mean: [0.1, -1e16]
    prior_cov: [[4, 1], [1, 9]]
    grid: {radius_m: 12.5}
  - name: b
    prior_mean: [30, 0]
    prior_cov: [[2.0, 0.0], [0.0, 2.0]]
    true_position: [30.5, 0.3333333333333333]
    grid: {radius_m: 20.0}
"""

# The canonical dump of PINNED_INPUT, as the code before the refactor wrote it.
PINNED_CANONICAL = """\
covariance_space:
  kappa_alpha: 12.0
  kappa_lambda: 15.0
  n_alpha: 10
  n_lambda: 10
  n_theta: 15
grid:
  bearings: 4
  radius_m: 20.0
  rings: 2
name: pinned
planner:
  gamma_global: 0.9999
  gamma_local: 0.9
  max_misses: 3
  rho: 0.0005
  rho_sweep: [1.0e-300, 0.1]
robot:
  max_speed_mps: 2.0
  start: [12.6, -1.0e+16]
  start_yaw: 0.0
sensor:
  baseline_m: 0.05
  fov_deg: 61.12345678901234
  image_width_px: 640.0
  min_disparity_px: 1.0
  pixel_sigma_px: 1.0
targets:
  - grid:
      radius_m: 12.5
    name: a
    prior_cov: [[4.0, 1.0], [1.0, 9.0]]
    prior_mean: [0.1, -1.0e+16]
    true_position: null
  - grid: null
    name: b
    prior_cov: [[2.0, 0.0], [0.0, 2.0]]
    prior_mean: [30.0, 0.0]
    true_position: [30.5, 0.3333333333333333]
"""
PINNED_SHA256 = '316610e94348dd548664b81967f0d31dadb72270de33b10d9e13e3b1e56b515a'


# ---------------------------------------------------------------------------------------------
# the canonical text is unchanged


@pytest.mark.parametrize('name', sorted(PRESET_SHA256))
def test_preset_sha256_is_unchanged(name):
    assert config.load_mission(name).sha256 == PRESET_SHA256[name]


def test_canonical_text_of_a_small_mission_is_pinned():
    mission = config.load_mission_text(PINNED_INPUT, 'pinned.yaml')
    assert mission.canonical_yaml == PINNED_CANONICAL
    assert mission.sha256 == PINNED_SHA256
    assert config.load_mission_text(PINNED_CANONICAL).canonical_yaml == PINNED_CANONICAL


# ---------------------------------------------------------------------------------------------
# the docs


def test_docs_schema_table_is_the_generated_one():
    committed = schema_doc.generated_section(DOCS.read_text(encoding='utf-8'))
    assert committed == schema_doc.render_table(), (
        'docs/config_schema.md is out of date: run '
        '"python -m activeloc_ros.mission.schema_doc --update docs/config_schema.md"')


def test_docs_table_has_a_row_per_key():
    table = schema_doc.render_table()
    keys = re.findall(r'^\| `([^`]+)` \|', table, flags=re.MULTILINE)
    assert len(keys) == len(set(keys))
    assert {'name', 'sensor.fov_deg', 'covariance_space.n_theta', 'planner.rho_sweep',
            'robot.start', 'targets[].prior_cov', 'targets[].grid.radius_m'} <= set(keys)
    assert '| `grid.rings` | int | >= 1 | `10` | number of rings N_r |' in table


def test_docs_example_mission_loads():
    text = DOCS.read_text(encoding='utf-8')
    example = re.search(r'```yaml\n(.*?)```', text, flags=re.DOTALL).group(1)
    mission = config.load_mission_text(example, 'docs example')
    assert mission.n_targets == 2 and mission.planner.rho == 5e-4


def test_schema_doc_update_rewrites_only_the_table(tmp_path, capsys):
    document = tmp_path / 'doc.md'
    document.write_text(f'intro\n{schema_doc.BEGIN}\nstale\n{schema_doc.END}\noutro\n',
                        encoding='utf-8')
    assert schema_doc.main(['--update', str(document)]) == 0
    text = document.read_text(encoding='utf-8')
    assert text.startswith(f'intro\n{schema_doc.BEGIN}\n| key |')
    assert text.endswith(f'{schema_doc.END}\noutro\n') and 'stale' not in text
    assert schema_doc.generated_section(text) == schema_doc.render_table()
    assert schema_doc.main([]) == 0
    assert capsys.readouterr().out == schema_doc.render_table()
    document.write_text('no markers\n', encoding='utf-8')
    assert schema_doc.main(['--update', str(document)]) == 2
    assert 'markers' in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# one edit to the model is the whole change

DUMMY_ANCHOR = "'(the search gives a target up earlier, once it is searched out)')\n"
DUMMY_FIELD = "    dummy_gain: float = fields.number(2.5, low=0, low_open=True, doc='a dummy')\n"

DUMMY_PROBE = r"""
import json, yaml
from activeloc_ros.mission import config, model, schema_doc

assert model.__file__.startswith(TMP), model.__file__
base = {'name': 'probe', 'targets': [
    {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[1.0, 0.0], [0.0, 1.0]]}]}


def error(planner):
    try:
        config.mission_from_dict(dict(base, planner=planner), 'probe.yaml')
    except config.MissionError as exc:
        return str(exc)
    return None


default = config.mission_from_dict(base, 'probe.yaml')
given = config.mission_from_dict(dict(base, planner={'dummy_gain': 7.5}), 'probe.yaml')
docs = open(DOCS, encoding='utf-8').read()
print(json.dumps({
    'negative': error({'dummy_gain': -1}),
    'string': error({'dummy_gain': '7'}),
    'unknown': error({'dummy_gainz': 1.0}),
    'default': yaml.safe_load(default.canonical_yaml)['planner'].get('dummy_gain'),
    'given': yaml.safe_load(given.canonical_yaml)['planner'].get('dummy_gain'),
    'attribute': given.planner.dummy_gain,
    'round_trip': config.load_mission_text(given.canonical_yaml).sha256 == given.sha256,
    'table': schema_doc.render_table(),
    'docs_current': schema_doc.generated_section(docs) == schema_doc.render_table(),
}))
"""


def _copy_package_with_dummy_field(root):
    """Copy the package, presets and docs under `root`; add DUMMY_FIELD to the model only."""
    ignore = shutil.ignore_patterns('__pycache__', '*.pyc')
    shutil.copytree(REPO / 'activeloc_ros', root / 'activeloc_ros', ignore=ignore)
    shutil.copytree(REPO / 'config', root / 'config')
    (root / 'docs').mkdir()
    shutil.copy(DOCS, root / 'docs' / DOCS.name)
    model = root / 'activeloc_ros' / 'mission' / 'model.py'
    source = model.read_text(encoding='utf-8')
    assert source.count(DUMMY_ANCHOR) == 1
    model.write_text(source.replace(DUMMY_ANCHOR, DUMMY_ANCHOR + DUMMY_FIELD),
                     encoding='utf-8')


def test_one_edit_to_the_schema_reaches_validation_dump_and_docs(tmp_path):
    _copy_package_with_dummy_field(tmp_path)
    probe = (f'TMP = {str(tmp_path)!r}\nDOCS = {str(tmp_path / "docs" / DOCS.name)!r}\n'
             + DUMMY_PROBE)
    env = dict(os.environ, PYTHONPATH=str(tmp_path), PYTHONDONTWRITEBYTECODE='1')
    done = subprocess.run([sys.executable, '-c', probe], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    seen = json.loads(done.stdout)
    # validated, with the field path
    assert seen['negative'] == 'probe.yaml: planner.dummy_gain: must be > 0, got -1.0'
    assert seen['string'] == "probe.yaml: planner.dummy_gain: must be a number, got str '7'"
    assert seen['unknown'].startswith('probe.yaml: planner.dummy_gainz: unknown key (allowed: '
                                      'dummy_gain, gamma_global, ')
    # dumped in the canonical YAML, default included, and read back
    assert (seen['default'], seen['given'], seen['attribute']) == (2.5, 7.5, 7.5)
    assert seen['round_trip']
    # documented in the generated table, which the committed docs then no longer match
    assert '| `planner.dummy_gain` | number | > 0 | `2.5` | a dummy |' in seen['table']
    assert not seen['docs_current']
    # and the real package is untouched
    assert 'dummy_gain' not in schema_doc.render_table()


# ---------------------------------------------------------------------------------------------
# one positive-definite rule

# Near-singular matrices on which the two checks disagreed before they were shared: the first
# passed the mission's closed-form test but fails Cholesky; the second passes Cholesky but its
# smallest eigenvalue and closed-form determinant are 0.
SPD_CASES = [
    ([[4.0, 1.0], [1.0, 9.0]], True),
    ([[1e-6, 0.0], [0.0, 1e6]], True),
    ([[1.0, 2.0], [2.0, 1.0]], False),
    ([[0.0, 0.0], [0.0, 0.0]], False),
    ([[307.8846524320815, 226.34536951377285], [226.34536951377285, 166.40071499383384]],
     False),
    ([[0.2276449511238527, -7.546697543049656], [-7.546697543049656, 250.18188861691914]],
     False),
]


def _mission_accepts(cov):
    data = {'name': 'spd', 'targets': [{'name': 'a', 'prior_mean': [0.0, 0.0],
                                        'prior_cov': cov}]}
    try:
        config.mission_from_dict(data, 'spd.yaml')
    except MissionError as exc:
        assert str(exc).startswith('spd.yaml: targets[0].prior_cov: must be positive definite, '
                                   'got eigenvalues ')
        return False
    return True


def _filter_accepts(cov):
    try:
        check_cov('prior covariance', cov)
    except FilterInputError as exc:
        assert str(exc).startswith('prior covariance must be positive definite, got [[')
        return False
    return True


@pytest.mark.parametrize('cov, expected', SPD_CASES)
def test_mission_and_filter_share_one_positive_definite_rule(cov, expected):
    assert _mission_accepts(cov) == _filter_accepts(cov) == expected


def test_symmetry_messages_keep_each_side_format():
    cov = [[4.0, 1.0], [1.1, 9.0]]
    with pytest.raises(MissionError) as info:
        config.mission_from_dict({'name': 'x', 'targets': [
            {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': cov}]}, 'x.yaml')
    assert str(info.value) == ('x.yaml: targets[0].prior_cov: must be symmetric, got '
                               'off-diagonal 1.0 != 1.1')
    with pytest.raises(FilterInputError) as info:
        check_cov('measurement covariance', cov)
    assert str(info.value) == 'measurement covariance must be symmetric, got ' + str(cov)
    np.testing.assert_array_equal(check_cov('q', [[4.0, 1.0], [1.0, 9.0]]),
                                  [[4.0, 1.0], [1.0, 9.0]])


# ---------------------------------------------------------------------------------------------
# sealing a mission built in code names the field


def test_seal_mission_names_the_field_it_cannot_write():
    hex10 = config.load_mission('hex10')
    no_start = dataclasses.replace(hex10, robot=dataclasses.replace(hex10.robot, start=None))
    with pytest.raises(MissionError, match=r'^preset:hex10: robot\.start: is None'):
        config.seal_mission(no_start)
    target = dataclasses.replace(hex10.targets[0],
                                 grid=dataclasses.replace(hex10.grid, rings=3))
    odd = dataclasses.replace(hex10, targets=(target,) + hex10.targets[1:])
    with pytest.raises(MissionError) as info:
        config.seal_mission(odd)
    assert str(info.value) == ('preset:hex10: targets[0].grid: may only change radius_m of '
                               'grid')
