"""
The mission schema's one walker, and its composite kinds (sections, lists, overrides).

:mod:`activeloc_ros.mission.model` declares every YAML field once, as a dataclass field whose
metadata holds its spec: a value kind from :mod:`activeloc_ros.mission.fields`, or one of
the composite kinds here. From those specs alone this module validates a parsed mapping into
the model (:func:`build`) and writes a model back as the canonical mapping
(:func:`to_dict`); :mod:`activeloc_ros.mission.schema_doc` renders the same specs as the table
in docs/config_schema.md. Adding a field to the model is the whole change.

Why dataclass metadata and PyYAML, not pydantic or ruamel.yaml: the package must install
with rosdep alone on ROS 2 Jazzy (Ubuntu 24.04 noble). rosdep's ``python3-pydantic`` key
resolves there to the apt package python3-pydantic 1.10.14, pydantic v1, and rosdep has no
pip key for pydantic. v1 has no ``ConfigDict(strict=True)``: it turns ``'1.0'`` and ``true``
into floats unless every field uses a Strict* type, while pip brings v2, whose API differs;
a model would have to serve both majors, and their error texts would still need mapping
onto ``<source>: <field path>: <reason>``. rosdep's ``python3-ruamel.yaml`` resolves to
noble's python3-ruamel.yaml 0.17.21 (universe) while PyPI serves 0.19; 0.18.0 removed the
PyYAML-style ``load``/``dump`` functions, so code must keep to the ``YAML()`` object API
across those versions; its emitter writes other text than PyYAML's, and the canonical text
(every policy file embeds its sha256) must stay byte-identical. All it would replace is a
duplicate-key check and a YAML 1.2 float resolver of some 40 lines on PyYAML
(``python3-yaml``, noble 6.0.1, already a dependency; see :mod:`.yaml_io`). The standard
library's dataclasses carry the schema as field metadata, and one walker does the rest.
"""

import dataclasses
from typing import Any, Callable, Dict, List, Optional, Tuple

from activeloc_ros.mission.errors import FieldError
from activeloc_ros.mission.fields import attach, check_sequence, MISSING, SPEC, Spec, type_name


class Context:
    """The mission's top-level fields by attribute name, built (or being written) so far."""

    def __init__(self, root: Optional[Dict[str, Any]] = None):
        self.root = {} if root is None else root


def spec_fields(cls) -> List[Tuple[dataclasses.Field, Spec]]:
    """Return (field, spec) of the fields of dataclass `cls` that carry a spec, in order."""
    return [(f, f.metadata[SPEC]) for f in dataclasses.fields(cls) if SPEC in f.metadata]


def yaml_key(field: dataclasses.Field, spec: Spec) -> str:
    """Return the YAML key of `field`."""
    return spec.key or field.name


def join(prefix: str, key: str) -> str:
    """Return the field path of `key` under `prefix`."""
    return f'{prefix}.{key}' if prefix else key


def is_required(field: dataclasses.Field, spec: Spec) -> bool:
    """Return True if `field` must be given: it has no default and is not a section."""
    return (field.default is MISSING and field.default_factory is MISSING
            and not isinstance(spec, Section) and not spec.optional)


def build(cls, data: dict, ctx: Optional[Context] = None, path: str = '',
          watch: Optional[Dict[str, Callable[[Any, str], None]]] = None):
    """
    Validate the mapping `data` against the specs of `cls` and return the instance.

    Unknown keys are reported first (in the mapping's order), then missing required keys,
    then fields in declaration order; at the top level (no `ctx`) a field comes after the
    fields its subtree ``needs``. `watch` maps attribute names to callbacks called with each
    built value and its path (a list's uniqueness check).

    :raises FieldError: on the first invalid field.
    """
    top = ctx is None
    ctx = Context() if top else ctx
    entries = spec_fields(cls)
    keys = {yaml_key(f, s): (f, s) for f, s in entries}
    for key in data:
        if key not in keys:
            raise FieldError(join(path, str(key)),
                             f'unknown key (allowed: {", ".join(sorted(keys))})')
    for key, (f, s) in keys.items():
        if key not in data and is_required(f, s):
            raise FieldError(join(path, key), 'required')
    values = {}
    for f, s in (_dependency_order(entries) if top else entries):
        key = yaml_key(f, s)
        where = join(path, key)
        if key not in data:
            value = _absent(f, s, where, ctx)
        elif data[key] is None and s.optional:
            value = None
        else:
            value = s.check(data[key], where, ctx)
        if watch and f.name in watch:
            watch[f.name](value, where)
        values[f.name] = value
        if top:
            ctx.root[f.name] = value
    # Rules between the fields of one section: (attribute, check(values) -> reason or '').
    for name, rule in getattr(cls, 'SCHEMA_RULES', ()):
        reason = rule(values)
        if reason:
            spec = dict(entries)
            field = next(f for f in spec if f.name == name)
            raise FieldError(join(path, yaml_key(field, spec[field])), reason)
    return cls(**values)


