"""Shared fixtures of the robot_model tests: models, the RTB reference values, the 7-joint URDF."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robot_model import RobotModel

FIXTURES = Path(__file__).with_name("fixtures")
ARM7_URDF = FIXTURES / "arm7.urdf"


@pytest.fixture(scope="session")
def puma() -> RobotModel:
    """The PUMA560 with armature (the plant's model)."""
    return RobotModel.puma560(armature=True)


@pytest.fixture(scope="session")
def puma_rigid() -> RobotModel:
    """The PUMA560 without armature (rigid bodies only)."""
    return RobotModel.puma560(armature=False)


@pytest.fixture(scope="session")
def arm7() -> RobotModel:
    return RobotModel.from_urdf(ARM7_URDF)


@pytest.fixture(scope="session")
def rtb() -> dict:
    """roboticstoolbox-python 1.5.0 reference values (see fixtures/README.md)."""
    with np.load(FIXTURES / "rtb_puma560.npz", allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["meta"] = json.loads(str(data["meta"]))
    return data


def numeric_jacobian(model: RobotModel, q: np.ndarray, h: float = 1e-7) -> np.ndarray:
    """Seed 001 section 5.2: J from central differences of fkine, rows [v; w] (base frame)."""
    J = np.zeros((6, model.n))
    for k in range(model.n):
        dq = np.zeros(model.n)
        dq[k] = h
        Tp, Tm = model.fkine(q + dq), model.fkine(q - dq)
        J[:3, k] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
        dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ model.fkine(q)[:3, :3].T
        J[3:, k] = [dR[2, 1], dR[0, 2], dR[1, 0]]
    return J
