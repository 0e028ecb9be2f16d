"""ROS parameters declared from the core's parameter dataclasses.

Each field of a :mod:`carry_follower.params` group becomes one ROS parameter
``<group>.<field>`` with a ``ParameterDescriptor`` (description with unit,
type, range, read-only unless the field is marked run-time changeable).  A
node reads them once into the frozen dataclass; a bad value fails at start-up
with :class:`~carry_follower.params.ParameterError` naming the parameter, the
value and the rule.
"""

from __future__ import annotations

import sys
from dataclasses import fields

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange,
                                ParameterDescriptor, ParameterType)
from rclpy.exceptions import (InvalidParameterTypeException,
                              InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.node import Node

from ..params import ParameterError

_FLOAT_MAX = sys.float_info.max
_INT_MAX = 2 ** 31 - 1


def _descriptor(name: str, f, default) -> ParameterDescriptor:
    meta = f.metadata
    desc = meta.get("description", "")
    if meta.get("unit"):
        desc += f" [{meta['unit']}]"
    if meta.get("choices"):
        desc += f"; one of {list(meta['choices'])}"
    d = ParameterDescriptor(name=name, description=desc,
                            read_only=not meta.get("runtime", False))
    lo, hi = meta.get("lo"), meta.get("hi")
    if isinstance(default, bool):
        d.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        d.type = ParameterType.PARAMETER_INTEGER
        if lo is not None or hi is not None:
            d.integer_range = [IntegerRange(
                from_value=int(lo) if lo is not None else -_INT_MAX,
                to_value=int(hi) if hi is not None else _INT_MAX, step=1)]
    elif isinstance(default, float):
        d.type = ParameterType.PARAMETER_DOUBLE
        if lo is not None or hi is not None:
            # Open bounds (> 0) are checked by the dataclass, which names
            # the rule; the descriptor shows the closed range.
            d.floating_point_range = [FloatingPointRange(
                from_value=float(lo) if lo is not None else -_FLOAT_MAX,
                to_value=float(hi) if hi is not None else _FLOAT_MAX,
                step=0.0)]
    elif isinstance(default, str):
        d.type = ParameterType.PARAMETER_STRING
    elif isinstance(default, tuple):
        d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    return d


def declare_value(node: Node, name: str, default, descriptor):
    """Declare one parameter; turn rclpy's errors into ParameterError."""
    try:
        param = node.declare_parameter(name, default, descriptor)
    except InvalidParameterTypeException as exc:
        raise ParameterError(
            f"{name}: wrong type ({exc}); expected "
            f"{type(default).__name__}, e.g. {default!r}") from None
    except InvalidParameterValueException as exc:
        raise ParameterError(f"{name}: {exc}") from None
    try:
        value = param.value
    except ParameterUninitializedException:
        raise ParameterError(f"{name}: has no value") from None
    if isinstance(default, float) and isinstance(value, int):
        value = float(value)
    if isinstance(default, tuple):
        value = tuple(value)
    return value


def declare_group_values(node: Node, group_cls, defaults=None) -> dict:
    """Declare every field of ``group_cls``; return the values, not yet
    validated as a group (a lifecycle node validates them on configure)."""
    defaults = defaults if defaults is not None else group_cls()
    values = {}
    for f in fields(group_cls):
        name = f"{group_cls.GROUP}.{f.name}"
        default = getattr(defaults, f.name)
        values[f.name] = declare_value(node, name, default,
                                       _descriptor(name, f, default))
    return values


def declare_group(node: Node, group_cls, defaults=None):
    """Declare every field of ``group_cls`` and return the validated group."""
    return group_cls.from_mapping(
        declare_group_values(node, group_cls, defaults))


def read_group(node: Node, group_cls):
    """The declared ``group_cls`` parameters' current values, validated as
    the group (:class:`~carry_follower.params.ParameterError` names the
    parameter, the value and the rule)."""
    defaults = group_cls()
    values = {}
    for f in fields(group_cls):
        default = getattr(defaults, f.name)
        value = node.get_parameter(f"{group_cls.GROUP}.{f.name}").value
        if isinstance(default, float) and isinstance(value, int):
            value = float(value)
        if isinstance(default, tuple):
            value = tuple(value)
        values[f.name] = value
    return group_cls.from_mapping(values)


def declare_plain(node: Node, name: str, default, description: str,
                  read_only: bool = True, lo=None, hi=None):
    """A node option that is not part of the core's groups."""
    class _F:  # minimal stand-in for a dataclass field
        metadata = {"description": description, "lo": lo, "hi": hi,
                    "runtime": not read_only}
    d = _descriptor(name, _F, default)
    if isinstance(default, list):
        d.type = (ParameterType.PARAMETER_STRING_ARRAY
                  if all(isinstance(x, str) for x in default)
                  else ParameterType.PARAMETER_DOUBLE_ARRAY)
    value = declare_value(node, name, default, d)
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ParameterError(f"{name} = {value!r}: must be in [{lo}, {hi}]")
    return value
