"""
Load, validate and canonicalize mission YAML files into :class:`~.mission.Mission`.

Schema (every section except ``name`` and ``targets`` may be omitted; omitted fields take the
dataclass defaults of :mod:`activeloc_ros.core.mission`, which are the paper's values)::

    name: hex10                     # str, non-empty
    sensor:
      image_width_px: 1024.0        # number > 0
      fov_deg: 70.0                 # number, 0 < fov < 180 (stored as SensorConfig.fov_rad)
      baseline_m: 0.05              # number > 0
      pixel_sigma_px: 1.0           # number > 0
      min_disparity_px: 1.0         # number > 0
    grid:
      radius_m: 36.0                # number > 0
      rings: 10                     # int >= 1
      bearings: 10                  # int >= 1
    covariance_space:
      n_lambda: 10                  # int >= 1
      n_alpha: 10                   # int >= 1
      n_theta: 15                   # int >= 1
      kappa_lambda: 15.0            # number > 0
      kappa_alpha: 12.0             # number > 0
    planner:
      rho: 5.0e-4                   # number, 0 <= rho <= 1
      gamma_local: 0.9              # number, 0 < gamma < 1
      gamma_global: 0.9999          # number, 0 < gamma < 1
      rho_sweep: [5.0e-2, 5.0e-3]   # list of numbers in [0, 1]; default []
      max_misses: 15                # int >= 1: consecutive misses before a target is marked failed
    robot:
      start: [-50.0, 0.0]           # [x, y]; default: first target's prior mean + [R, 0]
      start_yaw: 0.0                # rad
      max_speed_mps: 2.0            # number > 0
    targets:                        # non-empty list, at most 20 entries
      - name: t0                    # unique, ^[A-Za-z][A-Za-z0-9_]*$ (used in topic names)
        prior_mean: [0.0, 0.0]      # [x, y]
        prior_cov: [[100.0, 0.0], [0.0, 100.0]]  # symmetric positive definite
        true_position: [3.1, -4.2]  # optional (null or omitted: unknown)
        grid: {radius_m: 30.0}      # optional override of grid.radius_m (null: none)

Rules: unknown keys anywhere are errors; duplicate keys are errors; a number is a YAML int or
float (never a bool or a string; ``5e-4`` is read as a float, as in YAML 1.2); an int field
must be a YAML int (``10.0`` is rejected); every number must be finite (``.nan``/``.inf``
are rejected); fov_deg must also leave a finite focal length (W/2) / tan(FOV/2) in double
precision (1e-308 does not); prior_cov must satisfy |b - c| <= 1e-9 * max|entry| and is
stored symmetrized.
A per-target grid equal to the mission grid is normalized away (stored as None).

Every failure raises :class:`MissionError` with the message
``'<source>: <field path>: <reason>'``, e.g.
``'hex10.yaml: sensor.baseline_m: must be > 0, got -0.05'``.

The canonical YAML (:func:`dump_mission`) has sorted keys, every field explicit (defaults
included, absent optionals as ``null``) and floats written with ``repr`` so they round-trip
exactly; ``Mission.sha256`` is the sha256 of that text. Two missions are the same mission iff
their sha256 are equal. This module never imports rclpy.
"""

import dataclasses
import hashlib
import math
import numbers
import os
import pathlib
import re
import site
import sys
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np
import yaml

from .mission import (
    _frozen_array, CovSpaceConfig, GridConfig, Mission, PlannerConfig, RobotConfig,
    SensorConfig, TargetConfig,
)

DEFAULT_PRESET = 'hex10'
MAX_TARGETS = 20
PACKAGE_NAME = 'activeloc_ros'
TARGET_NAME_RE = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')

_PRESET_NAME_RE = re.compile(r'^[A-Za-z0-9][A-Za-z0-9_-]*$')
_SYMMETRY_RTOL = 1e-9


class MissionError(ValueError):
    """
    Invalid or unreadable mission description.

    The message is ``'<source>: <field>: <reason>'`` (empty parts are left out, e.g.
    ``'<source>: <reason>'`` for file-level problems); the parts are kept as attributes.
    ``MissionError('whole message')`` also works (and makes the error picklable).
    """

    def __init__(self, source: str, field: str = '', reason: str = ''):
        self.source = source
        self.field = field
        self.reason = reason
        parts = [p for p in (source, field, reason) if p]
        super().__init__(': '.join(parts))


