"""Torque saturation of the law output: the last step before the PWM mapping.

    tau_sat = clip(tau, -limit, limit)        per joint, limit > 0 [N m]

The limit is ``controller.torque_limit_nm`` (seed 000: 150 N m) times the thermal derating
factor; the PWM stage saturates again at the drive's peak torque.
"""

from __future__ import annotations

import numpy as np


def saturate(tau_nm: np.ndarray, limit_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(clip(tau, -limit, limit), |tau| > limit)``; arrays of shape (n,), torques in N m."""
    tau = np.asarray(tau_nm, dtype=np.float64)
    limit = np.asarray(limit_nm, dtype=np.float64)
    return np.clip(tau, -limit, limit), np.abs(tau) > limit


__all__ = ["saturate"]
