"""
The rules for each field of a mission file (``mission/config.py`` and ``mission/fields``).

Each invalid value, missing or unknown key, wrong type, duplicate or bad name and boundary
value is refused with a MissionError that names the file and the field; values just inside
the bounds are kept exactly. Every case is the minimal mission (conftest
``minimal_mission``) with one change, written to tmp_path and loaded. Plain pytest, no
rclpy. Loading, presets, canonical YAML and the CLI: ``test_mission_config.py``.
"""

import copy
import math

from activeloc_ros.mission import config
from activeloc_ros.mission.config import MissionError
import pytest
import yaml


@pytest.fixture
def expect_error(write_yaml):
    """Return check(data, field, reason_part=''): loading data fails naming file and field."""
    def check(data, field, reason_part=''):
        path = write_yaml(data)
        with pytest.raises(MissionError) as info:
            config.load_mission(str(path))
        message = str(info.value)
        assert message.startswith(f'{path}: ')
        assert f': {field}: ' in message
        assert reason_part in message
        return message

    return check


@pytest.fixture
def target_with(minimal_mission):
    """Return changed(key, value, index=1): the minimal mission with targets[index][key] set."""
    def changed(key, value, index=1):
        data = copy.deepcopy(minimal_mission)
        data['targets'][index][key] = value
        return data

    return changed


def test_negative_baseline(expect_error, mission_with):
    message = expect_error(mission_with([(('sensor', 'baseline_m'), -0.05)]),
                           'sensor.baseline_m', 'must be > 0, got -0.05')
    assert message.endswith('sensor.baseline_m: must be > 0, got -0.05')


@pytest.mark.parametrize('fov', [180, 180.0, 250.0, 0])
def test_fov_out_of_range(expect_error, mission_with, fov):
    expect_error(mission_with([(('sensor', 'fov_deg'), fov)]), 'sensor.fov_deg')


def test_prior_not_positive_definite(expect_error, target_with):
    expect_error(target_with('prior_cov', [[1.0, 2.0], [2.0, 1.0]]),
                 'targets[1].prior_cov', 'positive definite')


def test_prior_not_symmetric(expect_error, target_with):
    expect_error(target_with('prior_cov', [[4.0, 1.0], [1.1, 9.0]]),
                 'targets[1].prior_cov', 'symmetric')


def test_prior_nearly_symmetric_is_symmetrized(write_yaml, target_with):
    m = config.load_mission(str(write_yaml(
        target_with('prior_cov', [[4.0, 1.0], [1.0 + 1e-12, 9.0]]))))
    assert m.targets[1].prior_cov[0, 1] == m.targets[1].prior_cov[1, 0]


@pytest.mark.parametrize('bad', ['.nan', '.inf', '-.inf'])
def test_prior_not_finite(minimal_mission, expect_error, bad):
    text = yaml.safe_dump(minimal_mission).replace('- 9.0', f'- {bad}')
    assert bad in text
    expect_error(text, 'targets[1].prior_cov[1][1]', 'finite')


def test_true_position_not_finite(minimal_mission, expect_error):
    text = yaml.safe_dump(minimal_mission).replace('- -2.0', '- .nan')
    expect_error(text, 'targets[1].true_position[1]', 'finite')


def test_duplicate_target_names(expect_error, target_with):
    expect_error(target_with('name', 'a'), 'targets[1].name', 'duplicate')


@pytest.mark.parametrize('name', ['1abc', 'with space', 'dash-ed', 'a/b', ''])
def test_bad_target_name(expect_error, target_with, name):
    expect_error(target_with('name', name), 'targets[1].name')


def test_unknown_key_top_level(expect_error, mission_with):
    expect_error(mission_with([(('sensors',), {})]), 'sensors', 'unknown key')


def test_unknown_key_nested(expect_error, mission_with, target_with):
    expect_error(mission_with([(('grid', 'radius'), 3.0)]), 'grid.radius',
                 'unknown key')
    expect_error(target_with('prior_sigma', 3.0), 'targets[1].prior_sigma',
                 'unknown key')
    expect_error(target_with('grid', {'rings': 3}), 'targets[1].grid.rings',
                 'unknown key')


def test_string_for_number(expect_error, mission_with):
    expect_error(mission_with([(('grid', 'radius_m'), '36.0')]), 'grid.radius_m',
                 'must be a number, got str')


