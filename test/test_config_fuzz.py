"""
Mission YAML fuzzing: a malformed mission is a MissionError, never a traceback.

Six hypothesis generators feed the loader: arbitrary text, YAML-ish token soup, random
nested structures (as mappings and as dumped YAML), valid missions with random mutations,
random bytes in a file, and random VALID missions. Every input either raises MissionError
(a ValueError subclass) with a message, or loads into a Mission that is checked, not just
counted: every validation rule holds for it, its canonical YAML loads back to the same
text and sha256, and, where the input was a mapping, every field holds the input's value
(or the dataclass default when the input left it out). Any other exception fails the test.
No rclpy. The runs are derandomized (the same examples every run: a failure replays) and a
failure prints the blob that reproduces it. Plus regression cases for deeply nested YAML,
which raised RecursionError from PyYAML before yaml_io.parse_yaml caught it.
"""

import collections
import copy
import dataclasses
import hashlib
import math
import pathlib
import re
import tempfile

from activeloc_ros.mission.config import (
    load_mission, load_mission_text, mission_from_dict, MissionError,
)
from activeloc_ros.mission.model import (
    CovSpaceConfig, GridConfig, Mission, PlannerConfig, RobotConfig, SensorConfig,
)
from hypothesis import given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
import yaml

EXAMPLES = 200
# derandomize: the examples are a function of the test alone, so a failure found once is
# found again on every run (no example database is needed to replay it); print_blob: the
# failure report carries the @reproduce_failure blob of the failing example.
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                print_blob=True, suppress_health_check=[HealthCheck.too_slow])
NAME_RE = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')
INT_FIELDS = {'rings', 'bearings', 'n_lambda', 'n_alpha', 'n_theta', 'max_misses'}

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


def _finite(*values):
    return all(isinstance(v, float) and math.isfinite(v) for v in values)


def _check_rules(m):
    """Check every rule of the config module docstring on the loaded mission `m`."""
    assert isinstance(m, Mission)
    assert isinstance(m.name, str) and m.name.strip()
    s = m.sensor
    assert _finite(s.image_width_px, s.fov_rad, s.baseline_m, s.pixel_sigma_px,
                   s.min_disparity_px)
    assert min(s.image_width_px, s.baseline_m, s.pixel_sigma_px, s.min_disparity_px) > 0
    assert 0.0 < s.fov_rad < math.pi
    for grid in [m.grid] + [t.grid for t in m.targets if t.grid is not None]:
        assert _finite(grid.radius_m) and grid.radius_m > 0
        assert type(grid.rings) is int and type(grid.bearings) is int
        assert (grid.rings, grid.bearings) == (m.grid.rings, m.grid.bearings) and \
            min(grid.rings, grid.bearings) >= 1
    c = m.cov_space
    assert all(type(n) is int and n >= 1 for n in (c.n_lambda, c.n_alpha, c.n_theta))
    assert _finite(c.kappa_lambda, c.kappa_alpha) and min(c.kappa_lambda, c.kappa_alpha) > 0
    p = m.planner
    assert _finite(p.rho, p.gamma_local, p.gamma_global, *p.rho_sweep)
    assert 0.0 <= p.rho <= 1.0 and all(0.0 <= r <= 1.0 for r in p.rho_sweep)
    assert 0.0 < p.gamma_local < 1.0 and 0.0 < p.gamma_global < 1.0
    assert type(p.max_misses) is int and p.max_misses >= 1
    r = m.robot
    assert r.start.shape == (2,) and np.all(np.isfinite(r.start))
    assert _finite(r.start_yaw, r.max_speed_mps) and r.max_speed_mps > 0
    assert 1 <= len(m.targets) <= 20
    names = [t.name for t in m.targets]
    assert len(set(names)) == len(names) and all(NAME_RE.match(n) for n in names)
    for t in m.targets:
        assert t.prior_mean.shape == (2,) and np.all(np.isfinite(t.prior_mean))
        assert t.prior_cov.shape == (2, 2) and np.all(np.isfinite(t.prior_cov))
        assert t.prior_cov[0, 1] == t.prior_cov[1, 0]
        np.linalg.cholesky(t.prior_cov)  # positive definite
        assert t.true_position is None or (t.true_position.shape == (2,) and np.all(
            np.isfinite(t.true_position)))
        assert t.grid is None or t.grid.radius_m != m.grid.radius_m


def _check_canonical(m):
    """Check that the canonical YAML is the sha256's text and loads back to itself."""
    assert hashlib.sha256(m.canonical_yaml.encode('utf-8')).hexdigest() == m.sha256
    again = load_mission_text(m.canonical_yaml, 'canonical')
    assert (again.canonical_yaml, again.sha256) == (m.canonical_yaml, m.sha256)


