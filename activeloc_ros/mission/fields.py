"""
Leaf kinds of the mission schema: what one YAML value may be, how it is read and written.

A model field gets its kind from a constructor here, e.g. ``number(36.0, low=0,
low_open=True, doc='...')``, which returns a ``dataclasses.field`` whose metadata holds a
spec under :data:`SPEC`. The walker in :mod:`activeloc_ros.mission.schema` reads that
metadata to validate the field, to write it into the canonical YAML and to document it in
docs/config_schema.md; nothing else describes the field.

Every check raises :class:`~activeloc_ros.mission.errors.FieldError` with the field path.
"""

import dataclasses
import math
import numbers
import re
from typing import Any, Callable, List, Optional, Tuple

from activeloc_ros.mission.errors import FieldError
from activeloc_ros.mission.spd import (
    NotPositiveDefiniteError, NotSymmetricError, symmetrized_spd, SYMMETRY_RTOL,
)
import numpy as np

#: The metadata key under which a model field carries its spec.
SPEC = 'activeloc_ros.mission.spec'
MISSING = dataclasses.MISSING


def type_name(value) -> str:
    """Describe `value` for an error message: 'null', 'bool True', 'list', "str 'x'"."""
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


def frozen_array(values, shape) -> np.ndarray:
    """Return `values` as a read-only float array of `shape`."""
    arr = np.array(values, dtype=float).reshape(shape)
    arr.setflags(write=False)
    return arr


def float_list(values) -> List[float]:
    """Return `values` flattened to a list of Python floats (how arrays are written)."""
    return [float(x) for x in np.asarray(values, dtype=float).ravel()]


def check_number(value, path: str) -> float:
    """Return `value` as a finite float; a bool or a string is not a number."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise FieldError(path, f'must be a number, got {type_name(value)}')
    try:
        result = float(value)
    except OverflowError:
        result = math.inf
    if not math.isfinite(result):
        raise FieldError(path, f'must be finite, got {value!r}')
    return result


def check_integer(value, path: str) -> int:
    """Return `value` as an int; a float such as 10.0 is not an integer."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise FieldError(path, f'must be an integer, got {type_name(value)}')
    return int(value)


def check_sequence(value, path: str, length: Optional[int] = None) -> list:
    """Return `value` (a list, tuple or array) as a list, of `length` entries if given."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise FieldError(path, f'must be a list, got {type_name(value)}')
    if length is not None and len(value) != length:
        raise FieldError(path, f'must have exactly {length} entries, got {len(value)}')
    return list(value)


@dataclasses.dataclass(frozen=True)
class Spec:
    """
    What every field kind has.

    key: the YAML key (default: the attribute name). doc: the meaning, for the docs table.
    optional: null, or leaving the key out, means None. derive: ``f(root) -> value`` for an
    omitted key, where `root` maps the mission's top-level fields built so far by attribute
    name. needs: the top-level fields that `derive` (or the kind itself) reads; they are built
    first. default_doc: how the docs state a derived default.
    """

    key: Optional[str] = None
    doc: str = ''
    optional: bool = False
    derive: Optional[Callable[[dict], Any]] = None
    needs: Tuple[str, ...] = ()
    default_doc: str = ''

    #: The type column of the docs table.
    type_text = ''

    def check(self, value, path: str, ctx) -> Any:
        """Return the model value of the YAML `value` or raise FieldError naming `path`."""
        raise NotImplementedError

    def dump(self, value, path: str, ctx) -> Any:
        """Return the canonical YAML value of the model `value`."""
        raise NotImplementedError

    def rule_text(self) -> str:
        """Return the rule column of the docs table."""
        return ''


@dataclasses.dataclass(frozen=True)
class Number(Spec):
    """A finite number within optional bounds; to_yaml/from_yaml convert units."""

    low: Optional[float] = None
    high: Optional[float] = None
    low_open: bool = False
    high_open: bool = False
    to_yaml: Optional[Callable[[float], float]] = None
    from_yaml: Optional[Callable[[float], float]] = None

    type_text = 'number'

    def check(self, value, path, ctx=None):
        """Check the number and its bounds (in file units), then convert it."""
        x = self._bounded(check_number(value, path), path)
        return self.from_yaml(x) if self.from_yaml else x

    def dump(self, value, path, ctx=None):
        """Write the value as a float, in file units."""
        return self.to_yaml(value) if self.to_yaml else float(value)

    def rule_text(self):
        """State the bounds, e.g. '> 0' or '0 < x < 180'."""
        low = None if self.low is None else (self.low, '<' if self.low_open else '<=')
        high = None if self.high is None else (self.high, '<' if self.high_open else '<=')
        if low and high:
            return f'{low[0]} {low[1]} x {high[1]} {high[0]}'
        if low:
            return f'{">" if self.low_open else ">="} {low[0]}'
        if high:
            return f'{high[1]} {high[0]}'
        return ''

    def _bounded(self, x, path):
        if self.low is not None and (x <= self.low if self.low_open else x < self.low):
            raise FieldError(path, f'must be {">" if self.low_open else ">="} {self.low}, '
                                   f'got {x!r}')
        if self.high is not None and (x >= self.high if self.high_open else x > self.high):
            raise FieldError(path, f'must be {"<" if self.high_open else "<="} {self.high}, '
                                   f'got {x!r}')
        return x


@dataclasses.dataclass(frozen=True)
class Integer(Number):
    """A YAML int (never 10.0) within optional bounds."""

    type_text = 'int'

    def check(self, value, path, ctx=None):
        """Check the integer and its bounds."""
        return self._bounded(check_integer(value, path), path)

    def dump(self, value, path, ctx=None):
        """Write the value as an int; anything else is written as is, for the reload to judge."""
        return int(value) if isinstance(value, numbers.Integral) else value


@dataclasses.dataclass(frozen=True)
class Text(Spec):
    """A non-empty string, optionally matching `pattern`; `why` says why it must."""

    pattern: Optional[re.Pattern] = None
    why: str = ''

    type_text = 'string'

    def check(self, value, path, ctx=None):
        """Check the string (and its pattern)."""
        if not isinstance(value, str):
            raise FieldError(path, f'must be a string, got {type_name(value)} (quote it in YAML)')
        if not value.strip():
            raise FieldError(path, 'must be a non-empty string')
        if self.pattern is not None and not self.pattern.match(value):
            why = f' ({self.why})' if self.why else ''
            raise FieldError(path, f'must match {self.pattern.pattern}{why}, got {value!r}')
        return value

    def dump(self, value, path, ctx=None):
        """Write the string."""
        return value

    def rule_text(self):
        """State the pattern, if any."""
        if self.pattern is None:
            return 'non-empty'
        return f'matches `{self.pattern.pattern}`' + (f' ({self.why})' if self.why else '')


@dataclasses.dataclass(frozen=True)
class Flag(Spec):
    """A YAML boolean: true or false (not 1, 0 or 'yes' as a string)."""

    type_text = 'boolean'

    def check(self, value, path, ctx=None):
        """Check the boolean."""
        if not isinstance(value, bool):
            raise FieldError(path, f'must be true or false, got {type_name(value)}')
        return value

    def dump(self, value, path, ctx=None):
        """Write the boolean."""
        return bool(value)

    def rule_text(self):
        """State the values."""
        return '`true` or `false`'


@dataclasses.dataclass(frozen=True)
class NumberList(Spec):
    """A list of numbers, each checked by `item`; stored as a tuple."""

    item: Number = Number()

    type_text = 'list of numbers'

    def check(self, value, path, ctx=None):
        """Check the list and each entry."""
        items = check_sequence(value, path)
        return tuple(self.item.check(x, f'{path}[{k}]', ctx) for k, x in enumerate(items))

    def dump(self, value, path, ctx=None):
        """Write the list of floats."""
        return float_list(value)

    def rule_text(self):
        """State the entries' rule."""
        rule = self.item.rule_text()
        return f'each {rule}' if rule else ''