def test_bool_for_number(expect_error, mission_with):
    expect_error(mission_with([(('planner', 'rho'), True)]), 'planner.rho',
                 'must be a number, got bool')
    expect_error(mission_with([(('grid', 'rings'), True)]), 'grid.rings',
                 'must be an integer, got bool')


def test_float_for_int(expect_error, mission_with):
    expect_error(mission_with([(('grid', 'rings'), 10.0)]), 'grid.rings',
                 'must be an integer, got float 10.0')


def test_null_section_and_wrong_shapes(expect_error, mission_with, target_with):
    expect_error(mission_with([(('sensor',), None)]), 'sensor', 'mapping')
    expect_error(mission_with([(('robot', 'start'), [1.0])]), 'robot.start',
                 'exactly 2')
    expect_error(target_with('prior_mean', 'here'), 'targets[1].prior_mean',
                 'must be a list')


def test_other_ranges(expect_error, mission_with):
    expect_error(mission_with([(('planner', 'gamma_local'), 1.0)]),
                 'planner.gamma_local', '< 1')
    expect_error(mission_with([(('planner', 'rho_sweep'), [0.5, 1.5])]),
                 'planner.rho_sweep[1]', '<= 1')
    expect_error(mission_with([(('planner', 'max_misses'), 0)]), 'planner.max_misses',
                 '>= 1')
    expect_error(mission_with([(('covariance_space', 'n_theta'), -2)]),
                 'covariance_space.n_theta', '>= 1')


# Boundary values the rules imply (config module docstring): each rejected by the field's
# name. Open bounds: 0 < gamma < 1, 0 < fov_deg < 180 and every '> 0' field; closed ones:
# 0 <= rho <= 1 (and each rho_sweep entry); counts are ints >= 1.
BOUNDARY_REJECTED = [
    ('planner', 'gamma_local', 0, '> 0, got 0'),
    ('planner', 'gamma_local', 0.0, '> 0, got 0.0'),
    ('planner', 'gamma_local', -0.5, '> 0'),
    ('planner', 'gamma_global', 0, '> 0, got 0'),
    ('planner', 'gamma_global', 0.0, '> 0, got 0.0'),
    ('planner', 'gamma_global', 1, '< 1, got 1'),
    ('planner', 'gamma_global', 1.0, '< 1, got 1.0'),
    ('planner', 'rho', -1e-300, '>= 0'),
    ('planner', 'rho', math.nextafter(1.0, 2.0), '<= 1'),
    ('planner', 'max_misses', -1, '>= 1'),
    ('sensor', 'image_width_px', 0, '> 0'),
    ('sensor', 'baseline_m', 0.0, '> 0'),
    ('sensor', 'pixel_sigma_px', 0, '> 0'),
    ('sensor', 'min_disparity_px', -0.0, '> 0'),
    ('sensor', 'fov_deg', -1e-9, '> 0'),
    ('sensor', 'fov_deg', math.nextafter(180.0, 200.0), '< 180'),
    # > 0 but degenerate in double precision: 0 rad, or an infinite focal length.
    ('sensor', 'fov_deg', 5e-324, 'focal length'),
    ('sensor', 'fov_deg', 1e-308, 'focal length'),
    ('grid', 'radius_m', 0, '> 0'),
    ('grid', 'rings', 0, '>= 1'),
    ('grid', 'bearings', 0, '>= 1'),
    ('covariance_space', 'n_lambda', 0, '>= 1'),
    ('covariance_space', 'n_alpha', 0, '>= 1'),
    ('covariance_space', 'kappa_lambda', 0.0, '> 0'),
    ('covariance_space', 'kappa_alpha', -1.0, '> 0'),
    ('robot', 'max_speed_mps', 0.0, '> 0'),
]


@pytest.mark.parametrize('section, key, value, reason', BOUNDARY_REJECTED,
                         ids=[f'{c[0]}.{c[1]}={c[2]!r}' for c in BOUNDARY_REJECTED])
def test_boundary_values_are_rejected_by_name(expect_error, mission_with, section, key, value,
                                              reason):
    expect_error(mission_with([((section, key), value)]), f'{section}.{key}', reason)


