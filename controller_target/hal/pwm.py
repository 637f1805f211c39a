"""Joint torque command -> amplifier current -> PWM duty, quantised to the timer resolution.

The drive is a current amplifier: the PWM duty d in [-1, 1] commands the motor current
``i = d I_peak``, and the motor gives the joint ``tau = Km |G| i`` through the gearbox, so
full duty is the drive's peak joint torque (seed 002 section 6.1, "torque mapping"):

    I_peak = peak_torque / (|G| Km)                  [A]
    tau    = d peak_torque                           [N m]  (positive duty = positive torque)

The firmware inverts that, per joint, in this order:

    d_raw  = tau_cmd / peak_torque
    d      = 0                      if |d_raw| < deadband        (deadband, optional)
    d      = clip(d, -1, 1)                                       (saturation)
    counts = round(d N),  d = counts / N                          (timer compare register)

with N = ``counts_per_period`` (``controller.pwm.counts_per_period``, 4000 by default: a duty
step of 1/N = 0.025 %, i.e. ``peak_torque / N`` N m). ``round`` is half away from zero, so the
mapping is odd: ``duty(-tau) = -duty(tau)``. The duty is what goes on the wire; the plant
applies ``tau = d peak_torque``, which :func:`duty_to_torque` reproduces for the Smith
predictor and the thermal estimate.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hil_jit import jit

from controller_target.hal import ParameterError, joint_array, set_frozen, whole_number


@dataclass(frozen=True, eq=False)
class PwmParams:
    """Per-joint drive parameters, arrays of shape (n,), and the timer resolution.

    peak_torque_nm: joint torque at |duty| = 1 [N m] (> 0);
    gear_ratio: motor/joint ratio G (signed; only |G| matters here);
    torque_constant_nm_a: motor torque constant Km [N m/A] (> 0);
    counts_per_period: timer counts per PWM period N (int >= 2);
    deadband: duty magnitude below which the output is 0, in [0, 1).
    """

    peak_torque_nm: np.ndarray
    gear_ratio: np.ndarray
    torque_constant_nm_a: np.ndarray
    counts_per_period: int = 4000
    deadband: float = 0.0

    def __post_init__(self) -> None:
        peak = joint_array(self.peak_torque_nm, None, "peak_torque_nm", "N m", min_value=0.0,
                           strict=True)
        n = peak.shape[0]
        g = joint_array(self.gear_ratio, n, "gear_ratio", "motor rad per joint rad",
                        nonzero=True)
        km = joint_array(self.torque_constant_nm_a, n, "torque_constant_nm_a", "N m/A",
                         min_value=0.0, strict=True)
        counts = whole_number(self.counts_per_period, "counts_per_period", 2,
                              "timer counts per PWM period")
        if not 0.0 <= float(self.deadband) < 1.0:
            raise ParameterError(f"deadband = {self.deadband!r}: expected a duty magnitude in "
                                 "[0, 1)")
        set_frozen(self, peak_torque_nm=peak, gear_ratio=g, torque_constant_nm_a=km,
                   counts_per_period=counts, deadband=float(self.deadband),
                   _i_peak=peak / (np.abs(g) * km), _inv_peak=1.0 / peak)

    @classmethod
    def from_config(cls, pwm: Any, actuator: Any, drive: Any) -> "PwmParams":
        """From ``[controller.pwm]``, ``[plant.actuator]`` and the robot's drive parameters.

        The firmware's drive datasheet is the same as the plant's: ``actuator.peak_torque_nm``
        and ``actuator.torque_constant_nm_a`` (None = the robot's ``drive`` values), so that
        duty 1 means the same torque on both sides of the wire.
        """
        from hil_config.schema import joint_vector

        g = np.asarray(drive.gear_ratio, dtype=np.float64)
        n = g.shape[0]
        peak = joint_vector(actuator.peak_torque_nm, n, "plant.actuator.peak_torque_nm",
                            drive.peak_torque_nm)
        km = joint_vector(actuator.torque_constant_nm_a, n, "plant.actuator.torque_constant_nm_a",
                          drive.torque_constant_nm_a)
        return cls(peak_torque_nm=np.array(peak), gear_ratio=g, torque_constant_nm_a=np.array(km),
                   counts_per_period=pwm.counts_per_period, deadband=pwm.deadband)

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.peak_torque_nm.shape[0])

    @property
    def peak_current_a(self) -> np.ndarray:
        """Amplifier current at |duty| = 1, ``peak_torque / (|G| Km)`` [A], shape (n,)."""
        return self._i_peak  # type: ignore[attr-defined]

    @property
    def torque_resolution_nm(self) -> np.ndarray:
        """Joint torque of one timer count, ``peak_torque / N`` [N m], shape (n,)."""
        return self.peak_torque_nm / self.counts_per_period


class PwmOutput(NamedTuple):
    """duty in [-1, 1] (n,); counts: timer compare values, int64 (n,), |counts| <= N;
    current_a: commanded amplifier current d I_peak [A] (n,); saturated: |tau_cmd| above
    the peak torque, bool (n,)."""

    duty: np.ndarray
    counts: np.ndarray
    current_a: np.ndarray
    saturated: np.ndarray


@jit
def timer_count(tau: float, inv_peak: float, n_counts: int, deadband: float) -> float:
    """One joint's compare value (a whole number as a float, ``|c| <= N``) for the torque
    ``tau`` (law in the module docstring; the duty is ``c / N``): clip, deadband, round half
    away from zero."""
    d_raw = tau * inv_peak
    # np.minimum(np.maximum(d_raw, -1), 1) (NaN kept)
    d = d_raw if (d_raw >= -1.0 or d_raw != d_raw) else -1.0
    d = d if (d <= 1.0 or d != d) else 1.0
    if deadband > 0.0 and abs(d_raw) < deadband:
        d = 0.0
    scaled = d * n_counts
    return np.trunc(scaled + np.copysign(0.5, scaled))


@jit
def _counts_into(tau, inv_peak, n_counts: int, deadband: float, out) -> None:
    for j in range(tau.shape[0]):
        out[j] = timer_count(tau[j], inv_peak[j], n_counts, deadband)


def torque_to_duty(tau_nm: Any, params: PwmParams) -> PwmOutput:
    """Map a joint torque command (n,) [N m] to the PWM output (law in the module docstring).

    Raises :class:`ParameterError` for a non-finite torque: the safety checks must catch a
    NaN before it reaches the timer.
    """
    tau = np.asarray(tau_nm, dtype=np.float64)
    if tau.shape != (params.n,):
        raise ParameterError(f"tau_nm must have shape ({params.n},), got {tau.shape}")
    d_raw = tau * params._inv_peak  # type: ignore[attr-defined]
    mag = np.abs(d_raw)
    if not mag.max() < math.inf:  # NaN or inf anywhere (NaN fails every comparison)
        j = int(np.argmax(~np.isfinite(tau)))
        raise ParameterError(f"tau_nm[{j}] is {float(tau[j])!r}: expected a finite torque command; "
                             "the non_finite safety check should have stopped it")
    saturated = mag > 1.0
    n_counts = params.counts_per_period
    # round half away from zero (an odd mapping): trunc(x + copysign(0.5, x))
    c = np.empty(params.n)
    _counts_into(tau, params._inv_peak, n_counts, params.deadband, c)  # type: ignore[attr-defined]
    duty = c / n_counts
    return PwmOutput(duty, c.astype(np.int64), duty * params._i_peak, saturated)  # type: ignore[attr-defined]


def duty_to_torque(duty: Any, params: PwmParams) -> np.ndarray:
    """Joint torque the drive applies for ``duty`` (n,): ``duty peak_torque`` [N m]."""
    return np.asarray(duty, dtype=np.float64) * params.peak_torque_nm


def duty_to_current(duty: Any, params: PwmParams) -> np.ndarray:
    """Amplifier (motor) current for ``duty`` (n,): ``duty I_peak`` [A]."""
    return np.asarray(duty, dtype=np.float64) * params.peak_current_a


__all__ = ["PwmOutput", "PwmParams", "duty_to_current", "duty_to_torque", "timer_count",
           "torque_to_duty"]