@dataclasses.dataclass(frozen=True)
class Point(Spec):
    """A point [x, y] of two finite numbers; stored as a read-only (2,) array."""

    type_text = '[x, y]'

    def check(self, value, path, ctx=None):
        """Check the two coordinates."""
        items = check_sequence(value, path, 2)
        return frozen_array([check_number(x, f'{path}[{k}]') for k, x in enumerate(items)],
                            (2,))

    def dump(self, value, path, ctx=None):
        """Write the coordinates as floats."""
        return float_list(value)


@dataclasses.dataclass(frozen=True)
class Covariance(Spec):
    """A symmetric positive-definite 2x2 matrix; stored symmetrized, read-only."""

    type_text = '[[a, b], [c, d]]'

    def check(self, value, path, ctx=None):
        """Check the entries, the symmetry and the definiteness (mission.spd's rule)."""
        rows = check_sequence(value, path, 2)
        entries = []
        for r, row in enumerate(rows):
            items = check_sequence(row, f'{path}[{r}]', 2)
            entries.append([check_number(x, f'{path}[{r}][{k}]') for k, x in enumerate(items)])
        cov = np.array(entries, dtype=float)
        try:
            return frozen_array(symmetrized_spd(cov), (2, 2))
        except NotSymmetricError:
            raise FieldError(path, f'must be symmetric, got off-diagonal {float(cov[0, 1])!r} '
                                   f'!= {float(cov[1, 0])!r}') from None
        except NotPositiveDefiniteError as exc:
            low, high = (float(e) for e in exc.eigenvalues)
            raise FieldError(path, f'must be positive definite, got eigenvalues {low!r}, '
                                   f'{high!r}') from None

    def dump(self, value, path, ctx=None):
        """Write the two rows as lists of floats."""
        return [float_list(row) for row in np.asarray(value)]

    def rule_text(self):
        """State the symmetry tolerance and definiteness."""
        tolerance = f'{SYMMETRY_RTOL:g}'.replace('e-0', 'e-')
        return (f'symmetric (|b - c| <= {tolerance} max|entry|, stored symmetrized), '
                'positive definite')


def attach(spec: Spec, default=MISSING) -> dataclasses.Field:
    """Return a dataclass field carrying `spec`, with `default` unless it is MISSING."""
    if default is MISSING:
        return dataclasses.field(metadata={SPEC: spec})
    return dataclasses.field(default=default, metadata={SPEC: spec})


def number(default=MISSING, **options) -> dataclasses.Field:
    """Declare a :class:`Number` field; `options` are its attributes."""
    return attach(Number(**options), default)


def integer(default=MISSING, **options) -> dataclasses.Field:
    """Declare an :class:`Integer` field."""
    return attach(Integer(**options), default)


def text(default=MISSING, **options) -> dataclasses.Field:
    """Declare a :class:`Text` field."""
    return attach(Text(**options), default)


def flag(default=MISSING, **options) -> dataclasses.Field:
    """Declare a :class:`Flag` field."""
    return attach(Flag(**options), default)


def number_list(default=(), item: Optional[Number] = None, **options) -> dataclasses.Field:
    """Declare a :class:`NumberList` field whose entries `item` checks."""
    return attach(NumberList(item=item or Number(), **options), default)


def point(default=MISSING, **options) -> dataclasses.Field:
    """Declare a :class:`Point` field."""
    return attach(Point(**options), default)


def covariance(default=MISSING, **options) -> dataclasses.Field:
    """Declare a :class:`Covariance` field."""
    return attach(Covariance(**options), default)
