"""
Mission YAML fuzzing (issue 6): a malformed mission is a MissionError, never a traceback.

Five hypothesis generators feed the loader: arbitrary text, YAML-ish token soup, random
nested structures (as mappings and as dumped YAML), valid missions with random mutations,
and random bytes in a file. Every input either loads into a Mission whose canonical YAML
loads back to the same sha256, or raises MissionError (a ValueError subclass) with a
message; any other exception fails the test. No rclpy. Plus regression cases for deeply
nested YAML, which raised RecursionError from PyYAML before yaml_io.parse_yaml caught it.
"""

import copy
import pathlib
import tempfile

from activeloc_ros.mission.config import (
    load_mission, load_mission_text, mission_from_dict, MissionError,
)
from activeloc_ros.mission.model import Mission
from hypothesis import given, HealthCheck, settings, strategies as st
import pytest
import yaml

EXAMPLES = 200
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])

VALID = {
    'name': 'fuzz',
    'sensor': {'image_width_px': 1024.0, 'fov_deg': 70.0, 'baseline_m': 0.05,
               'pixel_sigma_px': 1.0, 'min_disparity_px': 1.0},
    'grid': {'radius_m': 12.0, 'rings': 3, 'bearings': 6},
    'covariance_space': {'n_lambda': 6, 'n_alpha': 3, 'n_theta': 4, 'kappa_lambda': 15.0,
                         'kappa_alpha': 12.0},
    'planner': {'rho': 0.005, 'gamma_local': 0.9, 'gamma_global': 0.999,
                'rho_sweep': [0.05, 0.005], 'max_misses': 5},
    'robot': {'start': [-20.0, 0.0], 'start_yaw': 0.0, 'max_speed_mps': 2.0},
    'targets': [
        {'name': 'a', 'prior_mean': [0.0, 0.0], 'prior_cov': [[4.0, 0.0], [0.0, 4.0]],
         'true_position': [1.0, -1.0], 'grid': {'radius_m': 10.0}},
        {'name': 'b', 'prior_mean': [30.0, 0.0], 'prior_cov': [[4.0, 1.0], [1.0, 3.0]]},
    ],
}

SCALARS = (st.none() | st.booleans() | st.integers(-10 ** 30, 10 ** 30)
           | st.floats(allow_nan=True, allow_infinity=True)
           | st.sampled_from(['', 'a', '5e-4', '1e400', '.nan', 'null', 'true', '[]', '{}',
                              'x' * 200, '\u00e9t\u00e9', 't0', 'map'])
           | st.text(max_size=20))
KEYS = st.sampled_from(sorted({k for section in VALID.values() if isinstance(section, dict)
                               for k in section} | set(VALID) | {'prior_mean', 'prior_cov',
                                                                 'true_position', 'radius_m'}))
VALUES = st.recursive(
    SCALARS, lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(KEYS | st.text(max_size=8), inner, max_size=4), max_leaves=12)

TOKENS = st.sampled_from([
    'name:', 'name: fuzz', 'targets:', 'sensor:', 'grid:', 'planner:', 'robot:',
    'covariance_space:', 'rings: 3', 'bearings:', 'radius_m: 12', '- name: t0',
    'prior_mean:', 'prior_mean: [0, 0]', 'prior_cov: [[1, 0], [0, 1]]', 'true_position:',
    '- ', '  ', '    ', '\n', '\t', '[', ']', '{', '}', ',', ':', ': ', '1', '-1', '0.5',
    '1e-4', '5e-4', '1e400', '.nan', '.inf', '-.inf', '~', 'null', 'true', 'no', "'x'",
    '"y"', '"\\x00"', '&a ', '*a', '*b', '!!str ', '!!float ', '!!int ', '!!binary ',
    '!!set ', '!!omap ', '!!python/object:os.system ', '!!python/name:os.system ', '? ',
    '#', '|', '>', '---', '...', '%YAML 1.2', '%TAG ! tag:x,2000:', '2001-12-14', '0x1F',
    '0o17', '1_000', '<<: *a', '\u00e9', '\ufeff', '\\', '%', '@', '`',
])


