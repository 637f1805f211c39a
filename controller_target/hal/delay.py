"""Delay lines and the conversions of delays to ticks and plant substeps.

The firmware has three delays of its own (seed 002 section 6.2, ``[controller.delays]``):
sensor (encoder sampling to availability, about 5 us), compute (the control law, about 20 us)
and actuation (PWM update to torque, about 100 us); together 125 us, 12.5 % of a 1 ms period.
An extra transport delay (``link.delay_ms`` each way) is emulated by the driver
(``controller_target/driver.py``) with these lines: :class:`DelayLine` (whole ticks) and
:class:`FractionalDelayLine` (whole ticks plus a fraction, by linear interpolation of the
state frames; the fraction is kept on purpose, not rounded).

Rounding, everywhere here: a delay becomes the NEAREST whole number of ticks (or substeps),
halves rounding up (``hil_timing.ticks``, the one rule every conversion to ticks uses).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from hil_timing.ticks import to_ticks

from controller_target.hal import ParameterError, whole_number


class DelayLine:
    """A FIFO of ``ticks`` values: push one value per tick, get the one pushed ``ticks`` ago.

    ``push(x)`` returns the value pushed ``ticks`` calls earlier, or ``fill`` while fewer
    than ``ticks`` values have gone in. ``ticks = 0`` passes the value straight through.
    Values may be arrays (copied on the way in, so later changes to the caller's array do not
    leak into the line) or any other object (frames, ``None`` for "no frame").
    """

    def __init__(self, ticks: int, fill: Any = 0.0) -> None:
        self._ticks = whole_number(ticks, "ticks", 0, "ticks")
        self._fill = _copy(fill)
        self._buf: deque = deque((_copy(fill) for _ in range(self._ticks)), maxlen=self._ticks)

    @property
    def ticks(self) -> int:
        """The delay in ticks."""
        return self._ticks

    def push(self, value: Any) -> Any:
        """Put this tick's value in and take out the one from ``ticks`` ticks ago."""
        if self._ticks == 0:
            return value          # passes through: nothing is held, nothing to copy
        value = _copy(value)
        out = self._buf[0]
        self._buf.append(value)  # maxlen drops the oldest, which is ``out``
        return out

    def reset(self, fill: Any = None) -> None:
        """Empty the line: it holds ``fill`` (default: the constructor's) ``ticks`` times."""
        if fill is not None:
            self._fill = _copy(fill)
        self._buf = deque((_copy(self._fill) for _ in range(self._ticks)), maxlen=self._ticks)

    def __len__(self) -> int:
        return self._ticks

    def clear(self) -> None:
        """Empty the line (a new connection: what was in flight is gone)."""
        self.reset()


class FractionalDelayLine:
    """Delay line of ``ticks`` = w + f state frames (f in [0, 1)), one frame (or None) per
    tick: the frame of tick k - w, or with f > 0 the interpolation (1 - f) frame[k - w] +
    f frame[k - w - 1] of q and tau (header fields from the newer one); None while filling.
    Linear interpolation is a first-order fractional delay, exact for signals linear over
    one tick; a whole number of ticks passes the frames unchanged, bit for bit."""

    def __init__(self, ticks: float) -> None:
        self.whole = int(math.floor(ticks + 1e-9))
        self.frac = max(0.0, ticks - self.whole) if ticks - self.whole > 1e-9 else 0.0
        self.line = DelayLine(self.whole, fill=None)
        self.older = None

    def push(self, frame):
        newer = self.line.push(frame)
        if self.frac == 0.0:
            return newer
        older, self.older = self.older, newer
        if newer is None or older is None:
            return None
        f = self.frac
        return newer.__class__._trusted((1.0 - f) * newer.q_rad + f * older.q_rad,
                                        (1.0 - f) * newer.tau_nm + f * older.tau_nm,
                                        newer.seq, newer.ack, newer.sim_time_s, newer.flags)

    def clear(self) -> None:
        self.line.clear()
        self.older = None


def _copy(v: Any) -> Any:
    return v.copy() if isinstance(v, np.ndarray) else v


def delay_ticks(delay_s: float, period_s: float) -> int:
    """``delay_s`` as the nearest whole number of periods ``period_s`` (halves round up)."""
    if not (math.isfinite(delay_s) and delay_s >= 0.0):
        raise ParameterError(f"delay_s = {delay_s!r}: expected a finite delay >= 0 s")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ParameterError(f"period_s = {period_s!r}: expected a finite period > 0 s")
    return to_ticks(delay_s, period_s)


def us_to_ticks(delay_us: float, period_s: float) -> int:
    """A delay in microseconds as whole ticks of ``period_s`` (nearest, halves up)."""
    return delay_ticks(delay_us * 1e-6, period_s)


def ms_to_ticks(delay_ms: float, period_s: float) -> int:
    """A delay in milliseconds as whole ticks of ``period_s`` (nearest, halves up)."""
    return delay_ticks(delay_ms * 1e-3, period_s)


def firmware_delay_us(delays: Any) -> float:
    """Sensor + compute + actuation delay of ``[controller.delays]`` [us] (default 125)."""
    return float(delays.sensor_us) + float(delays.compute_us) + float(delays.actuation_us)


def substep_offset(delay_us: float, substep_s: float) -> int:
    """Plant substeps after the sample instant at which a command takes effect.

    A command computed from the state sampled at t_k reaches the motor ``delay_us`` later
    (sensor + compute + actuation, :func:`firmware_delay_us`); in lockstep the plant
    integrates in substeps of ``substep_s`` and switches to the new command after this many
    of them. Nearest whole substep, halves up: the default 125 us at 5 kHz physics
    (200 us substeps) is round(0.625) = 1 substep, i.e. an emulated 200 us.
    """
    return delay_ticks(delay_us * 1e-6, substep_s)


__all__ = ["DelayLine", "FractionalDelayLine", "delay_ticks", "firmware_delay_us", "ms_to_ticks", "substep_offset",
           "us_to_ticks"]
