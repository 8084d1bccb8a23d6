"""
The schema table of docs/config_schema.md, generated from the model's field specs.

``python -m activeloc_ros.mission.schema_doc`` prints the table;
``python -m activeloc_ros.mission.schema_doc --update docs/config_schema.md`` rewrites the
part of that file between the two markers. A test fails when the committed table differs
from :func:`render_table`, so the docs cannot drift from the schema.
"""

import argparse
import dataclasses
import pathlib
import sys
from typing import Iterator, List, NamedTuple, Optional

from activeloc_ros.mission.fields import Spec
from activeloc_ros.mission.model import Mission
from activeloc_ros.mission.schema import (
    is_required, join, Override, Section, Sections, spec_fields, yaml_key,
)
from activeloc_ros.mission.yaml_io import scalar_text

BEGIN = ('<!-- Schema table generated from activeloc_ros/mission/model.py by '
         '`python -m activeloc_ros.mission.schema_doc --update docs/config_schema.md`; '
         'do not edit by hand. -->')
END = '<!-- End of the generated schema table. -->'


class Row(NamedTuple):
    """One documented key; `inherited` names the key its default comes from."""

    path: str
    field: dataclasses.Field
    spec: Spec
    inherited: Optional[str] = None


def rows(cls=Mission, path: str = '', root=None) -> Iterator[Row]:
    """Yield a Row for every key under dataclass `cls`, depth first, in declaration order."""
    root = cls if root is None else root
    for f, spec in spec_fields(cls):
        where = join(path, yaml_key(f, spec))
        yield Row(where, f, spec)
        if isinstance(spec, Section):
            yield from rows(spec.cls, where, root)
        elif isinstance(spec, Sections):
            yield from rows(spec.cls, where + '[]', root)
        elif isinstance(spec, Override):
            base = {g.name: s for g, s in spec_fields(root)}[spec.base]
            for key, (g, s) in spec.specs(base.cls).items():
                yield Row(join(where, key), g, s, inherited=join(spec.base, key))


def default_text(row: Row) -> str:
    """Return the default column: the written default, or what an omitted key means."""
    f, spec = row.field, row.spec
    if row.inherited:
        return f'`{row.inherited}`'
    if spec.default_doc:
        return spec.default_doc
    if isinstance(spec, Section):
        return 'all defaults'
    if is_required(f, spec):
        return '**required**'
    if f.default is None:
        return '`null`'
    return f'`{scalar_text(spec.dump(f.default, row.path, None))}`'


def render_table(cls=Mission) -> str:
    """Return the Markdown table of every key of the mission schema."""
    lines = ['| key | type | rule | default | meaning |', '|---|---|---|---|---|']
    for row in rows(cls):
        kind = row.spec.type_text + (' or null' if row.spec.optional else '')
        cells = [f'`{row.path}`', kind, row.spec.rule_text(), default_text(row), row.spec.doc]
        lines.append('| ' + ' | '.join(_cell(c) for c in cells) + ' |')
    return '\n'.join(lines) + '\n'


def _cell(text: str) -> str:
    return text.replace('|', '\\|')


def splice(document: str, table: str) -> str:
    """Return `document` with the text between the BEGIN and END lines replaced by `table`."""
    start = document.find(BEGIN)
    stop = document.find(END)
    if start < 0 or stop < start:
        raise ValueError('the schema table markers are missing or out of order')
    head = document[:start + len(BEGIN)]
    return f'{head}\n{table}{document[stop:]}'


def generated_section(document: str) -> str:
    """Return the text between the BEGIN and END lines of `document`."""
    start = document.find(BEGIN)
    stop = document.find(END)
    if start < 0 or stop < start:
        raise ValueError('the schema table markers are missing or out of order')
    return document[start + len(BEGIN) + 1:stop]


def main(argv: Optional[List[str]] = None) -> int:
    """Print the table, or write it into a Markdown file between its markers."""
    parser = argparse.ArgumentParser(
        prog='python -m activeloc_ros.mission.schema_doc',
        description='Print the mission schema table generated from the model, or update it '
                    'in a Markdown file between its marker lines.')
    parser.add_argument('--update', metavar='FILE', type=pathlib.Path,
                        help='rewrite the table in FILE (e.g. docs/config_schema.md)')
    args = parser.parse_args(argv)
    table = render_table()
    if args.update is None:
        sys.stdout.write(table)
        return 0
    document = args.update.read_text(encoding='utf-8')
    try:
        updated = splice(document, table)
    except ValueError as exc:
        print(f'error: {args.update}: {exc}', file=sys.stderr)
        return 2
    args.update.write_text(updated, encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
