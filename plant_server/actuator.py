"""Drive model: PWM duty -> amplifier current -> motor torque -> gear -> joint torque.

The amplifier is a current amplifier (as on the PUMA's servo drives): ``|duty| = 1`` asks for
the current that makes the joint's peak torque,

    I_peak = tau_peak / (|G| Km),   i_cmd = clip(duty * I_peak, -I_limit, I_limit),

the current follows with an optional first-order electrical lag ``tau_e``
(``di/dt = (i_cmd - i) / tau_e``, integrated exactly per substep), and the joint torque is
``tau = |G| Km i``. Positive duty gives positive joint torque (the wiring absorbs the sign of
G). The torque therefore saturates at ``tau_peak`` (or lower, at the current limit).
All arrays have shape ``(n,)``.

The per-joint formulas are the numba functions below (``current_command``, ``lag_step``); the
plant's compiled substep (plant_server.kernels) and the :class:`Actuator` methods both call
them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil_jit import jit


@jit
def current_command(duty: float, i_peak: float, i_lim: float) -> float:
    """``clip(duty * I_peak, -I_limit, I_limit)`` for one joint, with ``np.clip``'s rules
    (a NaN passes through; ``max`` then ``min``, each keeping its first operand unless the
    second is strictly beyond it)."""
    x = duty * i_peak
    lo = -i_lim
    if not (x != x) and not (x > lo):
        x = lo
    if not (x != x) and not (x < i_lim):
        x = i_lim
    return x


@jit
def lag_step(i_cmd: float, current: float, decay: float) -> float:
    """The current after a substep of the first-order lag, ``decay = exp(-dt / tau_e)``."""
    return i_cmd + (current - i_cmd) * decay


@jit
def _command_into(duty, i_peak, i_lim, i_cmd) -> None:
    for j in range(i_cmd.shape[0]):
        i_cmd[j] = current_command(duty[j], i_peak[j], i_lim[j])


@jit
def _lag_into(i_cmd, current, decay) -> None:
    for j in range(current.shape[0]):
        current[j] = lag_step(i_cmd[j], current[j], decay)


@dataclass(frozen=True)
class ActuatorParams:
    peak_torque_nm: np.ndarray
    torque_constant_nm_a: np.ndarray
    gear_ratio_abs: np.ndarray
    current_limit_a: np.ndarray
    electrical_lag_s: float = 0.0

    @property
    def peak_current_a(self) -> np.ndarray:
        return self.peak_torque_nm / (self.gear_ratio_abs * self.torque_constant_nm_a)

    @property
    def nm_per_a(self) -> np.ndarray:
        """Joint torque per amplifier ampere, |G| Km."""
        return self.gear_ratio_abs * self.torque_constant_nm_a


class Actuator:
    """Stateful drive bank (the current is the state when there is an electrical lag).

    ``current_a`` and ``i_cmd`` (n,) are the arrays to keep the state in (the plant passes
    rows of its work array); both are updated in place, never rebound."""

    def __init__(self, params: ActuatorParams, current_a: np.ndarray | None = None,
                 i_cmd: np.ndarray | None = None) -> None:
        self.p = params
        n = params.peak_torque_nm.shape[0]
        self.current_a = np.zeros(n) if current_a is None else current_a
        self._i_peak = np.ascontiguousarray(params.peak_current_a, dtype=np.float64)
        self._i_lim = np.minimum(params.current_limit_a, self._i_peak).astype(np.float64)
        self._nm_per_a = params.nm_per_a
        self._i_cmd = np.zeros(n) if i_cmd is None else i_cmd
        self.reset()

    def reset(self) -> None:
        self.current_a[:] = 0.0
        self._i_cmd[:] = 0.0

    def command(self, duty: np.ndarray, enabled: bool) -> None:
        """Latch a new duty (held until the next call). Disabled drives carry no current."""
        if enabled:
            _command_into(np.asarray(duty, dtype=np.float64), self._i_peak, self._i_lim,
                          self._i_cmd)
        else:
            self._i_cmd[:] = 0.0
            self.current_a[:] = 0.0

    def torque(self, dt_s: float) -> np.ndarray:
        """Advance the current by ``dt_s`` and return the joint torque over that substep."""
        lag = self.p.electrical_lag_s
        if lag > 0.0:
            decay = math.exp(-dt_s / lag)
            _lag_into(self._i_cmd, self.current_a, decay)
        else:
            self.current_a[:] = self._i_cmd
        return self.current_a * self._nm_per_a
