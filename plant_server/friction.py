"""Joint friction models, joint side, in N m.

``friction_nm`` is the torque that RESISTS motion (sign of the velocity); the plant applies
``tau_net = tau_actuator - friction_nm``.

* ``none``.
* ``viscous_coulomb`` (default; the PUMA560 dataset's B and Tc referred through the gears):
  ``F = B_j v + Tc_j(sign v) tanh(v / v_eps)``. The tanh regularisation (``v_eps`` =
  ``plant.coulomb_smoothing_rad_s``) keeps the explicit integrator stable; its price is a
  creep: a joint loaded below its Coulomb level moves at ``v_eps atanh(tau/Tc)`` instead of
  sticking (documented in docs/architecture.md).
* ``lugre`` (Canudas de Wit, Olsson, Astrom, Lischinsky 1995; seed 002 section 3.2): bristle
  state z per joint,

      g(v)  = Fc + (Fs - Fc) exp(-(v / v_s)^2)
      dz/dt = v - sigma0 |v| z / g(v)
      F     = sigma0 z + sigma1 dz/dt + sigma2 v

  with Fc the dataset's Coulomb level, Fs = static_ratio Fc, sigma2 = B_j. For a frozen v
  over a substep the z equation is linear and is integrated exactly
  (``z <- z_ss + (z - z_ss) exp(-sigma0 |v| dt / g)``), which is stable for any step; the
  sigma1 term uses the mean dz/dt over the substep.

``viscous_coulomb_nm`` is the per-joint formula, a numba function: the plant's compiled
substep (plant_server.kernels) and :class:`Friction` both call it. The tanh stays numpy's
(``np.tanh``, computed by the caller): numpy's SIMD tanh and the C library's, which compiled
code calls, differ in the last bit for about a quarter of all arguments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil_jit import jit


@jit
def viscous_coulomb_nm(v: float, tanh_v: float, viscous: float, coulomb_pos: float,
                       coulomb_neg: float) -> float:
    """``B v + Tc(sign v) tanh(v / v_eps)`` for one joint; ``tanh_v`` is
    ``np.tanh(v * (1 / v_eps))``."""
    level = coulomb_pos if v >= 0.0 else coulomb_neg
    return viscous * v + level * tanh_v


@jit
def _viscous_coulomb_into(v, tanh_v, viscous, coulomb_pos, coulomb_neg, out) -> None:
    for j in range(out.shape[0]):
        out[j] = viscous_coulomb_nm(v[j], tanh_v[j], viscous[j], coulomb_pos[j], coulomb_neg[j])


@dataclass(frozen=True)
class FrictionParams:
    model: str                       # "none" | "viscous_coulomb" | "lugre"
    viscous_nms_rad: np.ndarray      # B_j (n,)
    coulomb_pos_nm: np.ndarray       # Coulomb level for v > 0 (n,), >= 0
    coulomb_neg_nm: np.ndarray       # Coulomb level for v < 0 (n,), >= 0 (magnitude)
    smoothing_rad_s: float = 0.005
    sigma0_nm_rad: float = 1.0e5
    sigma1_nms_rad: float = 300.0
    stribeck_rad_s: float = 0.01
    static_ratio: float = 1.3


class Friction:
    """Friction bank; ``torque(v, dt)`` advances the LuGre state when that model is on."""

    def __init__(self, p: FrictionParams) -> None:
        if p.model not in ("none", "viscous_coulomb", "lugre"):
            raise ValueError(f"friction model {p.model!r}: expected 'none', 'viscous_coulomb' or 'lugre'")
        self.p = p
        self.z = np.zeros(p.viscous_nms_rad.shape[0])
        self.torque = {"none": self._none, "viscous_coulomb": self._vc, "lugre": self._lugre}[p.model]
        self._zero = np.zeros_like(self.z)
        self._inv_eps = 1.0 / p.smoothing_rad_s

    def reset(self) -> None:
        self.z[:] = 0.0

    def _none(self, v: np.ndarray, dt_s: float) -> np.ndarray:
        return self._zero

    def _vc(self, v: np.ndarray, dt_s: float) -> np.ndarray:
        p = self.p
        out = np.empty(v.shape[0])
        _viscous_coulomb_into(v, np.tanh(v * self._inv_eps), p.viscous_nms_rad,
                              p.coulomb_pos_nm, p.coulomb_neg_nm, out)
        return out

    def _lugre(self, v: np.ndarray, dt_s: float) -> np.ndarray:
        p = self.p
        fc = np.where(v >= 0.0, p.coulomb_pos_nm, p.coulomb_neg_nm)
        g = fc + (p.static_ratio - 1.0) * fc * np.exp(-(v / p.stribeck_rad_s) ** 2)
        g = np.maximum(g, 1e-12)  # joints without Coulomb friction: z stays at its bound
        rate = p.sigma0_nm_rad * np.abs(v) / g
        z_ss = np.sign(v) * g / p.sigma0_nm_rad
        z_new = z_ss + (self.z - z_ss) * np.exp(-rate * dt_s)
        dz = (z_new - self.z) / dt_s
        self.z = z_new
        return p.sigma0_nm_rad * z_new + p.sigma1_nms_rad * dz + p.viscous_nms_rad * v


def coulomb_creep_speed_rad_s(load_nm: float, coulomb_nm: float, smoothing_rad_s: float) -> float:
    """Steady speed of a joint loaded by ``load_nm`` below its Coulomb level (tanh model)."""
    if abs(load_nm) >= coulomb_nm:
        return math.inf
    return smoothing_rad_s * math.atanh(abs(load_nm) / coulomb_nm)
