"""Mechanical joint end stops: a stiff one-sided spring with a damper on entry.

Beyond a limit by ``delta > 0`` the stop pushes back with ``K delta`` and, while the joint
still moves into it, damps with ``D v``; inside the limits it exerts nothing. The spring acts
on the whole region beyond the limit, so a fast joint cannot tunnel through it: it only
penetrates about ``v / sqrt(K / I)`` before it is turned around. With the defaults (K = 2e4
N m/rad, D = 400 N m s/rad) and the PUMA560's smallest reflected inertia (~0.19 kg m^2 at
joint 6), ``sqrt(K/I) dt`` is 0.06 at 5 kHz: well inside the stability region.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StopParams:
    q_min_rad: np.ndarray
    q_max_rad: np.ndarray
    stiffness_nm_rad: float | np.ndarray = 2.0e4
    damping_nms_rad: float | np.ndarray = 400.0


def stop_torque(q: np.ndarray, v: np.ndarray, p: StopParams) -> np.ndarray | None:
    """End-stop torque (n,), or None when every joint is inside its limits (the fast path)."""
    over = q - p.q_max_rad
    under = q - p.q_min_rad
    if over.max() <= 0.0 and under.min() >= 0.0:
        return None
    # per-joint K and D (light joints get softer stops: core._stable_stops)
    k = np.where(over > 0.0, over, np.where(under < 0.0, under, 0.0))
    vin = np.where(over > 0.0, np.maximum(v, 0.0), np.where(under < 0.0, np.minimum(v, 0.0), 0.0))
    return -p.stiffness_nm_rad * k - p.damping_nms_rad * vin