# ---------------------------------------------------------------------------------------------
# YAML reading and writing


class _Loader(yaml.SafeLoader):
    """Safe loader that rejects duplicate keys and reads YAML 1.2 floats such as ``5e-4``."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    duplicate = key in seen
                except TypeError:
                    duplicate = False
                if duplicate:
                    raise yaml.constructor.ConstructorError(
                        'while constructing a mapping', node.start_mark,
                        f'found duplicate key {key!r}', key_node.start_mark)
                try:
                    seen.add(key)
                except TypeError:
                    pass
        return super().construct_mapping(node, deep=deep)


_YAML12_FLOAT_RE = re.compile(r'^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$')


class _Dumper(yaml.SafeDumper):
    """Safe dumper that indents block sequences under their key."""

    def increase_indent(self, flow=False, indentless=False):
        return super().increase_indent(flow, False)


def _represent_float(dumper, value):
    text = repr(float(value))
    if 'e' in text and '.' not in text:
        mantissa, exponent = text.split('e')
        text = f'{mantissa}.0e{exponent}'
    return dumper.represent_scalar('tag:yaml.org,2002:float', text)


def _represent_str(dumper, value):
    # PyYAML writes U+0085 (NEL) raw inside a quoted scalar, and reading folds it into a
    # space ('a\x85b' came back as 'a b'); the double-quoted style escapes it as \N.
    style = '"' if '\x85' in value else None
    return dumper.represent_scalar('tag:yaml.org,2002:str', value, style=style)


def _represent_list(dumper, value):
    flow = not any(isinstance(v, dict) for v in value)
    return dumper.represent_sequence('tag:yaml.org,2002:seq', value, flow_style=flow)


for _cls in (_Loader, _Dumper):
    # Both sides, so a string such as '5e-4' is quoted on output and read back as a string.
    _cls.add_implicit_resolver('tag:yaml.org,2002:float', _YAML12_FLOAT_RE,
                               list('-+0123456789.'))
_Dumper.add_representer(float, _represent_float)
_Dumper.add_representer(list, _represent_list)
_Dumper.add_representer(str, _represent_str)


def _parse_yaml(text: str, source: str) -> Any:
    try:
        return yaml.load(text, Loader=_Loader)  # _Loader is a SafeLoader
    except yaml.YAMLError as exc:
        detail = ' '.join(str(exc).split())
        raise MissionError(source, '', f'not valid YAML: {detail}') from None
    except RecursionError:
        # PyYAML composes and constructs recursively: a few hundred nested [ or { do it.
        raise MissionError(source, '', 'not valid YAML: nested too deeply') from None
    except (AttributeError, IndexError, KeyError, TypeError, ValueError) as exc:
        # PyYAML's safe constructors raise these for malformed explicitly tagged scalars,
        # e.g. '!!int' (IndexError), '!!int x' (ValueError), '!!bool 1' (KeyError),
        # '!!timestamp x' (AttributeError).
        raise MissionError(source, '', f'not valid YAML: bad tagged scalar '
                                       f'({type(exc).__name__}: {exc})') from None


# ---------------------------------------------------------------------------------------------
# Preset resolution


def _source_tree_config_dir() -> Optional[pathlib.Path]:
    """Return ``<repo>/config`` if this module runs from a source checkout, else None."""
    repo = pathlib.Path(__file__).resolve().parent.parent.parent
    if repo.name in ('site-packages', 'dist-packages'):
        return None
    candidate = repo / 'config'
    return candidate if candidate.is_dir() else None


def _ament_config_dir() -> Optional[pathlib.Path]:
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        share = get_package_share_directory(PACKAGE_NAME)
    except (LookupError, OSError, ValueError):
        return None
    return pathlib.Path(share) / 'config'


def preset_dirs() -> List[pathlib.Path]:
    """
    Return the directories searched for presets, highest priority first.

    A source checkout's ``<repo>/config`` comes first when this module itself is imported
    from that checkout (editable install, PYTHONPATH), so edits there are never shadowed by
    stale installed copies. Then the ament share directory
    (``get_package_share_directory('activeloc_ros')/config``, when ament_index_python is
    importable and the package is registered), ``<sys.prefix>/share/activeloc_ros/config``,
    ``<user base>/share/activeloc_ros/config`` and the package data directory
    ``activeloc_ros/config`` inside the installed Python package. Only existing directories
    are returned, without duplicates.
    """
    source_tree = _source_tree_config_dir()
    candidates = [
        source_tree,
        _ament_config_dir(),
        pathlib.Path(sys.prefix) / 'share' / PACKAGE_NAME / 'config',
        pathlib.Path(site.getuserbase()) / 'share' / PACKAGE_NAME / 'config',
        pathlib.Path(__file__).resolve().parent.parent / 'config',
    ]
    result = []
    for path in candidates:
        if path is None or not path.is_dir():
            continue
        resolved = path.resolve()
        if resolved not in result:
            result.append(resolved)
    return result


def list_presets() -> List[str]:
    """Return the sorted names of all presets found in :func:`preset_dirs`."""
    names = set()
    for directory in preset_dirs():
        names.update(p.stem for p in directory.glob('*.yaml') if p.is_file())
    return sorted(names)


def preset_path(name: str) -> pathlib.Path:
    """Return the YAML file of preset `name` (e.g. 'hex10'); MissionError if not found."""
    if not _PRESET_NAME_RE.match(name or ''):
        raise MissionError(f'preset:{name}', '', 'not a valid preset name')
    for directory in preset_dirs():
        path = directory / f'{name}.yaml'
        if path.is_file():
            return path
    available = ', '.join(list_presets()) or 'none found'
    searched = ', '.join(str(d) for d in preset_dirs()) or 'no preset directory exists'
    raise MissionError(
        f'preset:{name}', '', f'unknown preset (available: {available}; searched: {searched})')


def is_preset_name(name_or_path: str) -> bool:
    """Return True if `name_or_path` is a bare preset name rather than a file path."""
    text = os.fspath(name_or_path)
    return bool(_PRESET_NAME_RE.match(text)) and not text.endswith(('.yaml', '.yml'))


# ---------------------------------------------------------------------------------------------
# Public loading API


def load_mission(name_or_path: Optional[Union[str, os.PathLike]] = None) -> Mission:
    """
    Load and validate a mission.

    :param name_or_path: None for the default preset ('hex10'), a bare preset name such as
        'hex10' or 'paper_single', or a path to a YAML file (anything containing a path
        separator or ending in .yaml/.yml is a path; use './name' for an extension-less file).
    :return: the resolved Mission; ``source`` is ``'preset:<name>'`` or the path as given.
    :raises MissionError: if the file is missing, unreadable, not YAML or invalid.
    """
    if name_or_path is None:
        name_or_path = DEFAULT_PRESET
    if isinstance(name_or_path, str) and is_preset_name(name_or_path):
        path = preset_path(name_or_path)
        data = _read_yaml_file(path, str(path))
        mission = mission_from_dict(data, str(path))
        return dataclasses.replace(mission, source=f'preset:{name_or_path}')
    source = os.fspath(name_or_path)
    return mission_from_dict(_read_yaml_file(pathlib.Path(source), source), source)


def load_mission_text(text: str, source: str = '<string>') -> Mission:
    """Parse and validate mission YAML given as text; `source` names it in errors."""
    return mission_from_dict(_parse_yaml(text, source), source)


def _read_yaml_file(path: pathlib.Path, source: str) -> Any:
    if not path.exists():
        raise MissionError(source, '', 'file does not exist')
    try:
        text = path.read_text(encoding='utf-8')
    except UnicodeDecodeError:
        raise MissionError(source, '', 'not a UTF-8 text file (not YAML)') from None
    except OSError as exc:
        raise MissionError(source, '', f'cannot read file: {exc.strerror or exc}') from None
    return _parse_yaml(text, source)


def mission_from_dict(data: dict, source: str) -> Mission:
    """
    Validate a parsed mission mapping and build the Mission.

    :param data: the mapping, as read from YAML (see the module docstring for the schema).
    :param source: names the origin in error messages and becomes ``Mission.source``.
    :return: a Mission with ``canonical_yaml`` and ``sha256`` filled in.
    :raises MissionError: on the first invalid field.
    """
    v = _Validator(source)
    if data is None:
        v.fail('', 'must be a YAML mapping, got an empty document')
    if not isinstance(data, dict):
        v.fail('', f'must be a YAML mapping at the top level, got {_type_name(data)}')
    v.check_keys(data, '', _TOP_KEYS, required=('name', 'targets'))

    name = v.string(data['name'], 'name')
    sensor = _sensor(v, v.section(data, 'sensor'))
    grid = _grid(v, v.section(data, 'grid'), 'grid')
    cov_space = _cov_space(v, v.section(data, 'covariance_space'))
    planner = _planner(v, v.section(data, 'planner'))
    targets = _targets(v, data['targets'], grid)
    robot = _robot(v, v.section(data, 'robot'), targets, grid)
    mission = Mission(name=name, sensor=sensor, grid=grid, cov_space=cov_space,
                      planner=planner, robot=robot, targets=targets)
    return _sealed(mission, source)


def seal_mission(mission: Mission, source: Optional[str] = None) -> Mission:
    """
    Return `mission` validated, with fresh ``canonical_yaml`` and ``sha256``.

    Use it after building or changing a Mission in code (e.g. with dataclasses.replace), so
    the digest matches the content: the mission is round-tripped through its canonical YAML
    and therefore validated exactly like a file with that content.

    :param source: the new ``source`` (default: keep the mission's).
    :raises MissionError: if the content is invalid.
    """
    source = mission.source if source is None else source
    try:
        text = dump_mission(mission)
    except (TypeError, ValueError) as exc:
        raise MissionError(source or '<mission>', '', str(exc)) from None
    return mission_from_dict(_parse_yaml(text, source or '<mission>'), source)


def _sealed(mission: Mission, source: str) -> Mission:
    text = dump_mission(mission)
    digest = hashlib.sha256(text.encode('utf-8')).hexdigest()
    return dataclasses.replace(mission, canonical_yaml=text, sha256=digest, source=source)


def dump_mission(mission: Mission) -> str:
    """
    Return the canonical YAML text of `mission`.

    Keys are sorted, every field is explicit (absent optionals as ``null``) and floats use
    ``repr``, so loading the text back gives a mission whose dump is identical.
    """
    return yaml.dump(mission_to_dict(mission), Dumper=_Dumper, sort_keys=True,
                     default_flow_style=False, allow_unicode=True, width=4096)


def mission_to_dict(mission: Mission) -> Dict[str, Any]:
    """Return the canonical plain-Python mapping of `mission` (what dump_mission writes)."""
    s, g, c, p, r = (mission.sensor, mission.grid, mission.cov_space, mission.planner,
                     mission.robot)
    if r.start is None:
        raise ValueError('robot.start is None; build missions with mission_from_dict')
    targets = []
    for t in mission.targets:
        if t.grid is None or t.grid == g:
            tgrid = None
        elif (t.grid.rings, t.grid.bearings) == (g.rings, g.bearings):
            tgrid = {'radius_m': float(t.grid.radius_m)}
        else:
            raise ValueError(f'target {t.name!r}: a per-target grid may only change radius_m')
        targets.append({
            'name': t.name,
            'prior_mean': _float_list(t.prior_mean),
            'prior_cov': [_float_list(row) for row in np.asarray(t.prior_cov)],
            'true_position': None if t.true_position is None else _float_list(t.true_position),
            'grid': tgrid,
        })
    return {
        'name': mission.name,
        'sensor': {
            'image_width_px': float(s.image_width_px),
            'fov_deg': fov_rad_to_deg(s.fov_rad),
            'baseline_m': float(s.baseline_m),
            'pixel_sigma_px': float(s.pixel_sigma_px),
            'min_disparity_px': float(s.min_disparity_px),
        },
        'grid': {'radius_m': float(g.radius_m), 'rings': _int(g.rings),
                 'bearings': _int(g.bearings)},
        'covariance_space': {
            'n_lambda': _int(c.n_lambda), 'n_alpha': _int(c.n_alpha),
            'n_theta': _int(c.n_theta), 'kappa_lambda': float(c.kappa_lambda),
            'kappa_alpha': float(c.kappa_alpha),
        },
        'planner': {
            'rho': float(p.rho), 'gamma_local': float(p.gamma_local),
            'gamma_global': float(p.gamma_global), 'rho_sweep': _float_list(p.rho_sweep),
            'max_misses': _int(p.max_misses),
        },
        'robot': {'start': _float_list(r.start), 'start_yaw': float(r.start_yaw),
                  'max_speed_mps': float(r.max_speed_mps)},
        'targets': targets,
    }


def fov_rad_to_deg(fov_rad: float) -> float:
    """
    Return the shortest decimal degree value whose ``math.radians`` is exactly `fov_rad`.

    This keeps ``fov_deg`` in the canonical YAML readable (70.0, not 70.00000000000001) and
    makes the degree/radian conversion an exact round trip. Falls back to math.degrees.
    """
    fov_rad = float(fov_rad)
    approx = math.degrees(fov_rad)
    candidates = [round(approx, k) for k in range(18)]
    below = above = approx
    for _ in range(8):
        below = math.nextafter(below, -math.inf)
        above = math.nextafter(above, math.inf)
        candidates += [below, above]
    exact = [d for d in candidates + [approx] if math.radians(d) == fov_rad]
    if not exact:
        return approx
    return min(exact, key=lambda d: (len(repr(d)), abs(d - approx)))


def _float_list(values) -> List[float]:
    return [float(x) for x in np.asarray(values, dtype=float).ravel()]


def _int(value):
    return int(value) if isinstance(value, numbers.Integral) else value


# ---------------------------------------------------------------------------------------------
# Validation


_TOP_KEYS = ('name', 'sensor', 'grid', 'covariance_space', 'planner', 'robot', 'targets')
_SENSOR_KEYS = ('image_width_px', 'fov_deg', 'baseline_m', 'pixel_sigma_px', 'min_disparity_px')
_GRID_KEYS = ('radius_m', 'rings', 'bearings')
_COV_KEYS = ('n_lambda', 'n_alpha', 'n_theta', 'kappa_lambda', 'kappa_alpha')
_PLANNER_KEYS = ('rho', 'gamma_local', 'gamma_global', 'rho_sweep', 'max_misses')
_ROBOT_KEYS = ('start', 'start_yaw', 'max_speed_mps')
_TARGET_KEYS = ('name', 'prior_mean', 'prior_cov', 'true_position', 'grid')
_TARGET_GRID_KEYS = ('radius_m',)


def _type_name(value) -> str:
    if value is None:
        return 'null'
    if isinstance(value, bool):
        return f'bool {value}'
    if isinstance(value, dict):
        return 'mapping'
    if isinstance(value, (list, tuple)):
        return 'list'
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + '...'
    return f'{type(value).__name__} {text}'


class _Validator:
    """Field checks that raise MissionError naming the source and the field path."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, field: str, reason: str):
        raise MissionError(self.source, field, reason)

    @staticmethod
    def join(prefix: str, key: str) -> str:
        return f'{prefix}.{key}' if prefix else key

    def check_keys(self, data: dict, prefix: str, allowed, required=()):
        for key in data:
            if key not in allowed:
                where = self.join(prefix, str(key))
                self.fail(where, f'unknown key (allowed: {", ".join(sorted(allowed))})')
        for key in required:
            if key not in data:
                self.fail(self.join(prefix, key), 'required')

    def section(self, data: dict, key: str) -> dict:
        if key not in data:
            return {}
        value = data[key]
        if not isinstance(value, dict):
            self.fail(key, f'must be a mapping, got {_type_name(value)}')
        return value

    def mapping(self, value, field: str, allowed, required=()) -> dict:
        if not isinstance(value, dict):
            self.fail(field, f'must be a mapping, got {_type_name(value)}')
        self.check_keys(value, field, allowed, required)
        return value

    def string(self, value, field: str) -> str:
        if not isinstance(value, str):
            self.fail(field, f'must be a string, got {_type_name(value)} (quote it in YAML)')
        if not value.strip():
            self.fail(field, 'must be a non-empty string')
        return value

    def number(self, value, field: str) -> float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            self.fail(field, f'must be a number, got {_type_name(value)}')
        try:
            result = float(value)
        except OverflowError:
            result = math.inf
        if not math.isfinite(result):
            self.fail(field, f'must be finite, got {value!r}')
        return result

    def integer(self, value, field: str) -> int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
            self.fail(field, f'must be an integer, got {_type_name(value)}')
        return int(value)

    def bounded(self, value, field, low=None, high=None, low_open=False, high_open=False,
                kind='number'):
        x = self.integer(value, field) if kind == 'int' else self.number(value, field)
        if low is not None and (x <= low if low_open else x < low):
            self.fail(field, f'must be {">" if low_open else ">="} {low}, got {x!r}')
        if high is not None and (x >= high if high_open else x > high):
            self.fail(field, f'must be {"<" if high_open else "<="} {high}, got {x!r}')
        return x

    def positive(self, value, field) -> float:
        return self.bounded(value, field, low=0, low_open=True)

    def sequence(self, value, field: str, length: Optional[int] = None) -> list:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, (list, tuple)):
            self.fail(field, f'must be a list, got {_type_name(value)}')
        if length is not None and len(value) != length:
            self.fail(field, f'must have exactly {length} entries, got {len(value)}')
        return list(value)

    def vector2(self, value, field: str) -> np.ndarray:
        items = self.sequence(value, field, 2)
        return _frozen_array([self.number(x, f'{field}[{k}]') for k, x in enumerate(items)],
                             (2,))

    def matrix2(self, value, field: str) -> np.ndarray:
        rows = self.sequence(value, field, 2)
        out = []
        for r, row in enumerate(rows):
            items = self.sequence(row, f'{field}[{r}]', 2)
            out.append([self.number(x, f'{field}[{r}][{k}]') for k, x in enumerate(items)])
        return np.array(out, dtype=float)