def _same(got, want):
    """Return whether loaded `got` equals input `want` (numbers as floats, ints exact)."""
    if isinstance(got, np.ndarray):
        return np.array_equal(got, np.asarray(want, dtype=float))
    if isinstance(got, tuple):
        return got == tuple(float(v) for v in want)
    if isinstance(want, bool) or isinstance(got, bool):
        return False
    if isinstance(got, int):
        return type(want) is int and got == want
    return type(got) is float and got == float(want)


def _check_values(m, data):
    """Check that each field of loaded `m` holds the input's value, else the default."""
    assert m.name == data['name']
    given = {'sensor': m.sensor, 'grid': m.grid, 'covariance_space': m.cov_space,
             'planner': m.planner, 'robot': m.robot}
    defaults = {'sensor': SensorConfig(), 'grid': GridConfig(),
                'covariance_space': CovSpaceConfig(), 'planner': PlannerConfig(),
                'robot': RobotConfig()}
    first = data['targets'][0]
    first_radius = (first.get('grid') or {}).get('radius_m', m.grid.radius_m)
    for section, default in defaults.items():
        section_data = data.get(section, {})
        for field in dataclasses.fields(default):
            key = 'fov_deg' if field.name == 'fov_rad' else field.name
            got = getattr(given[section], field.name)
            if key in section_data:
                want = section_data[key]
                if key == 'fov_deg':
                    want = math.radians(want)
            elif key == 'start':
                want = np.asarray(first['prior_mean'], dtype=float) + [first_radius, 0.0]
            else:
                want = getattr(default, field.name)
            assert _same(got, want), (section, key, got, want)
            assert (type(got) is int) == (key in INT_FIELDS), (section, key, got)
    assert len(m.targets) == len(data['targets'])
    for t, d in zip(m.targets, data['targets']):
        assert t.name == d['name']
        assert _same(t.prior_mean, d['prior_mean'])
        cov = np.asarray(d['prior_cov'], dtype=float)
        assert _same(t.prior_cov, 0.5 * (cov + cov.T))
        if d.get('true_position') is None:
            assert t.true_position is None
        else:
            assert _same(t.true_position, d['true_position'])
        radius = (d.get('grid') or {}).get('radius_m', m.grid.radius_m)
        if float(radius) == m.grid.radius_m:
            assert t.grid is None, t
        else:
            assert t.grid == dataclasses.replace(m.grid, radius_m=float(radius)), t


def _outcome(load, data=None):
    """
    Run `load`; return the Mission, or 'error'. Anything but MissionError propagates.

    A loaded mission is checked (see the module docstring); `data`, the mapping it was
    loaded from, also for its values.
    """
    try:
        mission = load()
    except MissionError as exc:
        assert isinstance(exc, ValueError)
        assert str(exc), 'a MissionError must say what is wrong'
        return 'error'
    _check_rules(mission)
    _check_canonical(mission)
    if data is not None:
        _check_values(mission, data)
    return mission


def _same_mission(a, b):
    """Check that a mapping and its safe_dump text, when both load, are one mission."""
    if not isinstance(a, str) and not isinstance(b, str):
        assert a.sha256 == b.sha256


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
    loaded = _outcome(lambda: mission_from_dict(copy.deepcopy(data), 'fuzz'), data)
    text = yaml.safe_dump(data, allow_unicode=True)
    _same_mission(loaded, _outcome(lambda: load_mission_text(text, 'fuzz.yaml')))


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
def _fuzz_mutated_valid_missions(data, seen):
    loaded = _outcome(lambda: mission_from_dict(copy.deepcopy(data), 'fuzz'), data)
    seen['error' if isinstance(loaded, str) else 'loaded'] += 1
    text = yaml.safe_dump(data, allow_unicode=True)
    _same_mission(loaded, _outcome(lambda: load_mission_text(text, 'fuzz.yaml')))


def test_mutated_valid_missions():
    seen = collections.Counter()
    _fuzz_mutated_valid_missions(seen=seen)
    # Both outcomes occur, so the checks of a loaded mission did run (on a few dozen).
    assert seen['loaded'] >= 10 and seen['error'] >= 10, seen


def _numbers(low, high, low_open=False, high_open=False, ints=True):
    """Finite numbers in the range, as YAML gives them: floats, and ints where they fit."""
    floats = st.floats(low, high, exclude_min=low_open, exclude_max=high_open,
                       allow_nan=False, allow_infinity=False)
    if not ints:
        return floats
    return floats | st.integers(math.ceil(low) + low_open, math.floor(high) - high_open)


