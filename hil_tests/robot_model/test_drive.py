"""DriveParams: joint-side values, the friction law and its sign (vs the Toolbox)."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from robot_model import DriveParams, RobotModelError


def test_joint_side_values(puma):
    d = puma.drive
    G = np.array([-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686])
    assert_allclose(d.gear_ratio, G)
    assert_allclose(d.armature_kgm2, d.motor_inertia_kgm2 * G ** 2)
    assert d.armature_kgm2[0] == pytest.approx(200e-6 * 62.6111 ** 2)
    assert_allclose(d.viscous_joint_nms_rad, d.viscous_motor_nms_rad * G ** 2)
    assert_allclose(d.coulomb_joint_nm, np.abs(G)[:, None] * d.coulomb_motor_nm)
    assert (d.coulomb_joint_nm[:, 0] > 0).all() and (d.coulomb_joint_nm[:, 1] < 0).all()


def test_friction_matches_rtb_link_friction(puma, rtb):
    for qd, ref in zip(rtb["qd"], rtb["friction"]):
        assert_allclose(puma.friction(qd), ref, rtol=1e-12)


def test_friction_opposes_motion(puma):
    d = puma.drive
    assert (puma.friction(np.full(6, 0.5)) < 0).all()
    assert (puma.friction(np.full(6, -0.5)) > 0).all()
    assert_allclose(puma.friction(np.zeros(6)), 0.0)
    tiny = puma.friction(np.full(6, 1e-12))
    assert_allclose(tiny, -d.coulomb_joint_nm[:, 0], rtol=1e-6)    # Tc+ for qd > 0
    assert_allclose(d.friction(np.full((3, 6), -1e-12)), np.tile(-d.coulomb_joint_nm[:, 1], (3, 1)),
                    rtol=1e-6)                                      # batches broadcast


def test_arrays_are_read_only_and_checked(puma):
    with pytest.raises(ValueError):
        puma.drive.gear_ratio[0] = 1.0
    kw = puma.drive.as_dict()
    kw["peak_torque_nm"] = [1.0, 2.0]
    with pytest.raises(RobotModelError, match=r"peak_torque_nm must have shape \(6,\), got \(2,\)"):
        DriveParams(**kw)
    kw = puma.drive.as_dict()
    kw["coulomb_motor_nm"] = [[0.1]] * 6
    with pytest.raises(RobotModelError, match=r"coulomb_motor_nm must have shape \(6, 2\)"):
        DriveParams(**kw)
    assert DriveParams(**puma.drive.as_dict()).n == 6
