"""
Load, validate and canonicalize mission YAML files into :class:`~.model.Mission`.

The schema (every key, its type, rule, default and meaning) is declared once, on the fields
of :mod:`activeloc_ros.mission.model`; docs/config_schema.md shows it as a table generated
from there (``python -m activeloc_ros.mission.schema_doc``), with the rules that hold for
every field. Every failure raises :class:`MissionError` with the message
``'<source>: <field path>: <reason>'``, e.g.
``'hex10.yaml: sensor.baseline_m: must be > 0, got -0.05'``.

The canonical YAML (:func:`dump_mission`) has sorted keys, every field explicit (defaults
included, absent optionals as ``null``) and floats written with ``repr`` so they round-trip
exactly; ``Mission.sha256`` is the sha256 of that text. Two missions are the same mission iff
their sha256 are equal. This module never imports rclpy.
"""

import dataclasses
import hashlib
import os
import pathlib
from typing import Any, Dict, Optional, Union

from activeloc_ros.mission import schema
from activeloc_ros.mission.errors import FieldError, MissionError
from activeloc_ros.mission.fields import type_name
from activeloc_ros.mission.model import MapConfig, MAX_TARGETS, Mission, TARGET_NAME_RE
from activeloc_ros.mission.presets import (
    DEFAULT_PRESET, is_preset_name, list_presets, PACKAGE_NAME, preset_dirs, preset_path,
    ros_parameter_file_reason,
)
from activeloc_ros.mission.units import fov_rad_to_deg
from activeloc_ros.mission.yaml_io import dump_yaml, parse_yaml, read_yaml_file
from activeloc_ros.world.occupancy import OccupancyMap, read_map_file

__all__ = [
    'DEFAULT_PRESET', 'MAX_TARGETS', 'MissionError', 'PACKAGE_NAME', 'TARGET_NAME_RE',
    'dump_mission', 'fov_rad_to_deg', 'is_preset_name', 'list_presets', 'load_mission',
    'load_mission_text', 'mission_from_dict', 'mission_to_dict', 'preset_dirs', 'preset_path',
    'seal_mission',
]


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
        data = read_yaml_file(path, str(path))
        mission = mission_from_dict(data, str(path))
        return dataclasses.replace(mission, source=f'preset:{name_or_path}')
    source = os.fspath(name_or_path)
    return mission_from_dict(read_yaml_file(pathlib.Path(source), source), source)


def load_mission_text(text: str, source: str = '<string>',
                      base_dir: Optional[str] = None) -> Mission:
    """
    Parse and validate mission YAML given as text; `source` names it in errors.

    :param base_dir: the folder a map file is relative to (mission_from_dict).
    """
    return mission_from_dict(parse_yaml(text, source), source, base_dir)


def mission_from_dict(data: dict, source: str, base_dir: Optional[str] = None) -> Mission:
    """
    Validate a parsed mission mapping and build the Mission.

    A ``map`` is read from ``map.file`` relative to `base_dir` (default: the folder of
    `source` when that is a file, else the working directory) and pinned by its sha256. A
    written ``map.sha256`` must match the files; when the files are not there (a mission
    embedded in a policy file, read elsewhere), a written sha256 is kept and the map has no
    path.

    :param data: the mapping, as read from YAML (see docs/config_schema.md for the schema).
    :param source: names the origin in error messages and becomes ``Mission.source``.
    :param base_dir: the folder map files are relative to.
    :return: a Mission with ``canonical_yaml`` and ``sha256`` filled in.
    :raises MissionError: on the first invalid field.
    """
    if data is None:
        raise MissionError(source, '', 'must be a YAML mapping, got an empty document')
    if not isinstance(data, dict):
        raise MissionError(source, '', 'must be a YAML mapping at the top level, got '
                                       f'{type_name(data)}')
    parameter_file = ros_parameter_file_reason(data)
    if parameter_file:  # say so, rather than 'robot_sim: unknown key'
        raise MissionError(source, '', parameter_file)
    try:
        mission = schema.build(Mission, data)
    except FieldError as exc:
        raise MissionError(source, exc.path, exc.reason) from None
    if mission.map is not None:
        mission = dataclasses.replace(mission, map=_pinned_map(mission.map, source, base_dir))
    return _sealed(mission, source)


def _pinned_map(config: MapConfig, source: str, base_dir: Optional[str]) -> MapConfig:
    """Return the map section with its base_dir and sha256, the files read and checked."""
    if base_dir is None:
        src = pathlib.Path(source)
        base_dir = str(src.parent) if src.is_file() else os.getcwd()
    base_dir = os.path.abspath(base_dir)
    path = os.path.join(base_dir, config.file)
    if not os.path.exists(path) and config.sha256 is not None:
        return dataclasses.replace(config, base_dir='')  # pinned, files elsewhere
    try:
        map_file = read_map_file(path)
        OccupancyMap.from_values(map_file.values, map_file.resolution, map_file.origin,
                                 occupied_thresh=map_file.occupied_thresh,
                                 allow_unknown=config.allow_unknown,
                                 robot_radius_m=config.robot_radius_m)
    except ValueError as exc:
        raise MissionError(source, 'map.file', str(exc)) from None
    if config.sha256 is not None and config.sha256 != map_file.sha256:
        raise MissionError(source, 'map.sha256', f'the map files ({path}) have sha256 '
                           f'{map_file.sha256}, the mission pins {config.sha256}')
    return dataclasses.replace(config, base_dir=base_dir, sha256=map_file.sha256)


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
    name = source or '<mission>'
    try:
        text = dump_mission(mission)
    except FieldError as exc:
        raise MissionError(name, exc.path, exc.reason) from None
    except (TypeError, ValueError) as exc:
        raise MissionError(name, '', str(exc)) from None
    base_dir = mission.map.base_dir or None if mission.map is not None else None
    return mission_from_dict(parse_yaml(text, name), source, base_dir)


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
    return dump_yaml(mission_to_dict(mission))


def mission_to_dict(mission: Mission) -> Dict[str, Any]:
    """Return the canonical plain-Python mapping of `mission` (what dump_mission writes)."""
    return schema.to_dict(mission)
