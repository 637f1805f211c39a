"""PD control with gravity compensation (seed 000 section 3.2), the firmware's default law.

    tau = Kp (q_ref - q) + Kd (qd_ref - qd) + g(q)

g(q) is the nominal model's ``gravload(q)``: in the Robotics Toolbox convention it is the
joint torque that HOLDS the arm against gravity (``rne(q, 0, 0)``), so compensation ADDS it.
Seed 000 writes ``tau_total = tau_pd - tau_grav`` with a sign convention where tau_grav is
the torque gravity exerts on the joints (the opposite sign); both mean "the motors supply the
holding torque". With an exact g the steady-state error is zero up to the encoder resolution;
without it (g = 0) the arm settles where ``Kp (q_ref - q) = g(q)``.

Seed 000 defaults for the PUMA560: Kp = [100, 150, 80, 40, 30, 20] N m/rad,
Kd = [10, 12, 8, 5, 4, 3] N m s/rad (:data:`PUMA560_KP`, :data:`PUMA560_KD`).
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from hil_jit import jit

from controller_target.gains import PUMA560_KD, PUMA560_KP  # the seed's (there: no numba)


@jit
def pd_torque(q: float, qd: float, q_ref: float, qd_ref: float, kp: float, kd: float,
              g: float) -> float:
    """One joint's ``Kp (q_ref - q) + Kd (qd_ref - qd) + g``."""
    return kp * (q_ref - q) + kd * (qd_ref - qd) + g


@jit
def _pd_into(q, qd, q_ref, qd_ref, kp, kd, g, out) -> None:
    for j in range(q.shape[0]):
        out[j] = pd_torque(q[j], qd[j], q_ref[j], qd_ref[j], kp[j], kd[j], g[j])


def pd_gravity(q_rad: np.ndarray, qd_rad_s: np.ndarray, q_ref_rad: np.ndarray,
               qd_ref_rad_s: np.ndarray, kp: np.ndarray, kd: np.ndarray,
               g_nm: np.ndarray) -> np.ndarray:
    """PD with gravity compensation: tau = Kp (q_ref - q) + Kd (qd_ref - qd) + g.

    All arrays have shape (n,): q in rad, qd in rad/s, kp in N m/rad, kd in N m s/rad, g in
    N m (the holding torque ``gravload(q)``; zeros to switch compensation off). Returns the
    unsaturated torque command in N m.
    """
    f64 = np.float64
    q = np.asarray(q_rad, dtype=f64)
    out = np.empty(q.shape)
    b = [np.broadcast_to(np.asarray(x, dtype=f64), q.shape)
         for x in (qd_rad_s, q_ref_rad, qd_ref_rad_s, kp, kd, g_nm)]
    _pd_into(q, *b, out)
    return out


def hold_fixed_point(q_ref_rad: Any, kp: Any, g_plant: Callable[[np.ndarray], np.ndarray],
                     g_comp: Callable[[np.ndarray], np.ndarray] | None = None,
                     comp: Callable[[np.ndarray], np.ndarray] | None = None,
                     offset_nm: Any = 0.0, iterations: int = 500,
                     tol_rad: float = 1e-12) -> np.ndarray:
    """Where PD (+ G) (+ an error-driven compensation) comes to rest on a hold of ``q_ref``.

    Solves, for e = q_ref - q (n,) [rad], with the arm at rest (qd = qd_ref = 0):

        Kp e + comp(e) = g_plant(q_ref - e) - g_comp(q_ref - e) + offset

    g_plant: the torque that holds the TRUE arm at q (``gravload``); g_comp: the law's
    gravity compensation (None = PD only); comp(e): any further torque of the law at rest that
    depends on the error only and is non-decreasing in each e_j (the friction compensation
    ``Tc tanh(lambda e / v_s)``; None = none); offset_nm: a constant torque on the joints
    (``+-Tc`` bounds the band a stuck joint may rest in). ``PD only`` is Kp e = g(q), the
    seed's sag; with g_comp = g_plant the answer is e = 0.

    Outer fixed-point iteration on q (converges while |dg/dq| < Kp, true for every holding
    pose of the PUMA560 with the seed's gains), inner per-joint bisection of the monotone left
    side. Returns e (n,) [rad]; raises ValueError if the iteration does not settle.
    """
    q_ref = np.asarray(q_ref_rad, dtype=np.float64)
    kp = np.broadcast_to(np.asarray(kp, dtype=np.float64), q_ref.shape)
    if not (kp > 0).all():
        raise ValueError(f"kp = {kp.tolist()}: the fixed point needs Kp > 0 on every joint")

    def lhs(e: np.ndarray) -> np.ndarray:
        return kp * e + (comp(e) if comp is not None else 0.0)

    e = np.zeros_like(q_ref)
    # comp is bounded (its values at e = +-1e6 rad): the root lies within rhs/kp +- c/kp
    c = np.maximum(np.abs(comp(np.full_like(e, 1e6))), np.abs(comp(np.full_like(e, -1e6)))) \
        if comp is not None else np.zeros_like(e)
    for _ in range(iterations):
        q = q_ref - e
        rhs = g_plant(q) - (g_comp(q) if g_comp is not None else 0.0) + offset_nm
        lo, hi = (rhs - c) / kp - 1e-9, (rhs + c) / kp + 1e-9
        for _ in range(100):
            mid = 0.5 * (lo + hi)
            below = lhs(mid) < rhs
            lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
        new = 0.5 * (lo + hi)
        if np.max(np.abs(new - e)) < tol_rad:
            return new
        e = new
    raise ValueError("the hold fixed point did not converge: Kp is too low against the "
                     "gravity gradient at this pose")


__all__ = ["PUMA560_KD", "PUMA560_KP", "hold_fixed_point", "pd_gravity", "pd_torque"]
