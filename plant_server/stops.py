"""Mechanical joint end stops: a stiff one-sided spring with a damper on entry.

Beyond a limit by ``delta > 0`` the stop pushes back with ``K delta`` and, while the joint
still moves into it, damps with ``D v``; inside the limits it exerts nothing. The spring acts
on the whole region beyond the limit, so a fast joint cannot tunnel through it: it only
penetrates about ``v / sqrt(K / I)`` before it is turned around. With the defaults (K = 2e4
N m/rad, D = 400 N m s/rad) and the PUMA560's smallest reflected inertia (~0.19 kg m^2 at
joint 6), ``sqrt(K/I) dt`` is 0.06 at 5 kHz: well inside the stability region.

``joint_stop_nm`` is the per-joint formula, a numba function: the plant's compiled substep
(plant_server.kernels) and :func:`stop_torque` both call it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil_jit import jit


@jit
def joint_stop_nm(q: float, v: float, q_min: float, q_max: float, stiffness: float,
                  damping: float) -> float:
    """The stop torque on one joint: ``-K delta - D v_in`` beyond a limit (``v_in`` the
    velocity into the stop, 0 moving out), ``-0.0`` inside (adding it changes nothing)."""
    over = q - q_max
    under = q - q_min
    if over > 0.0:
        k, vin = over, (v if v >= 0.0 or v != v else 0.0)
    elif under < 0.0:
        k, vin = under, (v if v <= 0.0 or v != v else 0.0)
    else:
        k, vin = 0.0, 0.0
    return -stiffness * k - damping * vin


@jit
def _stop_into(q, v, q_min, q_max, stiffness, damping, out) -> None:
    for j in range(out.shape[0]):
        out[j] = joint_stop_nm(q[j], v[j], q_min[j], q_max[j], stiffness[j], damping[j])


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
    n = q.shape[0]
    out = np.empty(n)
    k, d = (np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=np.float64), n))
            for x in (p.stiffness_nm_rad, p.damping_nms_rad))
    _stop_into(q, v, p.q_min_rad, p.q_max_rad, k, d, out)
    return out
