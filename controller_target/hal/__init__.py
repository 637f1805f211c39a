"""Hardware abstraction layer of the firmware emulator: what sits between the control law and
the pins of the MCU.

* :mod:`.encoder`: joint angle <-> motor-side quadrature counts in a wrapping 32-bit counter.
* :mod:`.velocity`: velocity estimate from encoder positions (difference + low-pass).
* :mod:`.pwm`: joint torque command -> amplifier current -> PWM duty in timer counts.
* :mod:`.delay`: delay lines in ticks and the microsecond/substep conversions.

Every block is pure numeric code: no sockets, no clocks, no threads. Parameters are plain
frozen dataclasses holding float64 arrays of shape ``(n,)``, checked once when they are
built (:func:`joint_array`); the per-tick functions trust them.

This module also holds :class:`ParameterError` and the checks every parameter dataclass of
``controller_target`` uses (HAL, control laws, thermal, safety, reference): :func:`joint_array`
(per-joint vectors), :func:`whole_number` (tick and count settings) and :func:`set_frozen`,
so that a wrong value is reported the same way everywhere: ``"kp must have shape (6,), got
(5,)"``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ParameterError(ValueError):
    """A firmware block got a parameter or input of the wrong shape or value.

    The message names the parameter, what was given and what was expected.
    """


def joint_array(x: Any, n: int | None, name: str, unit: str = "", *, min_value: float | None = None,
                strict: bool = False, nonzero: bool = False) -> np.ndarray:
    """``x`` as a finite, read-only float64 array of shape ``(n,)``.

    A scalar is broadcast to ``n`` joints (``n`` must then be given). ``n = None`` accepts any
    1-D length >= 1. ``min_value`` with ``strict`` demands ``x > min_value``, without it
    ``x >= min_value``; ``nonzero`` refuses zeros. Raises :class:`ParameterError` saying what
    was expected.
    """
    try:
        a = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be numbers{_in(unit)}, got {x!r}") from None
    if a.ndim == 0:
        if n is None:
            raise ParameterError(f"{name} must be a vector with one value per joint, got the "
                                 f"scalar {x!r}")
        a = np.full(n, float(a))
    if a.ndim != 1 or (n is not None and a.shape != (n,)) or a.shape[0] == 0:
        want = f"({n},)" if n is not None else "(n,) with n >= 1"
        raise ParameterError(f"{name} must have shape {want}, got {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        j = int(np.argmax(bad))
        raise ParameterError(f"{name}[{j}] is {float(a[j])!r}: expected a finite number{_in(unit)}")
    if min_value is not None:
        low = a <= min_value if strict else a < min_value
        if low.any():
            j = int(np.argmax(low))
            op = ">" if strict else ">="
            raise ParameterError(f"{name}[{j}] = {float(a[j])!r}: expected a value {op} "
                                 f"{min_value:g}{_in(unit)}")
    if nonzero and (a == 0.0).any():
        raise ParameterError(f"{name}[{int(np.argmax(a == 0.0))}] is 0: expected a nonzero value"
                             f"{_in(unit)}")
    a.flags.writeable = False
    return a


def whole_number(value: Any, name: str, minimum: int, what: str = "") -> int:
    """``value`` as an int >= ``minimum`` (bools and fractions refused), else ParameterError."""
    number = isinstance(value, (int, float, np.integer)) and not isinstance(value, bool)
    if not (number and np.isfinite(value) and int(value) == value and value >= minimum):
        of = f" of {what}" if what else ""
        raise ParameterError(f"{name} = {value!r}: expected a whole number{of} >= {minimum}")
    return int(value)


def set_frozen(obj: Any, **values: Any) -> None:
    """Store checked values on a frozen dataclass from its ``__post_init__`` (arrays are made
    read-only)."""
    for name, value in values.items():
        if isinstance(value, np.ndarray):
            value.flags.writeable = False
        object.__setattr__(obj, name, value)


def _in(unit: str) -> str:
    return f" (in {unit})" if unit else ""


__all__ = ["ParameterError", "joint_array", "set_frozen", "whole_number"]
