"""PID with anti-windup, as in ros2_control's ``control_toolbox::Pid``.

Per joint, with e = q_ref - q, ed = qd_ref - qd, the integral term I [N m] as the state and a
feed-forward ``ff`` (gravity, friction, computed torque) inside the saturation:

    tau_unsat = Kp e + Kd ed + I + ff
    tau_sat   = clip(tau_unsat, -tau_limit, tau_limit)

then the integral is updated for the next tick, by the selected scheme:

* ``back_calculation``: ``I += dt (Ki e + (tau_sat - tau_unsat) / Tt)``. While saturated the
  second term pulls I back so that the command sits at the limit instead of winding up,
  with the tracking time constant Tt. Default Tt (control_toolbox's rule):
  ``Tt = sqrt(Kd / Ki)`` (= sqrt(Ti Td), Astrom & Hagglund, with Ti = Kp/Ki, Td = Kd/Kp) when
  Kd > 0, else ``Tt = Kp / Ki`` (= Ti). The discrete update uses ``min(dt / Tt, 1)`` as the
  tracking gain, so a Tt below one period is a one-tick (deadbeat) reset, never an
  overshooting one.
* ``conditional``: ``I += dt Ki e`` unless the output is saturated AND the error pushes it
  further into saturation, ``e (tau_unsat - tau_sat) > 0``; then I is frozen.
* ``none``: ``I += dt Ki e`` always (for comparison; not a config choice).

The integral is stored as a torque (Ki already applied), so changing Ki at run time does not
bump the output. ``Ki = 0`` keeps I at its value (0 from a reset).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from controller_target.hal import ParameterError, joint_array, set_frozen
from controller_target.control.saturation import saturate

ANTI_WINDUP = ("back_calculation", "conditional", "none")


@dataclass(frozen=True, eq=False)
class PidParams:
    """Gains (n,) and the anti-windup scheme.

    kp [N m/rad], ki [N m/(rad s)], kd [N m s/rad], all >= 0; anti_windup: one of
    ``ANTI_WINDUP``; tracking_time_s: Tt [s] (n,) for back-calculation, None = the default rule
    (module docstring); resolved on construction (inf where Ki = 0).
    """

    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    anti_windup: str = "back_calculation"
    tracking_time_s: Any = None

    def __post_init__(self) -> None:
        kp = joint_array(self.kp, None, "kp", "N m/rad", min_value=0.0)
        n = kp.shape[0]
        ki = joint_array(self.ki, n, "ki", "N m/(rad s)", min_value=0.0)
        kd = joint_array(self.kd, n, "kd", "N m s/rad", min_value=0.0)
        if self.anti_windup not in ANTI_WINDUP:
            raise ParameterError(f"anti_windup = {self.anti_windup!r}: expected one of "
                                 + ", ".join(repr(a) for a in ANTI_WINDUP))
        if self.tracking_time_s is None:
            tt = default_tracking_time_s(kp, ki, kd)
        else:
            tt = np.array(joint_array(self.tracking_time_s, n, "tracking_time_s", "s",
                                      min_value=0.0, strict=True))
        set_frozen(self, kp=kp, ki=ki, kd=kd, tracking_time_s=tt)

    @classmethod
    def from_config(cls, controller: Any, n: int, kp_default: Any = None,
                    kd_default: Any = None) -> "PidParams":
        """From ``[controller]`` (kp, ki, kd, anti_windup); None gains take the defaults."""
        from hil_config.schema import joint_vector

        return cls(kp=np.array(joint_vector(controller.kp, n, "controller.kp", kp_default)),
                   ki=np.array(joint_vector(controller.ki, n, "controller.ki", 0.0)),
                   kd=np.array(joint_vector(controller.kd, n, "controller.kd", kd_default)),
                   anti_windup=controller.anti_windup)

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.kp.shape[0])


def default_tracking_time_s(kp: np.ndarray, ki: np.ndarray, kd: np.ndarray) -> np.ndarray:
    """control_toolbox's Tt: sqrt(Kd/Ki) if Kd > 0, else Kp/Ki; inf where Ki = 0 [s], (n,)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = np.where(kd > 0.0, np.sqrt(kd / ki), kp / ki)
    return np.where((ki > 0.0) & (tt > 0.0), tt, np.inf)


def pid_init(n: int) -> np.ndarray:
    """The PID state: the integral term I = 0 [N m], shape (n,)."""
    return np.zeros(n)


def pid_step(state: np.ndarray, e_rad: np.ndarray, ed_rad_s: np.ndarray, params: PidParams,
             dt_s: float, tau_limit_nm: np.ndarray,
             ff_nm: Any = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One tick of the PID (law in the module docstring).

    state: the integral term I [N m] (n,); e_rad = q_ref - q (n,); ed_rad_s = qd_ref - qd (n,);
    dt_s: the period [s]; tau_limit_nm: saturation (n,) [N m], > 0; ff_nm: feed-forward inside
    the saturation (n,) or 0. Returns ``(new state, tau_unsat, tau_sat)``, torques in N m (n,).
    """
    if not dt_s > 0.0:
        raise ParameterError(f"dt_s = {dt_s!r}: expected a period > 0 s")
    p = params
    tau_unsat = p.kp * e_rad + p.kd * ed_rad_s + state + ff_nm
    tau_sat, saturated = saturate(tau_unsat, tau_limit_nm)
    if p.anti_windup == "back_calculation":
        gain = np.minimum(dt_s / p.tracking_time_s, 1.0)
        new = state + dt_s * p.ki * e_rad + gain * (tau_sat - tau_unsat)
    elif p.anti_windup == "conditional":
        frozen = saturated & (e_rad * (tau_unsat - tau_sat) > 0.0)
        new = np.where(frozen, state, state + dt_s * p.ki * e_rad)
    else:
        new = state + dt_s * p.ki * e_rad
    return new, tau_unsat, tau_sat


__all__ = ["ANTI_WINDUP", "PidParams", "default_tracking_time_s", "pid_init", "pid_step"]
