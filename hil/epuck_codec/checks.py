"""Checks on the values that go on the e-puck wire: the wheel choke point
(DESIGN.md decision 9, :func:`check_wheel_steps`) and the int16 / byte field
checks every encoder uses."""
from __future__ import annotations

import math
import numbers

INT16_MIN, INT16_MAX = -32768, 32767


def wrap_int16(value: int) -> int:
    """Wrap an integer to the int16 range as a 16-bit counter does."""
    return ((int(value) + 32768) & 0xFFFF) - 32768


def _check_int16(name: str, value: int) -> int:
    if type(value) is int and INT16_MIN <= value <= INT16_MAX:
        return value
    if isinstance(value, bool) or not isinstance(value, int):
        try:
            iv = int(value)
        except (TypeError, ValueError):
            raise TypeError(f"{name} must be an integer, got {value!r}") from None
        if iv != value:
            raise TypeError(f"{name} must be an integer, got {value!r}")
        value = iv
    if not INT16_MIN <= value <= INT16_MAX:
        raise ValueError(f"{name}={value} does not fit in int16")
    return value


class UnsafeWheelCommand(ValueError):
    """A wheel command that must never reach a robot (non-finite, out of range)."""


def check_wheel_steps(left, right, limit: int) -> tuple[int, int]:
    """THE choke point (DESIGN.md decision 9): every wheel command passes here
    right before a link encodes it, whatever produced it.

    Each value must be a real number, finite and within ``+-limit`` steps/s
    (the firmware's limit); it becomes a Python ``int`` by rounding a float
    already known to be in range, so the conversion cannot wrap (numpy's
    ``rint(nan).astype(int)`` is INT64_MIN, which is refused here, not
    clamped).  Raises :class:`UnsafeWheelCommand` (a ``ValueError``) or
    ``TypeError``; never returns a value it did not check."""
    return _wheel_value("left", left, limit), _wheel_value("right", right, limit)


def _wheel_value(name: str, v, limit: int) -> int:
    # fast paths for the common exact types (same checks, same result)
    t = type(v)
    if t is int:
        if -limit <= v <= limit:
            return v
    elif t is float or isinstance(v, float):     # numpy.float64 is a float
        f = float(v)
        if -limit - 0.5 < f < limit + 0.5:       # false for nan and +-inf
            iv = int(round(f))
            if -limit <= iv <= limit:
                return iv
    return _wheel_value_checked(name, v, limit)


def _wheel_value_checked(name: str, v, limit: int) -> int:
    if isinstance(v, bool) or type(v).__name__ == "bool_" or not isinstance(v, numbers.Real):
        raise TypeError(f"{name} wheel speed must be a number of steps/s, got {v!r}")
    if isinstance(v, numbers.Integral):
        iv = int(v)                        # exact: no float round trip
    else:
        f = float(v)
        if not math.isfinite(f):
            raise UnsafeWheelCommand(f"{name} wheel speed must be finite, got {v!r}")
        if not -limit - 0.5 < f < limit + 0.5:
            raise UnsafeWheelCommand(f"{name} wheel speed {v!r} steps/s is outside +-{limit}")
        iv = int(round(f))
    if not -limit <= iv <= limit:
        raise UnsafeWheelCommand(f"{name} wheel speed {v!r} steps/s is outside +-{limit}")
    return iv


def _check_u8(name: str, value: int, hi: int = 255) -> int:
    value = int(value)
    if not 0 <= value <= hi:
        raise ValueError(f"{name}={value} out of range 0..{hi}")
    return value
