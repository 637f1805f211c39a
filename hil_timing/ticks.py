"""The one seconds-to-ticks rounding rule, used by every conversion to whole ticks.

A duration becomes the NEAREST whole number of periods, halves rounding UP, after a
relative tolerance of 1e-9 so that a ratio computed in floating point lands where it is
meant to (10 ms / 1 ms is 10, not 9.999999999 -> 9; 2.5 ms / 1 ms is 3, not 2)::

    ticks(x, T) = floor(x / T * (1 + 1e-9) + 1/2)

The emulated delay is then within half a period of the requested one: rounding down
(floor) would hide every delay shorter than a tick, rounding up (ceil) would double a
0.51-tick one. Python's ``round`` is NOT this rule: it rounds halves to even, so
``round(2.5)`` is 2 and ``round(3.5)`` is 4, which made the same 2.5 ms two ticks on one
path and three on another.

Users: the firmware's delay conversions (``controller_target.hal.delay.delay_ticks``), the
transport delay's whole ticks (``controller_target.driver.transport_ticks``), the Smith
predictor's lag for the tracking metrics (TOML and admin alike), the trace's decimation,
the plant's lockstep command switch (``plant_server.endpoint.switch_substeps``) and the
in-process runners' substep counts. Where a FRACTION of a tick is kept on purpose (the
Smith predictor's modelled delay, ``controller_target.control.smith.fractional_ticks``; the
lockstep link delay's fractional state-frame interpolation, ``controller_target.driver``;
the realtime transport delay, exact on the wall clock) this rule does not apply.
"""

from __future__ import annotations

import math

TOLERANCE = 1e-9   # relative: a ratio this close below a half (or a whole) counts as it


def nearest_ticks(ratio: float) -> int:
    """A real number of ticks (``ratio`` >= 0) as the nearest whole one, halves up."""
    return int(math.floor(ratio * (1.0 + TOLERANCE) + 0.5))


def to_ticks(duration_s: float, period_s: float) -> int:
    """``duration_s`` as the nearest whole number of periods ``period_s`` (halves up).

    ``duration_s`` >= 0 and ``period_s`` > 0, both finite (ValueError otherwise)."""
    if not (math.isfinite(duration_s) and duration_s >= 0.0):
        raise ValueError(f"duration = {duration_s!r} s: expected a finite duration >= 0 s")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"period = {period_s!r} s: expected a finite period > 0 s")
    return nearest_ticks(duration_s / period_s)


__all__ = ["TOLERANCE", "nearest_ticks", "to_ticks"]