def to_dict(obj, ctx: Optional[Context] = None, path: str = '') -> Dict[str, Any]:
    """
    Return the canonical mapping of the dataclass instance `obj` (what the YAML file holds).

    Every field is explicit: defaults written out, absent optionals as None.

    :raises FieldError: for a non-optional field that is None.
    :raises TypeError, ValueError: for a value of the wrong kind (e.g. ``float('x')``).
    """
    if ctx is None:
        ctx = Context({f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)})
    out = {}
    for f, s in spec_fields(type(obj)):
        key = yaml_key(f, s)
        where = join(path, key)
        value = getattr(obj, f.name)
        if value is None and isinstance(s, Section):
            # An absent optional section is left out, so that adding one to the schema
            # leaves the canonical text (and sha256) of every mission without it unchanged.
            if not s.optional:
                raise FieldError(where, 'is None; build missions with mission_from_dict')
            continue
        if value is None:
            if not s.optional:
                raise FieldError(where, 'is None; build missions with mission_from_dict')
            out[key] = None
        else:
            out[key] = s.dump(value, where, ctx)
    return out


def _absent(field, spec, where, ctx):
    if spec.derive is not None:
        return spec.derive(ctx.root)
    if isinstance(spec, Section) and not spec.optional:
        return spec.check({}, where, ctx)
    if field.default is None:
        return None
    # Through the same check as a written value, so a default obeys the field's own rule.
    return spec.check(spec.dump(field.default, where, ctx), where, ctx)


def needs_of(spec: Spec) -> set:
    """Return the top-level fields that `spec` and everything under it read."""
    result = set(spec.needs)
    if isinstance(spec, (Section, Sections)):
        for _, inner in spec_fields(spec.cls):
            result |= needs_of(inner)
    return result


def _dependency_order(entries):
    names = {f.name for f, _ in entries}
    done, order, pending = set(), [], list(entries)
    while pending:
        ready = [e for e in pending if (needs_of(e[1]) & names) - {e[0].name} <= done]
        if not ready:
            raise TypeError(f'circular needs among {[f.name for f, _ in pending]}')
        order.append(ready[0])
        done.add(ready[0][0].name)
        pending.remove(ready[0])
    return order


@dataclasses.dataclass(frozen=True)
class Section(Spec):
    """
    A nested mapping of the fields of dataclass `cls`; omitted: all its defaults.

    An optional section (``optional=True``) is None when omitted or null instead.
    """

    cls: type = None

    type_text = 'mapping'

    def check(self, value, path, ctx, watch=None):
        """Check the mapping and build `cls`."""
        if not isinstance(value, dict):
            raise FieldError(path, f'must be a mapping, got {type_name(value)}')
        return build(self.cls, value, ctx, path, watch)

    def dump(self, value, path, ctx):
        """Write the section's mapping."""
        return to_dict(value, ctx, path)


