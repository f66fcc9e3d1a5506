"""Declaring validated, documented ROS parameters (shared by the plant, estimator and
controller nodes).

``declare_all(node, SPECS)`` declares every parameter read-only with a ParameterDescriptor
(description, range, allowed values) and returns their values as a dict; any bad value
(out of range, wrong type, not one of the choices) raises :class:`ParameterError` whose
message starts with the parameter's name, so a node can print it and exit non-zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException


class ParameterError(ValueError):
    """A parameter value the node cannot run with; ``name`` is the parameter."""

    def __init__(self, name: str, why: str):
        super().__init__(f"invalid parameter '{name}': {why}")
        self.name = name


@dataclass(frozen=True)
class Spec:
    name: str
    default: object
    description: str
    lo: float | None = None      # inclusive range for numbers
    hi: float | None = None
    choices: tuple | None = None  # allowed values for strings

    def descriptor(self) -> ParameterDescriptor:
        d = ParameterDescriptor(name=self.name, description=self.description, read_only=True)
        if isinstance(self.default, bool):
            pass
        elif isinstance(self.default, int) and (self.lo is not None or self.hi is not None):
            d.integer_range = [IntegerRange(from_value=int(self.lo if self.lo is not None else -2**63),
                                            to_value=int(self.hi if self.hi is not None else 2**63 - 1),
                                            step=1)]
        elif isinstance(self.default, float) and (self.lo is not None or self.hi is not None):
            d.floating_point_range = [FloatingPointRange(
                from_value=float(self.lo if self.lo is not None else -math.inf),
                to_value=float(self.hi if self.hi is not None else math.inf), step=0.0)]
        if self.choices:
            d.additional_constraints = "one of: " + ", ".join(map(str, self.choices))
        return d


def declare_all(node, specs) -> dict:
    """Declare ``specs`` on ``node``; return {name: value}; raise ParameterError if bad."""
    values = {}
    for s in specs:
        try:
            p = node.declare_parameter(s.name, s.default, s.descriptor())
        except ParameterException as e:  # wrong type, out of range (rclpy checks the range)
            raise ParameterError(s.name, _short(e, s)) from None
        v = p.value
        if isinstance(s.default, float) and isinstance(v, float) and not math.isfinite(v):
            raise ParameterError(s.name, f"{v} is not finite")
        if s.choices and v not in s.choices:
            raise ParameterError(s.name, f"{v!r} is not one of {', '.join(map(repr, s.choices))}")
        values[s.name] = v
    return values


def _short(e: Exception, s: Spec) -> str:
    text = " ".join(str(e).split())
    if (s.lo is not None or s.hi is not None) and "range" not in text:
        text += f" (allowed range [{s.lo}, {s.hi}])"
    return text
