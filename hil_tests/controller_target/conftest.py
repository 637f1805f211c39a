"""Shared fixtures of the controller_target tests: the PUMA560 and a tiny in-process arm.

``rigid_arm`` integrates ``model.accel`` with semi-implicit Euler (qd += h qdd; q += h qd),
the plant's scheme, written here independently of ``controller_target`` so that tests of
the control laws and of the Smith predictor have an oracle of their own.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def puma():
    robot_model = pytest.importorskip("robot_model")
    return robot_model.RobotModel.puma560()


def _rigid_arm_step(model, q, qd, tau, dt_s, substeps=1, friction=None):
    """Advance (q, qd) over dt_s with tau held; friction(qd) is the torque resisting motion."""
    h = dt_s / substeps
    q, qd = q.copy(), qd.copy()
    for _ in range(substeps):
        f = friction(qd) if friction is not None else 0.0
        qd = qd + h * model.accel(q, qd, tau - f)
        q = q + h * qd
    return q, qd


@pytest.fixture(scope="session")
def rigid_arm():
    return _rigid_arm_step
