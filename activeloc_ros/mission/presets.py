"""
Preset missions: where their YAML files are looked up, by name.

A preset is a mission YAML file directly in a ``config`` directory (``config/<name>.yaml``).
ROS 2 parameter files for the nodes live apart, in ``config/params/`` (installed to
``share/activeloc_ros/config/params/``), so they are never listed or loaded as missions; a
parameter file given as a mission anyway (a path, or a stale copy in an old install's
``config/``) is refused by name (:func:`ros_parameter_file_reason`).
"""

import os
import pathlib
import re
import site
import sys
from typing import Any, List, Optional

from activeloc_ros.mission.errors import MissionError
from activeloc_ros.mission.yaml_io import read_yaml_file

DEFAULT_PRESET = 'hex10'
PACKAGE_NAME = 'activeloc_ros'
ROS_PARAMETERS_KEY = 'ros__parameters'
"""The key under which a ROS 2 parameter file holds a node's parameters."""
PARAMS_SUBDIR = 'params'
"""The folder of ``config/`` that holds the nodes' ROS 2 parameter files, not presets."""

_PRESET_NAME_RE = re.compile(r'^[A-Za-z0-9][A-Za-z0-9_-]*$')
_MAX_NAMESPACE_DEPTH = 16  # rcl allows namespaces as nested keys; a mission is not this deep


def ros_parameter_sections(data: Any) -> List[str]:
    """
    Return the node keys under which `data` (parsed YAML) holds ``ros__parameters``.

    A ROS 2 parameter file maps node names (``robot_sim``, ``/**``, ``/ns/kf``), possibly
    nested as namespaces (``ns: {kf: {ros__parameters: ...}}``), to a mapping with the key
    ``ros__parameters``. The keys are returned joined by '/', in file order; [] if `data`
    has none (every mission).
    """
    sections = []

    def visit(mapping: dict, path: List[str]) -> None:
        if len(path) > _MAX_NAMESPACE_DEPTH:
            return
        for key, value in mapping.items():
            if not isinstance(value, dict):
                continue
            if ROS_PARAMETERS_KEY in value:
                sections.append('/'.join([*path, str(key)]))
            else:
                visit(value, [*path, str(key)])

    if isinstance(data, dict):
        visit(data, [])
    return sections


def ros_parameter_file_reason(data: Any) -> str:
    """Return why parsed YAML `data` is a ROS 2 parameter file, not a mission; '' if not."""
    sections = ros_parameter_sections(data)
    if not sections:
        return ''
    shown = ', '.join(sections[:6]) + (', ...' if len(sections) > 6 else '')
    return (f'is a ROS 2 parameter file ({ROS_PARAMETERS_KEY} under {shown}), not a mission: '
            'pass it to the nodes with --ros-args --params-file FILE; for a mission give a '
            'preset name (activeloc config list) or a mission YAML file')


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


def _is_parameter_file(path: pathlib.Path) -> bool:
    """Return True if the YAML file `path` is a ROS 2 parameter file (not a mission)."""
    try:
        return bool(ros_parameter_sections(read_yaml_file(path, str(path))))
    except MissionError:
        return False  # unreadable: still listed, and loading it says what is wrong


def list_presets() -> List[str]:
    """
    Return the sorted names of all presets found in :func:`preset_dirs`.

    ROS 2 parameter files are left out, so that a stale ``config/nodes.yaml`` of an older
    install is not offered as a mission.
    """
    names = set()
    for directory in preset_dirs():
        names.update(p.stem for p in directory.glob('*.yaml')
                     if p.is_file() and not _is_parameter_file(p))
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
