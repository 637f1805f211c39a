"""Motor winding temperature estimate (I^2 t) and torque derating (seed 002 section 6.3).

First-order thermal model per motor, winding resistance R [ohm], winding-to-ambient thermal
resistance R_th [K/W], thermal time constant tau_th [s], ambient T_amb [degC]:

    dT/dt = (i^2 R R_th - (T - T_amb)) / tau_th

For a current held constant over a tick of length dt the update is exact:

    T_ss = T_amb + i^2 R R_th
    T   <- T_ss + (T - T_ss) exp(-dt / tau_th)

so the estimate is stable and exact for any period. ``i`` is the motor current, the
amplifier current commanded by the PWM stage (``PwmOutput.current_a``).

Derating of the torque limit, per joint, between ``temp_warn_c`` (seed: 80 degC) and
``temp_limit_c``:

    k(T) = 1                                        T <= T_warn
         = (T_limit - T) / (T_limit - T_warn)       T_warn < T < T_limit
         = 0                                        T >= T_limit   (and ESTOP: over_temperature)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_jit import jit

from controller_target.hal import ParameterError, joint_array, set_frozen


@dataclass(frozen=True, eq=False)
class ThermalEstimateParams:
    """Per-motor thermal parameters (n,) and the shared temperatures [degC].

    resistance_ohm: R (> 0); thermal_resistance_k_w: R_th (> 0); time_constant_s: tau_th
    (> 0); ambient_c: T_amb; temp_warn_c: derating starts; temp_limit_c: zero torque and
    ESTOP (must be above temp_warn_c).
    """

    resistance_ohm: np.ndarray
    thermal_resistance_k_w: np.ndarray
    time_constant_s: np.ndarray
    ambient_c: float = 25.0
    temp_warn_c: float = 80.0
    temp_limit_c: float = 110.0

    def __post_init__(self) -> None:
        r = joint_array(self.resistance_ohm, None, "resistance_ohm", "ohm", min_value=0.0,
                        strict=True)
        n = r.shape[0]
        rth = joint_array(self.thermal_resistance_k_w, n, "thermal_resistance_k_w", "K/W",
                          min_value=0.0, strict=True)
        tau = joint_array(self.time_constant_s, n, "time_constant_s", "s", min_value=0.0,
                          strict=True)
        temps = [float(self.ambient_c), float(self.temp_warn_c), float(self.temp_limit_c)]
        if not np.isfinite(temps).all() or not temps[1] < temps[2]:
            raise ParameterError(f"temp_warn_c = {self.temp_warn_c!r}, temp_limit_c = "
                                 f"{self.temp_limit_c!r}: expected finite temperatures with "
                                 "temp_warn_c < temp_limit_c (degC)")
        set_frozen(self, resistance_ohm=r, thermal_resistance_k_w=rth, time_constant_s=tau,
                   ambient_c=temps[0], temp_warn_c=temps[1], temp_limit_c=temps[2],
                   _heat=r * rth, _decay={})

    @classmethod
    def from_config(cls, thermal: Any, safety: Any, drive: Any) -> "ThermalEstimateParams":
        """From ``[plant.thermal]`` (the motors' data, shared with the plant),
        ``[controller.safety]`` (temp_warn_c, temp_limit_c) and the robot's drive defaults."""
        from hil_config.schema import joint_vector

        n = np.asarray(drive.gear_ratio).shape[0]
        return cls(
            resistance_ohm=np.array(joint_vector(thermal.resistance_ohm, n,
                                                 "plant.thermal.resistance_ohm",
                                                 drive.winding_resistance_ohm)),
            thermal_resistance_k_w=np.array(joint_vector(thermal.thermal_resistance_k_w, n,
                                                         "plant.thermal.thermal_resistance_k_w",
                                                         drive.thermal_resistance_k_w)),
            time_constant_s=np.array(joint_vector(thermal.time_constant_s, n,
                                                  "plant.thermal.time_constant_s",
                                                  drive.thermal_time_constant_s)),
            ambient_c=thermal.ambient_c, temp_warn_c=safety.temp_warn_c,
            temp_limit_c=safety.temp_limit_c)

    @property
    def n(self) -> int:
        """Number of motors."""
        return int(self.resistance_ohm.shape[0])


def thermal_init(params: ThermalEstimateParams) -> np.ndarray:
    """Initial estimate: every winding at ambient [degC], shape (n,)."""
    return np.full(params.n, params.ambient_c)


def steady_temperature_c(current_a: Any, params: ThermalEstimateParams) -> np.ndarray:
    """``T_amb + i^2 R R_th`` [degC] (n,) for a constant current ``current_a`` (n,)."""
    i = np.asarray(current_a, dtype=np.float64)
    return params.ambient_c + i * i * params.resistance_ohm * params.thermal_resistance_k_w


def decay_factor(params: ThermalEstimateParams, dt_s: float) -> np.ndarray:
    """``exp(-dt / tau_th)`` (n,) for a step of ``dt_s`` > 0: numpy's exp, one per distinct
    step length, cached (the firmware uses one)."""
    if not dt_s > 0.0:
        raise ParameterError(f"dt_s = {dt_s!r}: expected a period > 0 s")
    decay = params._decay.get(dt_s)  # type: ignore[attr-defined]
    if decay is None:
        decay = params._decay.setdefault(dt_s, np.exp(-dt_s / params.time_constant_s))  # type: ignore[attr-defined]
    return decay


@jit
def winding_estimate_c(temp: float, current: float, ambient: float, heat: float,
                       decay: float) -> float:
    """One winding after a step at ``current``: ``T_ss + (T - T_ss) decay``, ``T_ss = T_amb
    + i^2 R R_th`` (``heat`` = R R_th, ``decay`` = exp(-dt / tau_th))."""
    t_ss = ambient + current * current * heat
    return t_ss + (temp - t_ss) * decay


@jit
def derating(temp: float, warn: float, limit: float) -> float:
    """One joint's k(T): 1 up to ``warn``, linear to 0 at ``limit`` (NaN stays NaN)."""
    if temp <= warn:
        return 1.0
    k = (limit - temp) / (limit - warn)
    k = k if (k >= 0.0 or k != k) else 0.0      # np.clip(k, 0, 1)
    return k if (k <= 1.0 or k != k) else 1.0


@jit
def _thermal_into(temp, current, ambient: float, heat, decay, out) -> None:
    for j in range(temp.shape[0]):
        out[j] = winding_estimate_c(temp[j], current[j], ambient, heat[j], decay[j])


@jit
def _derating_into(temp, warn: float, limit: float, out) -> None:
    for j in range(temp.shape[0]):
        out[j] = derating(temp[j], warn, limit)


def thermal_step(temp_c: np.ndarray, current_a: Any, params: ThermalEstimateParams,
                 dt_s: float) -> np.ndarray:
    """Advance the winding temperatures (n,) [degC] by ``dt_s`` at ``current_a`` (n,) [A]."""
    decay = decay_factor(params, dt_s)
    out = np.empty(params.n)
    f64, shape = np.float64, (params.n,)
    _thermal_into(np.broadcast_to(np.asarray(temp_c, dtype=f64), shape),
                  np.broadcast_to(np.asarray(current_a, dtype=f64), shape),
                  params.ambient_c, params._heat, decay, out)  # type: ignore[attr-defined]
    return out


def derating_factor(temp_c: Any, params: ThermalEstimateParams) -> np.ndarray:
    """Torque-limit factor k(T) in [0, 1] (n,), linear from temp_warn_c to temp_limit_c."""
    t = np.asarray(temp_c, dtype=np.float64)
    out = np.empty(t.shape)
    _derating_into(t.reshape(-1), params.temp_warn_c, params.temp_limit_c, out.reshape(-1))
    return out


__all__ = ["ThermalEstimateParams", "decay_factor", "derating", "derating_factor",
           "steady_temperature_c", "thermal_init", "thermal_step", "winding_estimate_c"]
