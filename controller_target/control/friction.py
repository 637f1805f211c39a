"""Friction compensation from the nominal model, with a temperature-following gain
(seed 002 section 3.2).

The nominal drive data give each joint's viscous coefficient B [N m s/rad] and Coulomb
levels Tc+ / Tc- [N m] (``RobotModel.drive``, referred to the joint). The compensation adds
the friction the arm will have to overcome at the velocity the controller INTENDS:

    v_c    = qd_ref + lambda (q_ref - q)                         [rad/s]
    tau_fc = k(T) (B qd_ref + Tc(sign v_c) tanh(v_c / v_s))      [N m]

* Along a move, ``v_c ~ qd_ref``: the feed-forward of the seed ("friction_comp.m").
* In a hold (qd_ref = 0) a pure feed-forward is zero, and a joint whose PD torque
  ``Kp e`` is below its Coulomb level stops anywhere inside ``|e| < Tc / Kp`` (26 N m /
  100 N m/rad = 0.26 rad on the PUMA560's joint 1). The error term ``lambda e`` keeps the
  compensation on while an error is left, in the direction that removes it: the joint sees
  ``Kp e + Tc tanh(lambda e / v_s)`` against its friction, and the only rest point with an
  exact nominal model is e = 0. ``lambda`` [1/s] sets how far the error reaches: the
  Coulomb term is 76 % on at ``|e| = v_s / lambda`` (1 mrad at the defaults, about ten encoder counts: one count
  moves the compensation by a tenth of Tc, so a hold does not chatter).
* ``tanh(v / v_s)`` is the smooth sign the plant itself uses (``plant.coulomb_smoothing_rad_s``)
  and the Smith predictor's internal model: no chatter between +Tc and -Tc at v_c = 0.
* The viscous part uses qd_ref only: B lambda e would only add to Kp.

Temperature (seed 002 section 3.2: "用查表方式动态调整摩擦补偿增益"). The gain k(T) is a
lookup table over the firmware's winding-temperature estimate (``thermal.py``), linear
between the points and held flat beyond the ends:

    k(T) = interp(T, temp_points_c, gain_points)                 per joint

Gearbox lubricant thins as the drive warms, so friction calibrated cold over-compensates a
hot joint (the seed's 20 -> 40 degC example); a table falling with T removes that. The
default table is flat at 1 because the simulated plant's friction does not depend on
temperature: set the rig's measured table (``controller.friction.temp_points_c`` /
``gain_points``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_jit import jit

from controller_target.hal import ParameterError, joint_array, set_frozen


@dataclass(frozen=True, eq=False)
class FrictionCompParams:
    """viscous_nms_rad: B (n,) [N m s/rad]; coulomb_nm: (n, 2) [Tc+, Tc-] [N m] (signs
    ignored); error_gain_per_s: lambda [1/s] (>= 0; 0 = pure feed-forward of qd_ref);
    smoothing_rad_s: v_s [rad/s] (> 0); temp_points_c: increasing temperatures [degC] and
    gain_points: k at each (>= 0), same length >= 1."""

    viscous_nms_rad: np.ndarray
    coulomb_nm: np.ndarray
    error_gain_per_s: float = 5.0
    smoothing_rad_s: float = 0.005
    temp_points_c: Any = (25.0,)
    gain_points: Any = (1.0,)

    def __post_init__(self) -> None:
        b = joint_array(self.viscous_nms_rad, None, "viscous_nms_rad", "N m s/rad", min_value=0.0)
        n = b.shape[0]
        c = np.abs(np.array(self.coulomb_nm, dtype=np.float64))
        if c.shape != (n, 2) or not np.isfinite(c).all():
            raise ParameterError(f"coulomb_nm must be a finite ({n}, 2) array of [Tc+, Tc-] rows, "
                                 f"got shape {c.shape}")
        lam, vs = float(self.error_gain_per_s), float(self.smoothing_rad_s)
        if not (math.isfinite(lam) and lam >= 0.0):
            raise ParameterError(f"error_gain_per_s = {lam!r}: expected a gain >= 0 1/s")
        if not (math.isfinite(vs) and vs > 0.0):
            raise ParameterError(f"smoothing_rad_s = {vs!r}: expected a velocity > 0 rad/s")
        tp = np.array(self.temp_points_c, dtype=np.float64).reshape(-1)
        gp = np.array(self.gain_points, dtype=np.float64).reshape(-1)
        if tp.shape != gp.shape or tp.size == 0:
            raise ParameterError(f"temp_points_c has {tp.size} values and gain_points {gp.size}: "
                                 "give one gain per temperature (at least one)")
        if not (np.isfinite(tp).all() and np.isfinite(gp).all()) or (gp < 0).any() \
                or (np.diff(tp) <= 0).any():
            raise ParameterError(f"temp_points_c = {tp.tolist()} / gain_points = {gp.tolist()}: "
                                 "expected increasing finite temperatures and finite gains >= 0")
        set_frozen(self, viscous_nms_rad=b, coulomb_nm=c, error_gain_per_s=lam,
                   smoothing_rad_s=vs, temp_points_c=tp, gain_points=gp)

    @classmethod
    def from_config(cls, friction: Any, drive: Any) -> "FrictionCompParams":
        """From ``[controller.friction]`` and the nominal model's ``drive``."""
        return cls(viscous_nms_rad=np.asarray(drive.viscous_joint_nms_rad),
                   coulomb_nm=np.asarray(drive.coulomb_joint_nm),
                   error_gain_per_s=friction.error_gain_per_s,
                   smoothing_rad_s=friction.smoothing_rad_s,
                   temp_points_c=friction.temp_points_c, gain_points=friction.gain_points)