def _take(section: dict, key: str, default):
    return section[key] if key in section else default


def _sensor(v: _Validator, d: dict) -> SensorConfig:
    v.check_keys(d, 'sensor', _SENSOR_KEYS)
    base = SensorConfig()
    fov_deg = v.bounded(_take(d, 'fov_deg', fov_rad_to_deg(base.fov_rad)), 'sensor.fov_deg',
                        low=0, high=180, low_open=True, high_open=True)
    width = v.positive(_take(d, 'image_width_px', base.image_width_px), 'sensor.image_width_px')
    fov_rad = math.radians(fov_deg)
    # A tiny fov_deg passes '> 0' but underflows to 0 rad (5e-324), or leaves the focal
    # length (W/2) / tan(FOV/2) beyond the largest double (1e-308).
    if not (fov_rad > 0.0 and math.isfinite(0.5 * width / math.tan(0.5 * fov_rad))):
        v.fail('sensor.fov_deg', f'too small: the focal length (W/2) / tan(FOV/2) is not '
                                 f'finite, got {fov_deg!r}')
    return SensorConfig(
        image_width_px=width,
        fov_rad=fov_rad,
        baseline_m=v.positive(_take(d, 'baseline_m', base.baseline_m), 'sensor.baseline_m'),
        pixel_sigma_px=v.positive(_take(d, 'pixel_sigma_px', base.pixel_sigma_px),
                                  'sensor.pixel_sigma_px'),
        min_disparity_px=v.positive(_take(d, 'min_disparity_px', base.min_disparity_px),
                                    'sensor.min_disparity_px'),
    )