@dataclasses.dataclass(frozen=True)
class Sections(Spec):
    """A list of `min_items`..`max_items` mappings of `cls`; `unique` names a unique field."""

    cls: type = None
    noun: str = 'entry'
    min_items: int = 0
    max_items: Optional[int] = None
    unique: Optional[str] = None

    type_text = 'list of mappings'

    def check(self, value, path, ctx):
        """Check the list's length, each entry and the uniqueness; return a tuple."""
        items = check_sequence(value, path)
        if len(items) < self.min_items:
            many = 'one' if self.min_items == 1 else str(self.min_items)
            raise FieldError(path, f'must contain at least {many} {self.noun}'
                                   f'{"" if self.min_items == 1 else "s"}')
        if self.max_items is not None and len(items) > self.max_items:
            raise FieldError(path, f'at most {self.max_items} {self.noun}s are supported, '
                                   f'got {len(items)}')
        seen = {}
        result = []
        for i, item in enumerate(items):
            watch = None
            if self.unique:
                watch = {self.unique: self._unique_check(seen, path, i)}
            result.append(Section(cls=self.cls).check(item, f'{path}[{i}]', ctx, watch))
        return tuple(result)

    def _unique_check(self, seen, path, index):
        def check(value, where):
            if value in seen:
                raise FieldError(where, f'duplicate {self.noun} {self.unique} {value!r} '
                                        f'(also {path}[{seen[value]}])')
            seen[value] = index
        return check

    def dump(self, value, path, ctx):
        """Write the list of mappings."""
        return [to_dict(item, ctx, f'{path}[{i}]') for i, item in enumerate(value)]

    def rule_text(self):
        """State the length and the uniqueness."""
        high = '' if self.max_items is None else f' to {self.max_items}'
        unique = f'; `{self.unique}` unique' if self.unique else ''
        return f'{self.min_items}{high} {self.noun}s{unique}'


@dataclasses.dataclass(frozen=True)
class Override(Spec):
    """
    Optional changes to the top-level section `base`, limited to `keys` (YAML keys).

    Keys left out take base's values; an override equal to `base` is stored as None.
    """

    base: str = ''
    keys: Tuple[str, ...] = ()

    type_text = 'mapping'

    def check(self, value, path, ctx):
        """Check the allowed keys against base's specs; return the changed base or None."""
        base = ctx.root[self.base]
        if not isinstance(value, dict):
            raise FieldError(path, f'must be a mapping, got {type_name(value)}')
        specs = self.specs(type(base))
        for key in value:
            if key not in specs:
                raise FieldError(join(path, str(key)),
                                 f'unknown key (allowed: {", ".join(sorted(specs))})')
        changes = {f.name: s.check(value[key], join(path, key), ctx)
                   for key, (f, s) in specs.items() if key in value}
        if all(v == getattr(base, name) for name, v in changes.items()):
            return None
        return dataclasses.replace(base, **changes)

    def dump(self, value, path, ctx):
        """Write the allowed keys, or None when nothing differs from base."""
        base = ctx.root[self.base]
        if value == base:
            return None
        specs = self.specs(type(base))
        fixed = [f.name for f, s in spec_fields(type(base)) if yaml_key(f, s) not in specs]
        if any(getattr(value, name) != getattr(base, name) for name in fixed):
            raise FieldError(path, f'may only change {", ".join(self.keys)} of {self.base}')
        return {key: s.dump(getattr(value, f.name), join(path, key), ctx)
                for key, (f, s) in specs.items()}

    def specs(self, base_cls) -> Dict[str, Tuple[dataclasses.Field, Spec]]:
        """Return {YAML key: (field, spec)} of base's fields that may be overridden."""
        return {yaml_key(f, s): (f, s) for f, s in spec_fields(base_cls)
                if yaml_key(f, s) in self.keys}

    def rule_text(self):
        """State which keys may change, and the normalization."""
        keys = ', '.join(f'`{k}`' for k in self.keys)
        return f'only {keys}; equal to `{self.base}`: stored as null'


def section(cls, default=MISSING, **options) -> dataclasses.Field:
    """Declare a :class:`Section` field of dataclass `cls`."""
    return attach(Section(cls=cls, **options), default)


def sections(cls, **options) -> dataclasses.Field:
    """Declare a :class:`Sections` field (a required list of `cls` mappings)."""
    return attach(Sections(cls=cls, **options), MISSING)


def override(base: str, keys: Tuple[str, ...], **options) -> dataclasses.Field:
    """Declare an optional :class:`Override` of the top-level section `base` (default None)."""
    spec = Override(base=base, keys=tuple(keys), optional=True, needs=(base,), **options)
    return attach(spec, None)
