"""Preset missions: where their YAML files are looked up, by name."""

import os
import pathlib
import re
import site
import sys
from typing import List, Optional

from activeloc_ros.mission.errors import MissionError

DEFAULT_PRESET = 'hex10'
PACKAGE_NAME = 'activeloc_ros'

_PRESET_NAME_RE = re.compile(r'^[A-Za-z0-9][A-Za-z0-9_-]*$')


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
