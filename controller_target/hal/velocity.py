"""Joint velocity estimate from encoder positions: backward difference, then a first-order
low-pass filter.

Law, per joint, at each tick k with period T:

    v_raw[k] = (q[k] - q[k-1]) / T
    v[k]     = v[k-1] + alpha (v_raw[k] - v[k-1]),      alpha = 1 - exp(-2 pi fc T)

``alpha`` is the exact discretisation (zero-order hold) of the continuous filter
``tau dv/dt = v_raw - v`` with ``tau = 1 / (2 pi fc)``; ``fc`` is the cutoff
(``controller.velocity.cutoff_hz``, 150 Hz by default) and must stay below the Nyquist
frequency 1 / (2 T) to mean anything.

Why filter: one encoder count in one period is a velocity step of ``resolution / T``
(PUMA560 joint 1, 250 lines, 1 kHz: 0.4 mrad / 1 ms = 0.4 rad/s), so the raw difference is
very noisy at low speed; the low-pass trades that noise for lag.

The lag it adds: for a constant acceleration a (a velocity ramp) the estimate settles to
``a (t - t_lag)`` with

    t_lag = T / 2 + T (1 - alpha) / alpha                                (:func:`lag_s`)

(T / 2 from the backward difference, which is the mean velocity over the last period;
T (1 - alpha) / alpha from the filter, close to ``tau - T / 2`` when fc << 1 / T). At the
defaults (T = 1 ms, fc = 150 Hz: alpha = 0.610) t_lag = 1.14 ms, a phase lag of
``2 pi f t_lag`` (4.1 degrees at 10 Hz). A constant velocity is estimated without error once
the filter has settled (about 5 tau).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hil_jit import jit

from controller_target.hal import ParameterError


@dataclass(frozen=True)
class VelocityParams:
    """cutoff_hz: low-pass cutoff fc [Hz], > 0."""

    cutoff_hz: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0.0):
            raise ParameterError(f"cutoff_hz = {self.cutoff_hz!r}: expected a finite frequency "
                                 "> 0 Hz")

    @classmethod
    def from_config(cls, velocity: Any) -> "VelocityParams":
        """From ``[controller.velocity]``."""
        return cls(cutoff_hz=float(velocity.cutoff_hz))

    def alpha(self, dt_s: float) -> float:
        """Filter coefficient ``1 - exp(-2 pi fc dt)`` for a period ``dt_s`` [s]."""
        return 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt_s)


def lag_s(params: VelocityParams, dt_s: float) -> float:
    """Steady lag of the estimate behind a velocity ramp, ``T/2 + T (1 - alpha)/alpha`` [s]."""
    a = params.alpha(dt_s)
    return dt_s / 2.0 + dt_s * (1.0 - a) / a


class VelocityState(NamedTuple):
    """q_prev_rad: the previous position (n,); v_rad_s: the current estimate (n,)."""

    q_prev_rad: np.ndarray
    v_rad_s: np.ndarray


@jit
def filtered_velocity(q: float, q_prev: float, v: float, alpha: float, dt_s: float) -> float:
    """One joint's estimate after a step: ``v + alpha ((q - q_prev) / dt - v)``."""
    v_raw = (q - q_prev) / dt_s
    return v + alpha * (v_raw - v)


@jit
def _velocity_into(q, q_prev, v, alpha: float, dt_s: float, out) -> None:
    for j in range(q.shape[0]):
        out[j] = filtered_velocity(q[j], q_prev[j], v[j], alpha, dt_s)


def velocity_init(q_rad: Any, v_rad_s: Any = 0.0) -> VelocityState:
    """State for a first position ``q_rad`` (n,), estimate ``v_rad_s`` (0 = at rest)."""
    q = np.array(q_rad, dtype=np.float64)
    return VelocityState(q, np.broadcast_to(np.asarray(v_rad_s, dtype=np.float64), q.shape).copy())


def velocity_step(state: VelocityState, q_rad: np.ndarray, params: VelocityParams,
                  dt_s: float) -> tuple[VelocityState, np.ndarray]:
    """One tick: ``(state, q (n,)) -> (state, qd estimate (n,) [rad/s])`` (law in the module)."""
    if not dt_s > 0.0:
        raise ParameterError(f"dt_s = {dt_s!r}: expected a period > 0 s")
    q = np.array(q_rad, dtype=np.float64)
    v = np.empty(q.shape)
    _velocity_into(q, np.asarray(state.q_prev_rad, dtype=np.float64),
                   np.asarray(state.v_rad_s, dtype=np.float64), params.alpha(dt_s), dt_s, v)
    return VelocityState(q, v), v


__all__ = ["VelocityParams", "VelocityState", "filtered_velocity", "lag_s", "velocity_init",
           "velocity_step"]