def test_rho_sweep_entries_have_the_bounds_of_rho(expect_error, mission_with):
    expect_error(mission_with([(('planner', 'rho_sweep'), [0.5, -1e-9])]),
                 'planner.rho_sweep[1]', '>= 0')
    expect_error(mission_with([(('planner', 'rho_sweep'), [1.5])]),
                 'planner.rho_sweep[0]', '<= 1')


def test_per_target_grid_radius_must_be_positive(expect_error, target_with):
    expect_error(target_with('grid', {'radius_m': 0.0}),
                 'targets[1].grid.radius_m', '> 0')


def test_values_just_inside_the_bounds_are_kept_exactly(mission_with, write_yaml):
    tiny = 5e-324  # the smallest positive double
    below_one = math.nextafter(1.0, 0.0)
    data = mission_with([
        (('planner', 'gamma_local'), tiny), (('planner', 'gamma_global'), below_one),
        (('planner', 'rho'), 1), (('planner', 'rho_sweep'), [0, 1.0, 0.0]),
        (('planner', 'max_misses'), 1), (('grid', 'rings'), 1), (('grid', 'bearings'), 1),
        (('sensor', 'fov_deg'), math.nextafter(180.0, 0)), (('sensor', 'baseline_m'), tiny),
        (('robot', 'max_speed_mps'), tiny)])
    m = config.load_mission(str(write_yaml(data)))
    assert (m.planner.gamma_local, m.planner.gamma_global) == (tiny, below_one)
    assert m.planner.rho == 1.0 and m.planner.rho_sweep == (0.0, 1.0, 0.0)
    assert (m.planner.max_misses, m.grid.rings, m.grid.bearings) == (1, 1, 1)
    assert m.sensor.fov_rad == math.radians(math.nextafter(180.0, 0)) < math.pi
    assert (m.sensor.baseline_m, m.robot.max_speed_mps) == (tiny, tiny)
    zero = config.load_mission(str(write_yaml(mission_with([(('planner', 'rho'), 0)]))))
    assert zero.planner.rho == 0.0 and type(zero.planner.rho) is float


@pytest.mark.parametrize('text', ['.nan', '.NaN', '.inf', '-.inf', '+.inf'])
def test_start_yaw_not_finite(mission_with, expect_error, text):
    data = yaml.safe_dump(mission_with([(('robot', 'start_yaw'), 0.25)]))
    assert 'start_yaw: 0.25' in data
    expect_error(data.replace('start_yaw: 0.25', f'start_yaw: {text}'),
                 'robot.start_yaw', 'must be finite')


@pytest.mark.parametrize('value, words', [
    ('0.0', 'must be a number, got str'), (True, 'must be a number, got bool'),
    (None, 'must be a number, got null'), ([0.0], 'must be a number, got list'),
    ({'rad': 0.0}, 'must be a number, got mapping'),
])
def test_start_yaw_of_the_wrong_type(expect_error, mission_with, value, words):
    expect_error(mission_with([(('robot', 'start_yaw'), value)]), 'robot.start_yaw',
                 words)


def test_start_yaw_is_any_finite_number(mission_with, write_yaml):
    for value in (-7, 0, 2 * math.pi + 0.5, -1e300):
        data = mission_with([(('robot', 'start_yaw'), value)])
        m = config.load_mission(str(write_yaml(data)))
        assert m.robot.start_yaw == float(value) and type(m.robot.start_yaw) is float


def test_missing_targets(expect_error):
    expect_error({'name': 'x'}, 'targets', 'required')


def test_missing_name(expect_error, minimal_mission):
    expect_error({'targets': minimal_mission['targets']}, 'name', 'required')


def test_empty_targets(expect_error, mission_with):
    expect_error(mission_with([(('targets',), [])]), 'targets', 'at least one')


def test_too_many_targets(expect_error, mission_with):
    targets = [{'name': f't{i}', 'prior_mean': [i, 0], 'prior_cov': [[1, 0], [0, 1]]}
               for i in range(201)]
    expect_error(mission_with([(('targets',), targets)]), 'targets', 'at most 200')


def test_two_hundred_targets_are_accepted(mission_with):
    from activeloc_ros.mission.config import mission_from_dict
    targets = [{'name': f't{i}', 'prior_mean': [100.0 * i, 0], 'prior_cov': [[1, 0], [0, 1]]}
               for i in range(200)]
    assert mission_from_dict(mission_with([(('targets',), targets)]), 'm200').n_targets == 200