@st.composite
def valid_missions(draw):
    """Return a random mission mapping that satisfies every rule; any section may be left out."""
    positive = _numbers(0, 1e6, low_open=True)
    unit = _numbers(0, 1)
    sections = {
        # fov_deg above 1e-300: smaller ones leave no finite focal length (W <= 1e6).
        'sensor': {'image_width_px': positive, 'fov_deg': _numbers(1e-300, 180, False, True),
                   'baseline_m': positive, 'pixel_sigma_px': positive,
                   'min_disparity_px': positive},
        'grid': {'radius_m': positive, 'rings': st.integers(1, 40),
                 'bearings': st.integers(1, 40)},
        'covariance_space': {'n_lambda': st.integers(1, 40), 'n_alpha': st.integers(1, 40),
                             'n_theta': st.integers(1, 40), 'kappa_lambda': positive,
                             'kappa_alpha': positive},
        'planner': {'rho': unit | st.sampled_from([0, 1, 0.0, 1.0]),
                    'gamma_local': _numbers(0, 1, True, True, ints=False),
                    'gamma_global': _numbers(0, 1, True, True, ints=False),
                    'rho_sweep': st.lists(unit, max_size=4), 'max_misses': st.integers(1, 1000)},
        'robot': {'start': st.lists(_numbers(-1e6, 1e6), min_size=2, max_size=2),
                  'start_yaw': _numbers(-1e3, 1e3), 'max_speed_mps': positive},
    }
    data = {'name': draw(st.text(min_size=1, max_size=12).filter(str.strip))}
    for section, fields in sections.items():
        if draw(st.booleans()):
            keys = draw(st.sets(st.sampled_from(sorted(fields))))
            data[section] = {k: draw(fields[k]) for k in sorted(keys)}
    letters = 'ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz'
    name = st.builds(str.__add__, st.sampled_from(letters),
                     st.text(letters + '0123456789_', max_size=6))
    names = draw(st.lists(name, min_size=1, max_size=20, unique=True))
    coordinate = _numbers(-1e4, 1e4)
    targets = []
    for name in names:
        a, c = draw(_numbers(1e-3, 1e3, ints=False)), draw(_numbers(1e-3, 1e3, ints=False))
        b = draw(_numbers(-1e3, 1e3, ints=False))
        target = {'name': name, 'prior_mean': draw(st.lists(coordinate, min_size=2, max_size=2)),
                  'prior_cov': [[a * a, a * b], [a * b, b * b + c * c]]}  # L L^T, L lower
        if draw(st.booleans()):
            target['true_position'] = draw(
                st.none() | st.lists(coordinate, min_size=2, max_size=2))
        if draw(st.booleans()):
            target['grid'] = draw(st.none() | st.fixed_dictionaries(
                {}, optional={'radius_m': positive}))
        targets.append(target)
    data['targets'] = targets
    return data


@settings(FUZZ, max_examples=EXAMPLES // 2)  # each one loads and dumps YAML three times
@given(data=valid_missions())
def test_valid_missions_load_with_their_values(data):
    mission = _outcome(lambda: mission_from_dict(copy.deepcopy(data), 'fuzz'), data)
    assert isinstance(mission, Mission), 'a mission that satisfies every rule must load'


@FUZZ
@given(blob=st.binary(max_size=300) | st.text(max_size=300).map(
    lambda t: t.encode('utf-16')))
def test_random_bytes_in_a_file(blob):
    with tempfile.TemporaryDirectory() as folder:
        path = pathlib.Path(folder) / 'fuzz.yaml'
        path.write_bytes(blob)
        _outcome(lambda: load_mission(str(path)))


def test_the_valid_mission_loads():
    mission = _outcome(lambda: mission_from_dict(copy.deepcopy(VALID), 'fuzz'), VALID)
    assert isinstance(mission, Mission)
    assert mission.targets[0].grid == GridConfig(10.0, 3, 6) and mission.targets[1].grid is None


@pytest.mark.parametrize('depth', [200, 1000, 100_000])
@pytest.mark.parametrize('template', [
    '{open}', 'name: x\ntargets: {open}', 'a: {mapping}', '{dashes}1'])
def test_deeply_nested_yaml_is_a_mission_error(template, depth):
    text = template.format(open='[' * depth + ']' * depth,
                           mapping='{b: ' * depth + '1' + '}' * depth, dashes='- ' * depth)
    assert _outcome(lambda: load_mission_text(text, 'deep.yaml')) == 'error'