def _grid(v: _Validator, d: dict, prefix: str) -> GridConfig:
    v.check_keys(d, prefix, _GRID_KEYS)
    base = GridConfig()
    return GridConfig(
        radius_m=v.positive(_take(d, 'radius_m', base.radius_m), f'{prefix}.radius_m'),
        rings=v.bounded(_take(d, 'rings', base.rings), f'{prefix}.rings', low=1, kind='int'),
        bearings=v.bounded(_take(d, 'bearings', base.bearings), f'{prefix}.bearings', low=1,
                           kind='int'),
    )


def _cov_space(v: _Validator, d: dict) -> CovSpaceConfig:
    p = 'covariance_space'
    v.check_keys(d, p, _COV_KEYS)
    base = CovSpaceConfig()

    def count(key):
        return v.bounded(_take(d, key, getattr(base, key)), f'{p}.{key}', low=1, kind='int')

    return CovSpaceConfig(
        n_lambda=count('n_lambda'), n_alpha=count('n_alpha'), n_theta=count('n_theta'),
        kappa_lambda=v.positive(_take(d, 'kappa_lambda', base.kappa_lambda),
                                f'{p}.kappa_lambda'),
        kappa_alpha=v.positive(_take(d, 'kappa_alpha', base.kappa_alpha), f'{p}.kappa_alpha'),
    )


