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

import numpy as np

PUMA560_KP = (100.0, 150.0, 80.0, 40.0, 30.0, 20.0)  # N m/rad, seed 000 section 3.2
PUMA560_KD = (10.0, 12.0, 8.0, 5.0, 4.0, 3.0)  # N m s/rad, seed 000 section 3.2


def pd_gravity(q_rad: np.ndarray, qd_rad_s: np.ndarray, q_ref_rad: np.ndarray,
               qd_ref_rad_s: np.ndarray, kp: np.ndarray, kd: np.ndarray,
               g_nm: np.ndarray) -> np.ndarray:
    """PD with gravity compensation: tau = Kp (q_ref - q) + Kd (qd_ref - qd) + g.

    All arrays have shape (n,): q in rad, qd in rad/s, kp in N m/rad, kd in N m s/rad, g in
    N m (the holding torque ``gravload(q)``; zeros to switch compensation off). Returns the
    unsaturated torque command in N m.
    """
    return kp * (q_ref_rad - q_rad) + kd * (qd_ref_rad_s - qd_rad_s) + g_nm


__all__ = ["PUMA560_KD", "PUMA560_KP", "pd_gravity"]
