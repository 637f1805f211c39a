"""Joint velocity observers on the nominal model (seed 002 section 3.3), per joint, per tick.

The encoder gives q quantised to one count (PUMA560 joint 1: 0.1 mrad); its difference is a
velocity quantised to ``resolution / T`` (0.1 rad/s at 1 kHz). Seed 002 answers with an EKF
at low speed and a sliding-mode observer (SMO) with a boundary layer at high speed,
switched by speed. All three work on the state x = (q, qd) of each joint and share one
prediction, the nominal arm driven by the torque sent last tick (``NominalDynamics``: rigid
body + armature + nominal viscous/Coulomb friction, one semi-implicit Euler step of T):

    x^-[k] = f(x[k-1], tau_sent[k-1])

* ``ekf``: the Kalman update of that prediction with the measurement q[k], per joint, with
  the Jacobian of f linearised per joint on the diagonal of the mass matrix,

      F = [[1, T], [0, 1 - T d]],   d = (B + Tc / v_eps sech^2(qd / v_eps)) / M_jj(q)

  (the friction's slope is the only velocity dependence of the decoupled acceleration),
  process noise on the acceleration ``Q = sigma_a^2 [[T^4/4, T^3/2], [T^3/2, T^2]]``,
  measurement noise of the quantiser ``R = resolution^2 / 12``, ``H = [1, 0]``.
* ``smo``: the prediction corrected by a saturated output injection (boundary layer
  ``sat(s / phi)`` instead of ``sign(s)``, seed: phi = 0.01-0.05 rad/s), s = w (q - q^-):

      z   = sat(w (q - q^-) / phi)
      q^  = q^- + T 2 phi z,     qd^ = qd^- + T w phi z

  Inside the layer (|s| < phi) this is a linear observer with both poles at -w (the
  bandwidth ``smo_bandwidth_hz``); outside it the corrections are bounded (2 phi, w phi),
  the sliding-mode gains, which must dominate the model's acceleration error. The layer is
  what keeps quantisation from chattering the estimate at +-w phi T per tick.
* ``switched``: both run every tick (bumpless); each joint outputs the EKF below
  ``switch_speed_rad_s - hysteresis`` and the SMO above ``switch_speed + hysteresis``
  (seed: 0.5 rad/s), keeping its current choice in between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller_target.hal import ParameterError

OBSERVERS = ("difference", "ekf", "smo", "switched")


@dataclass(frozen=True)
class ObserverParams:
    """kind: one of OBSERVERS; accel_noise_rad_s2: EKF sigma_a [rad/s^2]; smo_bandwidth_hz:
    w / 2 pi [Hz]; smo_boundary_rad_s: phi [rad/s]; switch_speed_rad_s and
    switch_hysteresis_rad_s [rad/s]; all > 0 (hysteresis >= 0, below the switch speed)."""

    kind: str = "difference"
    accel_noise_rad_s2: float = 1.0
    smo_bandwidth_hz: float = 40.0
    smo_boundary_rad_s: float = 0.02
    switch_speed_rad_s: float = 0.5
    switch_hysteresis_rad_s: float = 0.1

    def __post_init__(self) -> None:
        if self.kind not in OBSERVERS:
            raise ParameterError(f"observer = {self.kind!r}: expected one of "
                                 + ", ".join(map(repr, OBSERVERS)))
        for name in ("accel_noise_rad_s2", "smo_bandwidth_hz", "smo_boundary_rad_s",
                     "switch_speed_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} = {v!r}: expected a finite value > 0")
        h = self.switch_hysteresis_rad_s
        if not (math.isfinite(h) and 0 <= h < self.switch_speed_rad_s):
            raise ParameterError(f"switch_hysteresis_rad_s = {h!r}: expected 0 <= it < "
                                 f"switch_speed_rad_s ({self.switch_speed_rad_s})")

    @classmethod
    def from_config(cls, velocity: Any) -> "ObserverParams":
        """From ``[controller.velocity]``."""
        return cls(velocity.observer, velocity.ekf_accel_noise_rad_s2, velocity.smo_bandwidth_hz,
                   velocity.smo_boundary_rad_s, velocity.switch_speed_rad_s,
                   velocity.switch_hysteresis_rad_s)


class VelocityObserver:
    """The observer of ``params.kind`` (not 'difference') over a ``NominalDynamics`` model.

    ``step(q_meas, tau_sent, dt) -> qd estimate`` (n,) once per sample; resolution_rad (n,)
    is the encoder's (for R). ``reset(q)`` starts at q, at rest. ``step(..., measure=False)``
    predicts only: the model advances ``dt`` with the torque sent and the measurement is not
    used (the firmware's hold after a late release, when the sample's age is unknown).
    """

    def __init__(self, dynamics: Any, params: ObserverParams, resolution_rad: Any) -> None:
        if params.kind == "difference":
            raise ParameterError("the 'difference' estimate is hal/velocity.py's; it needs no observer")
        self.dyn = dynamics
        self.p = params
        n = dynamics.n
        self.n = n
        self.r = np.asarray(resolution_rad, dtype=np.float64) ** 2 / 12.0
        self.reset(np.zeros(n))

    def reset(self, q_rad: Any) -> None:
        n = self.n
        self.q_ekf = np.array(q_rad, dtype=np.float64)
        self.v_ekf = np.zeros(n)
        self.P = np.zeros((n, 2, 2))
        self.P[:, 0, 0] = self.r
        self.P[:, 1, 1] = 1.0
        self.q_smo = self.q_ekf.copy()
        self.v_smo = np.zeros(n)
        self.use_smo = np.zeros(n, dtype=bool)

    def _accel_slope(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """d (per joint): the friction's slope over the diagonal of M(q) [1/s]."""
        d = self.dyn
        level = np.where(v >= 0.0, d.coulomb_pos_nm, d.coulomb_neg_nm)
        inv_eps = 1.0 / d.smoothing_rad_s
        slope = d.viscous_nms_rad + level * inv_eps / np.cosh(np.clip(v * inv_eps, -300, 300)) ** 2
        return slope / self._m_diag(q)

    def _m_diag(self, q: np.ndarray) -> np.ndarray:
        inertia = getattr(self.dyn.model, "inertia", None)
        return np.diag(inertia(q)) if inertia is not None else np.ones(self.n)

    def _ekf(self, q_meas: np.ndarray, tau: np.ndarray, dt: float, measure: bool = True
             ) -> np.ndarray:
        q, v = self.dyn.advance(self.q_ekf, self.v_ekf, tau, dt, 1)
        d = self._accel_slope(q, v)
        f11 = 1.0 - dt * d
        P = self.P
        p00, p01, p11 = P[:, 0, 0], P[:, 0, 1], P[:, 1, 1]
        s2 = self.p.accel_noise_rad_s2 ** 2
        # P^- = F P F^T + Q,  F = [[1, dt], [0, f11]]
        n00 = p00 + 2 * dt * p01 + dt * dt * p11 + s2 * dt ** 4 / 4
        n01 = f11 * (p01 + dt * p11) + s2 * dt ** 3 / 2
        n11 = f11 * f11 * p11 + s2 * dt * dt
        if not measure:   # the prediction, its covariance P^-
            self.q_ekf, self.v_ekf = q, v
            P[:, 0, 0], P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] = n00, n01, n01, n11
            return self.v_ekf
        k0 = n00 / (n00 + self.r)
        k1 = n01 / (n00 + self.r)
        innov = q_meas - q
        self.q_ekf = q + k0 * innov
        self.v_ekf = v + k1 * innov
        P[:, 0, 0] = (1 - k0) * n00
        P[:, 0, 1] = P[:, 1, 0] = (1 - k0) * n01
        P[:, 1, 1] = n11 - k1 * n01
        return self.v_ekf

    def _smo(self, q_meas: np.ndarray, tau: np.ndarray, dt: float, measure: bool = True
             ) -> np.ndarray:
        q, v = self.dyn.advance(self.q_smo, self.v_smo, tau, dt, 1)
        if not measure:   # the prediction alone
            self.q_smo, self.v_smo = q, v
            return self.v_smo
        w = 2 * math.pi * self.p.smo_bandwidth_hz
        phi = self.p.smo_boundary_rad_s
        z = np.clip(w * (q_meas - q) / phi, -1.0, 1.0)
        self.q_smo = q + dt * 2.0 * phi * z
        self.v_smo = v + dt * w * phi * z
        return self.v_smo

    def step(self, q_meas_rad: Any, tau_sent_nm: Any, dt_s: float, measure: bool = True
             ) -> np.ndarray:
        """One sample: q (n,) [rad], the torque sent last tick (n,) [N m]; returns qd (n,).
        ``measure=False``: the prediction alone (``q_meas_rad`` is not used)."""
        if not dt_s > 0.0:
            raise ParameterError(f"dt_s = {dt_s!r}: expected a period > 0 s")
        q = np.asarray(q_meas_rad, dtype=np.float64)
        tau = np.asarray(tau_sent_nm, dtype=np.float64)
        kind = self.p.kind
        if kind == "ekf":
            return self._ekf(q, tau, dt_s, measure).copy()
        if kind == "smo":
            return self._smo(q, tau, dt_s, measure).copy()
        v_e = self._ekf(q, tau, dt_s, measure)
        v_s = self._smo(q, tau, dt_s, measure)
        speed = np.abs(np.where(self.use_smo, v_s, v_e))
        p = self.p
        self.use_smo = np.where(speed > p.switch_speed_rad_s + p.switch_hysteresis_rad_s, True,
                                np.where(speed < p.switch_speed_rad_s - p.switch_hysteresis_rad_s,
                                         False, self.use_smo))
        return np.where(self.use_smo, v_s, v_e)


__all__ = ["OBSERVERS", "ObserverParams", "VelocityObserver"]