def _planner(v: _Validator, d: dict) -> PlannerConfig:
    v.check_keys(d, 'planner', _PLANNER_KEYS)
    base = PlannerConfig()

    def gamma(key):
        return v.bounded(_take(d, key, getattr(base, key)), f'planner.{key}', low=0, high=1,
                         low_open=True, high_open=True)

    sweep = v.sequence(_take(d, 'rho_sweep', list(base.rho_sweep)), 'planner.rho_sweep')
    return PlannerConfig(
        rho=v.bounded(_take(d, 'rho', base.rho), 'planner.rho', low=0, high=1),
        gamma_local=gamma('gamma_local'),
        gamma_global=gamma('gamma_global'),
        rho_sweep=tuple(v.bounded(x, f'planner.rho_sweep[{k}]', low=0, high=1)
                        for k, x in enumerate(sweep)),
        max_misses=v.bounded(_take(d, 'max_misses', base.max_misses), 'planner.max_misses',
                             low=1, kind='int'),
    )


def _robot(v: _Validator, d: dict, targets: Tuple[TargetConfig, ...],
           grid: GridConfig) -> RobotConfig:
    v.check_keys(d, 'robot', _ROBOT_KEYS)
    base = RobotConfig()
    if 'start' in d:
        start = v.vector2(d['start'], 'robot.start')
    else:
        first = targets[0]
        radius = (first.grid or grid).radius_m
        start = _frozen_array(first.prior_mean + np.array([radius, 0.0]), (2,))
    return RobotConfig(
        start=start,
        start_yaw=v.number(_take(d, 'start_yaw', base.start_yaw), 'robot.start_yaw'),
        max_speed_mps=v.positive(_take(d, 'max_speed_mps', base.max_speed_mps),
                                 'robot.max_speed_mps'),
    )


