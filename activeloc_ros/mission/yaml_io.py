"""
Reading and writing mission YAML with PyYAML: duplicate keys refused, YAML 1.2 floats.

Plain PyYAML implements YAML 1.1, which reads ``5e-4`` as a string and silently keeps the
last of two equal keys; the loader here reads such a plain scalar as a float and refuses a
duplicate key. The dumper writes the canonical text: block mappings with block sequences
indented under their key, lists of scalars in flow style, floats as their ``repr`` (with
``.0`` before an exponent, so they read back as floats). See the module docstring of
:mod:`activeloc_ros.mission.schema` for why this is not ruamel.yaml.
"""

import pathlib
import re
from typing import Any

from activeloc_ros.mission.errors import MissionError
import yaml

_YAML12_FLOAT_RE = re.compile(r'^[-+]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)[eE][-+]?[0-9]+$')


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


def parse_yaml(text: str, source: str) -> Any:
    """Parse mission YAML `text`; any failure is a MissionError naming `source`."""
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


def read_yaml_file(path: pathlib.Path, source: str) -> Any:
    """Read and parse the YAML file `path`; `source` names it in errors."""
    if not path.exists():
        raise MissionError(source, '', 'file does not exist')
    try:
        text = path.read_text(encoding='utf-8')
    except UnicodeDecodeError:
        raise MissionError(source, '', 'not a UTF-8 text file (not YAML)') from None
    except OSError as exc:
        raise MissionError(source, '', f'cannot read file: {exc.strerror or exc}') from None
    return parse_yaml(text, source)


def dump_yaml(data: Any) -> str:
    """Return the canonical YAML text of plain data: sorted keys, block style."""
    return yaml.dump(data, Dumper=_Dumper, sort_keys=True, default_flow_style=False,
                     allow_unicode=True, width=4096)


def scalar_text(value: Any) -> str:
    """Return `value` as the dumper writes it inline, e.g. '0.0005', '[]', 'null'."""
    text = yaml.dump(value, Dumper=_Dumper, default_flow_style=True, width=4096)
    return text.removesuffix('\n...\n').strip()
