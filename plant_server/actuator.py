"""Drive model: PWM duty -> amplifier current -> motor torque -> gear -> joint torque.

The amplifier is a current amplifier (as on the PUMA's servo drives): ``|duty| = 1`` asks for
the current that makes the joint's peak torque,

    I_peak = tau_peak / (|G| Km),   i_cmd = clip(duty * I_peak, -I_limit, I_limit),

the current follows with an optional first-order electrical lag ``tau_e``
(``di/dt = (i_cmd - i) / tau_e``, integrated exactly per substep), and the joint torque is
``tau = |G| Km i``. Positive duty gives positive joint torque (the wiring absorbs the sign of
G). The torque therefore saturates at ``tau_peak`` (or lower, at the current limit).
All arrays have shape ``(n,)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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
    """Stateful drive bank (the current is the state when there is an electrical lag)."""

    def __init__(self, params: ActuatorParams) -> None:
        self.p = params
        n = params.peak_torque_nm.shape[0]
        self.current_a = np.zeros(n)
        self._i_peak = params.peak_current_a
        self._i_lim = np.minimum(params.current_limit_a, self._i_peak)
        self._nm_per_a = params.nm_per_a
        self._i_cmd = np.zeros(n)

    def reset(self) -> None:
        self.current_a[:] = 0.0
        self._i_cmd[:] = 0.0

    def command(self, duty: np.ndarray, enabled: bool) -> None:
        """Latch a new duty (held until the next call). Disabled drives carry no current."""
        if enabled:
            np.clip(duty * self._i_peak, -self._i_lim, self._i_lim, out=self._i_cmd)
        else:
            self._i_cmd[:] = 0.0
            self.current_a[:] = 0.0

    def torque(self, dt_s: float) -> np.ndarray:
        """Advance the current by ``dt_s`` and return the joint torque over that substep."""
        lag = self.p.electrical_lag_s
        if lag > 0.0:
            decay = math.exp(-dt_s / lag)
            self.current_a = self._i_cmd + (self.current_a - self._i_cmd) * decay
        else:
            self.current_a[:] = self._i_cmd
        return self.current_a * self._nm_per_a