def _targets(v: _Validator, value, grid: GridConfig) -> Tuple[TargetConfig, ...]:
    items = v.sequence(value, 'targets')
    if not items:
        v.fail('targets', 'must contain at least one target')
    if len(items) > MAX_TARGETS:
        v.fail('targets', f'at most {MAX_TARGETS} targets are supported, got {len(items)}')
    seen = {}
    result = []
    for i, item in enumerate(items):
        p = f'targets[{i}]'
        d = v.mapping(item, p, _TARGET_KEYS, required=('name', 'prior_mean', 'prior_cov'))
        name = v.string(d['name'], f'{p}.name')
        if not TARGET_NAME_RE.match(name):
            v.fail(f'{p}.name', f'must match {TARGET_NAME_RE.pattern} (it is used in ROS '
                   f'topic names), got {name!r}')
        if name in seen:
            v.fail(f'{p}.name', f'duplicate target name {name!r} (also targets[{seen[name]}])')
        seen[name] = i
        true_position = d.get('true_position')
        tgrid = d.get('grid')
        if tgrid is not None:
            tgrid = v.mapping(tgrid, f'{p}.grid', _TARGET_GRID_KEYS)
            radius = v.positive(_take(tgrid, 'radius_m', grid.radius_m), f'{p}.grid.radius_m')
            if radius == grid.radius_m:
                tgrid = None
            else:
                tgrid = dataclasses.replace(grid, radius_m=radius)
        result.append(TargetConfig(
            name=name,
            prior_mean=v.vector2(d['prior_mean'], f'{p}.prior_mean'),
            prior_cov=_covariance(v, d['prior_cov'], f'{p}.prior_cov'),
            true_position=(None if true_position is None
                           else v.vector2(true_position, f'{p}.true_position')),
            grid=tgrid,
        ))
    return tuple(result)


def _covariance(v: _Validator, value, field: str) -> np.ndarray:
    cov = v.matrix2(value, field)
    scale = float(np.max(np.abs(cov)))
    if abs(cov[0, 1] - cov[1, 0]) > _SYMMETRY_RTOL * scale:
        v.fail(field, f'must be symmetric, got off-diagonal {cov[0, 1]!r} != {cov[1, 0]!r}')
    cov = 0.5 * (cov + cov.T)
    eigenvalues = np.linalg.eigvalsh(cov)
    if not (cov[0, 0] > 0 and cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2 > 0
            and eigenvalues[0] > 0):
        v.fail(field, 'must be positive definite, got eigenvalues '
               f'{float(eigenvalues[0])!r}, {float(eigenvalues[1])!r}')
    return _frozen_array(cov, (2, 2))
