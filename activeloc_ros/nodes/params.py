"""
Parameters of the nodes: one declaration call and one validation callback.

:class:`NodeParameters` declares each parameter with its descriptor (description, a float or
integer range, a choice of values, read-only) in one call, and is the node's one
on-set-parameters callback. Ranges and read-only are enforced by rclpy itself from the
descriptor (its reasons, e.g. 'Trying to set a read-only parameter: mission.', come first);
the callback checks them again and adds what a descriptor cannot say: a float is finite and
a value is one of the choices. The callback is registered before the first declaration, so a
bad initial value (an override or a params file) makes ``declare`` raise
:class:`rclpy.exceptions.InvalidParameterValueException`, and a bad update at run time is
refused with the old value kept and a reason of the form ``parameter <name> must ...``.
"""

from dataclasses import dataclass
import math
from typing import Any, Callable, Optional, Sequence, Tuple

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult,
)
from rclpy.node import Node


@dataclass(frozen=True)
class _Rule:
    bounds: Optional[Tuple[float, float]]
    choices: Optional[Tuple[Any, ...]]
    read_only: bool
    check: Optional[Callable[[Any], str]] = None


def _refuse(reason: str) -> SetParametersResult:
    return SetParametersResult(successful=False, reason=reason)


class NodeParameters:
    """
    Declare a node's parameters and validate every later change of them.

    :param node: the node; this registers :meth:`validate` as its on-set-parameters
        callback, so build it before the first ``declare``.
    """

    def __init__(self, node: Node):
        self._node = node
        self._rules = {}
        node.add_on_set_parameters_callback(self.validate)

    def declare(self, name: str, default, description: str, *,
                bounds: Optional[Tuple[float, float]] = None,
                choices: Optional[Sequence] = None, read_only: bool = False,
                check: Optional[Callable[[Any], str]] = None):
        """
        Declare a parameter with its descriptor and return its (possibly overridden) value.

        :param bounds: inclusive (low, high); an integer range for an int default, a
            floating-point range otherwise.
        :param choices: the values allowed (named in ``additional_constraints``).
        :param check: returns why a value is refused ('' if it is not), for rules a
            descriptor cannot say (the elements of an array).
        :raises InvalidParameterValueException: the initial value breaks a rule.
        """
        descriptor = ParameterDescriptor(description=description, read_only=read_only)
        if bounds is not None:
            low, high = bounds
            if isinstance(default, int) and not isinstance(default, bool):
                descriptor.integer_range = [IntegerRange(from_value=int(low),
                                                         to_value=int(high), step=1)]
            else:
                descriptor.floating_point_range = [FloatingPointRange(
                    from_value=float(low), to_value=float(high), step=0.0)]
        if choices is not None:
            choices = tuple(choices)
            descriptor.additional_constraints = \
                'one of ' + ', '.join(repr(c) for c in choices)
        self._rules[name] = _Rule(bounds, choices, read_only, check)
        return self._node.declare_parameter(name, default, descriptor).value

    def validate(self, parameters) -> SetParametersResult:
        """Check parameters against their rules: the on-set-parameters callback."""
        for parameter in parameters:
            rule = self._rules.get(parameter.name)
            if rule is None:
                continue
            reason = self._check(parameter.name, parameter.value, rule)
            if reason:
                return _refuse(reason)
        return SetParametersResult(successful=True)

    def _check(self, name: str, value, rule: _Rule) -> str:
        """Return why `value` breaks `rule` ('' if it does not)."""
        if rule.read_only and self._node.has_parameter(name):  # declared: a change
            return f'parameter {name} is read-only'
        if isinstance(value, float) and not math.isfinite(value):
            return f'parameter {name} must be finite, got {value!r}'
        if rule.bounds is not None and isinstance(value, (int, float)) and \
                not isinstance(value, bool):
            low, high = rule.bounds
            # rclpy accepts a float within its relative tolerance of an edge; so does this.
            near = isinstance(value, float) and any(
                math.isclose(value, edge, rel_tol=Node.PARAM_REL_TOL) for edge in (low, high))
            if not (low <= value <= high or near):
                return f'parameter {name} must be in [{low!r}, {high!r}], got {value!r}'
        if rule.choices is not None and value not in rule.choices:
            return f'parameter {name} must be one of {rule.choices}, got {value!r}'
        if rule.check is not None:
            reason = rule.check(value)
            if reason:
                return f'parameter {name} {reason}'
        return ''