def _outcome(load):
    """Run `load`; return 'ok' or 'error'. Anything but MissionError propagates."""
    try:
        mission = load()
    except MissionError as exc:
        assert isinstance(exc, ValueError)
        assert str(exc), 'a MissionError must say what is wrong'
        return 'error'
    assert isinstance(mission, Mission)
    # A mission that loads is canonical: its YAML loads back to the same digest.
    again = load_mission_text(mission.canonical_yaml, 'canonical')
    assert again.sha256 == mission.sha256
    return 'ok'


@FUZZ
@given(text=st.text(max_size=400))
def test_arbitrary_text(text):
    _outcome(lambda: load_mission_text(text, 'fuzz.yaml'))


@FUZZ
@given(tokens=st.lists(TOKENS, max_size=60))
def test_yaml_like_token_soup(tokens):
    _outcome(lambda: load_mission_text(''.join(tokens), 'fuzz.yaml'))


@FUZZ
@given(data=VALUES)
def test_random_nested_structures(data):
    _outcome(lambda: mission_from_dict(data, 'fuzz'))
    text = yaml.safe_dump(data, allow_unicode=True)
    _outcome(lambda: load_mission_text(text, 'fuzz.yaml'))


def _paths(node, prefix=()):
    """Yield the path (tuple of keys / indices) of every container entry under node."""
    if isinstance(node, dict):
        items = list(node.items())
    elif isinstance(node, list):
        items = list(enumerate(node))
    else:
        return
    for key, value in items:
        yield prefix + (key,)
        yield from _paths(value, prefix + (key,))


def _parent(data, path):
    for key in path[:-1]:
        data = data[key]
    return data


@st.composite
def mutated_missions(draw):
    """Return the valid mission with 1 to 4 random mutations (delete, replace, add, wrap)."""
    data = copy.deepcopy(VALID)
    for _ in range(draw(st.integers(1, 4))):
        paths = list(_paths(data))
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _parent(data, path), path[-1]
        op = draw(st.sampled_from(['delete', 'replace', 'replace', 'add_key', 'wrap',
                                   'duplicate']))
        if op == 'delete':
            del parent[key]
        elif op == 'replace':
            parent[key] = draw(VALUES)
        elif op == 'add_key' and isinstance(parent, dict):
            parent[draw(KEYS | st.text(max_size=8))] = draw(VALUES)
        elif op == 'wrap':
            parent[key] = [parent[key]] if draw(st.booleans()) else {'value': parent[key]}
        elif op == 'duplicate' and isinstance(parent, list):
            parent.append(copy.deepcopy(parent[key]))
    return data


@FUZZ
@given(data=mutated_missions())
def test_mutated_valid_missions(data):
    _outcome(lambda: mission_from_dict(data, 'fuzz'))
    _outcome(lambda: load_mission_text(yaml.safe_dump(data, allow_unicode=True), 'fuzz.yaml'))


@FUZZ
@given(blob=st.binary(max_size=300) | st.text(max_size=300).map(
    lambda t: t.encode('utf-16')))
def test_random_bytes_in_a_file(blob):
    with tempfile.TemporaryDirectory() as folder:
        path = pathlib.Path(folder) / 'fuzz.yaml'
        path.write_bytes(blob)
        _outcome(lambda: load_mission(str(path)))


def test_the_valid_mission_loads():
    assert _outcome(lambda: mission_from_dict(copy.deepcopy(VALID), 'fuzz')) == 'ok'


@pytest.mark.parametrize('depth', [200, 1000, 100_000])
@pytest.mark.parametrize('template', [
    '{open}', 'name: x\ntargets: {open}', 'a: {mapping}', '{dashes}1'])
def test_deeply_nested_yaml_is_a_mission_error(template, depth):
    text = template.format(open='[' * depth + ']' * depth,
                           mapping='{b: ' * depth + '1' + '}' * depth, dashes='- ' * depth)
    assert _outcome(lambda: load_mission_text(text, 'deep.yaml')) == 'error'