@jit
def table_gain(x: float, xp, fp) -> float:
    """``np.interp(x, xp, fp)`` for one value (xp increasing): numpy's algorithm and IEEE
    operations (ends held flat, NaN in NaN out, the value at a point exactly)."""
    m = xp.shape[0]
    if m == 1:
        return fp[0] if not (x < xp[0] or x > xp[0]) else fp[0]
    if x != x:
        return x
    if x < xp[0]:
        return fp[0]
    if x > xp[m - 1]:
        return fp[m - 1]
    j = 0
    while j < m - 1 and xp[j + 1] <= x:
        j += 1
    if j == m - 1 or xp[j] == x:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    y = slope * (x - xp[j]) + fp[j]
    if y != y:
        y = slope * (x - xp[j + 1]) + fp[j + 1]
        if y != y and fp[j] == fp[j + 1]:
            y = fp[j]
    return y


@jit
def intended_velocity(q_ref: float, q: float, qd_ref: float, error_gain: float) -> float:
    """``v_c = qd_ref + lambda (q_ref - q)`` [rad/s]."""
    return qd_ref + error_gain * (q_ref - q)


@jit
def compensation_nm(v_c: float, tanh_u: float, qd_ref: float, viscous: float, tc_pos: float,
                    tc_neg: float, gain: float) -> float:
    """``k (B qd_ref + Tc(sign v_c) tanh_u)``, ``tanh_u = np.tanh(v_c / v_s)`` (numpy's)."""
    level = tc_pos if v_c >= 0.0 else tc_neg
    return gain * (viscous * qd_ref + level * tanh_u)


@jit
def _gain_into(temp, xp, fp, out) -> None:
    for j in range(temp.shape[0]):
        out[j] = table_gain(temp[j], xp, fp)


@jit
def _velocity_into(q_ref, q, qd_ref, error_gain: float, v_s: float, v_c, u) -> None:
    for j in range(q.shape[0]):
        v_c[j] = intended_velocity(q_ref[j], q[j], qd_ref[j], error_gain)
        u[j] = v_c[j] / v_s


@jit
def _compensation_into(v_c, tanh_u, qd_ref, viscous, tc_pos, tc_neg, gain, out) -> None:
    for j in range(v_c.shape[0]):
        out[j] = compensation_nm(v_c[j], tanh_u[j], qd_ref[j], viscous[j], tc_pos[j],
                                 tc_neg[j], gain[j])


def thermal_gain(temp_c: np.ndarray, params: FrictionCompParams) -> np.ndarray:
    """k(T): the gain table interpolated at each joint's temperature [degC] (n,), clamped."""
    t = np.asarray(temp_c, dtype=np.float64)
    out = np.empty(t.shape)
    _gain_into(t.reshape(-1), params.temp_points_c, params.gain_points, out.reshape(-1))
    return out


def friction_compensation(q_ref_rad: np.ndarray, q_rad: np.ndarray, qd_ref_rad_s: np.ndarray,
                          temp_c: np.ndarray, params: FrictionCompParams) -> np.ndarray:
    """``k(T) (B qd_ref + Tc(sign v_c) tanh(v_c / v_s))``, ``v_c = qd_ref + lambda (q_ref - q)``.

    Arrays (n,): q in rad, qd_ref in rad/s, temperatures in degC. Returns N m (n,).
    """
    p = params
    f64 = np.float64
    qd_ref = np.asarray(qd_ref_rad_s, dtype=f64)
    n = qd_ref.shape[0]
    v_c, u, out = np.empty(n), np.empty(n), np.empty(n)
    _velocity_into(np.asarray(q_ref_rad, dtype=f64), np.asarray(q_rad, dtype=f64), qd_ref,
                   p.error_gain_per_s, p.smoothing_rad_s, v_c, u)
    np.tanh(u, out=u)   # numpy's tanh: compiled code would call libm's (last-bit differences)
    _compensation_into(v_c, u, qd_ref, p.viscous_nms_rad, p.coulomb_nm[:, 0], p.coulomb_nm[:, 1],
                       np.broadcast_to(thermal_gain(temp_c, p), (n,)), out)
    return out


__all__ = ["FrictionCompParams", "compensation_nm", "friction_compensation", "intended_velocity",
           "table_gain", "thermal_gain"]
