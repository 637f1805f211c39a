"""Optional feed-forward terms added to the feedback law (inside the torque saturation).

* Coulomb friction compensation (seed 000 section 6, ``controller.friction_comp_kf``):

      tau_fc = Kf sign(qd_ref),   sign(v) = 0 for |v| <= v_th

  The threshold v_th (:data:`COULOMB_FF_THRESHOLD_RAD_S`, 1e-3 rad/s = 0.06 deg/s by
  default) keeps a reference that is at rest up to rounding (a hold, the ends of a jtraj)
  from chattering between +Kf and -Kf; it is the reference velocity, not the measured one,
  so encoder noise does not switch it.
* Computed-torque feed-forward, the nominal inverse dynamics of the reference:

      tau_ct = rne_nominal(q_ref, qd_ref, qdd_ref)

  ``include_gravity = False`` subtracts g(q_ref), for use together with gravity
  compensation g(q) at the measured q (the default law already adds that; adding both would
  count gravity twice).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil_jit import jit

COULOMB_FF_THRESHOLD_RAD_S = 1e-3


@jit
def coulomb_nm(v: float, kf: float, threshold: float) -> float:
    """One joint's ``Kf sign(v)``, 0 for ``|v| <= threshold`` (numpy's sign and where)."""
    s = 0.0
    if abs(v) > threshold:
        s = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else (0.0 if v == 0.0 else v))
    return s * kf


@jit
def _coulomb_into(v, kf, threshold: float, out) -> None:
    for j in range(v.shape[0]):
        out[j] = coulomb_nm(v[j], kf[j], threshold)


def coulomb_feedforward(qd_ref_rad_s: np.ndarray, kf_nm: np.ndarray,
                        threshold_rad_s: float = COULOMB_FF_THRESHOLD_RAD_S) -> np.ndarray:
    """Coulomb friction compensation ``Kf sign(qd_ref)``, zero for ``|qd_ref| <= threshold``.

    qd_ref in rad/s (n,), kf in N m (n,) or a scalar; returns N m (n,).
    """
    v = np.asarray(qd_ref_rad_s, dtype=np.float64)
    out = np.empty(v.shape)
    _coulomb_into(v, np.broadcast_to(np.asarray(kf_nm, dtype=np.float64), v.shape),
                  float(threshold_rad_s), out)
    return out


def rne_nominal(model: Any, q_ref_rad: np.ndarray, qd_ref_rad_s: np.ndarray,
                qdd_ref_rad_s2: np.ndarray, include_gravity: bool = True) -> np.ndarray:
    """Computed-torque feed-forward: the nominal model's inverse dynamics of the reference.

    ``model`` is the firmware's nominal ``RobotModel`` (``model.rne(q, qd, qdd)``,
    ``model.gravload(q)``), or its ``NominalDynamics`` (the same Pinocchio calls without
    RobotModel's checks: the firmware's tick); arrays have shape (n,) (rad, rad/s, rad/s^2). Returns N m (n,);
    with ``include_gravity = False``, ``rne(q, qd, qdd) - gravload(q)``.
    """
    tau = model.rne(q_ref_rad, qd_ref_rad_s, qdd_ref_rad_s2)
    if not include_gravity:
        tau = tau - model.gravload(q_ref_rad)
    return tau


__all__ = ["COULOMB_FF_THRESHOLD_RAD_S", "coulomb_feedforward", "coulomb_nm", "rne_nominal"]
