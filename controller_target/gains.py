"""Default PD gains: the seed's for the PUMA560, a bandwidth rule for any other arm.

PUMA560 (seed 000 section 3.2): Kp = [100, 150, 80, 40, 30, 20] N m/rad,
Kd = [10, 12, 8, 5, 4, 3] N m s/rad.

Other robots (a URDF): each joint is treated as a decoupled second-order loop on the
diagonal of the mass matrix at the zero pose, ``M_jj``, with a natural frequency of
``AUTO_BANDWIDTH_HZ`` and damping ``AUTO_DAMPING``:
``Kp = M_jj w^2``, ``Kd = 2 zeta M_jj w`` (seed 001 section 4.4's decoupled estimate). Set
``controller.kp`` / ``controller.kd`` to override.
"""

from __future__ import annotations

import math

import numpy as np

from robot_model import RobotModel

# here, not in control/pd.py: hil up's parent reads the defaults without importing numba
PUMA560_KP = (100.0, 150.0, 80.0, 40.0, 30.0, 20.0)  # N m/rad, seed 000 section 3.2
PUMA560_KD = (10.0, 12.0, 8.0, 5.0, 4.0, 3.0)  # N m s/rad, seed 000 section 3.2

AUTO_BANDWIDTH_HZ = 3.0
AUTO_DAMPING = 0.7


def default_gains(model: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """(kp (n,), kd (n,)) defaults for ``model``."""
    if model.name == "puma560" and model.n == 6:
        return np.array(PUMA560_KP, dtype=float), np.array(PUMA560_KD, dtype=float)
    m_diag = np.diag(model.inertia(np.zeros(model.n)))
    w = 2 * math.pi * AUTO_BANDWIDTH_HZ
    return m_diag * w * w, 2 * AUTO_DAMPING * m_diag * w
