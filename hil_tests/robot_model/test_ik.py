"""Inverse kinematics: DLS round trips, masks, limits, unreachable targets, analytic PUMA."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from robot_model import RobotModel, RobotModelError
from robot_model.ik import pose_error

CONFIGS = ["lun", "luf", "ldn", "ldf", "run", "ruf", "rdn", "rdf"]


def test_fkine_of_ikine_returns_the_target(puma):
    rng = np.random.default_rng(11)
    lim = puma.qlim_rad
    for _ in range(5):
        q_true = rng.uniform(lim[:, 0] * 0.8, lim[:, 1] * 0.8)
        T = puma.fkine(q_true)
        r = puma.ikine(T, q0=q_true + rng.uniform(-0.3, 0.3, 6))
        assert r.success, r.reason
        assert r.residual <= 1e-10 and r.reason == "" and r.iterations > 0
        assert np.linalg.norm(pose_error(T, puma.fkine(r.q))) <= 1e-10
        assert ((r.q >= lim[:, 0]) & (r.q <= lim[:, 1])).all()


def test_ikine_default_start_and_restarts(puma):
    T = puma.fkine(puma.pose("qn"))
    r = puma.ikine(T)
    assert r.success and np.linalg.norm(pose_error(T, puma.fkine(r.q))) <= 1e-10


def test_position_only_mask(puma):
    T = puma.fkine(puma.pose("qn"))
    T[:3, :3] = np.eye(3)                        # any orientation: ignored by the mask
    r = puma.ikine(T, q0=puma.pose("qn"), mask=[1, 1, 1, 0, 0, 0])
    assert r.success
    assert_allclose(puma.fkine(r.q)[:3, 3], T[:3, 3], atol=1e-10)


def test_unreachable_target_fails_with_reason(puma):
    T = np.eye(4)
    T[:3, 3] = [2.5, 0.0, 0.5]                   # the PUMA reaches about 0.9 m
    r = puma.ikine(T, slimit=3)
    assert not r.success
    assert r.residual > 1.0
    assert "out of reach" in r.reason and "3 search(es)" in r.reason


def test_solution_outside_limits_is_not_a_success(puma):
    # q3 = 0.9 rad is beyond joint 3's upper limit (45 deg); no 2 pi shift fixes it
    q = np.array([0.2, 0.5, 0.9, 0.1, 0.5, 0.1])
    T = puma.fkine(q)
    r = puma.ikine(T, q0=q, slimit=1)
    assert not r.success and "outside the joint limits" in r.reason and "joint 3" in r.reason
    free = puma.ikine(T, q0=q, slimit=1, check_limits=False)
    assert free.success


def test_ikine_bad_input(puma):
    with pytest.raises(RobotModelError, match=r"T must have shape \(4, 4\), got \(3, 3\)"):
        puma.ikine(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(RobotModelError, match=r"T must be a homogeneous transform"):
        puma.ikine(bad)
    with pytest.raises(RobotModelError, match=r"mask must be 6 weights >= 0"):
        puma.ikine(np.eye(4), mask=[0, 0, 0, 0, 0, 0])
    with pytest.raises(RobotModelError, match=r"q0 must have shape \(6,\)"):
        puma.ikine(np.eye(4), q0=[0, 0])
    with pytest.raises(RobotModelError, match=r"T must be finite"):
        puma.ikine(np.full((4, 4), np.nan))


@pytest.mark.parametrize("qi", [3, 5, 8])
def test_ikine_a_all_eight_branches_reach_the_target(puma, rtb, qi):
    T = puma.fkine(rtb["q"][qi])
    qs = []
    for c in CONFIGS:
        r = puma.ikine_a(T, c)
        assert r.success, (c, r.reason)
        assert np.linalg.norm(pose_error(T, puma.fkine(r.q))) <= 1e-10
        qs.append(r.q)
    assert len({tuple(np.round(q, 6)) for q in qs}) == 8          # 8 distinct branches


def test_ikine_a_matches_rtb_branches(puma, rtb):
    for c, q_ref in zip(rtb["meta"]["configs"], rtb["ik_q"]):
        q = puma.ikine_a(rtb["ik_target"], c).q
        # same branch; angles equal up to 2 pi (wrist angles may be wrapped differently)
        assert_allclose(np.angle(np.exp(1j * (q - q_ref))), 0.0, atol=1e-9)


def test_ikine_a_limits_and_reach(puma):
    T = puma.fkine(puma.pose("qn"))
    assert puma.ikine_a(T, "ruf").success
    failures = [c for c in CONFIGS if not puma.ikine_a(T, c, check_limits=True).success]
    assert failures and all("outside the joint limits" in
                            puma.ikine_a(T, c, check_limits=True).reason for c in failures)
    far = np.eye(4)
    far[:3, 3] = [3.0, 0.0, 0.6]
    r = puma.ikine_a(far)
    assert not r.success and "out of reach" in r.reason and np.isnan(r.q).all()


def test_ikine_a_is_puma_only(arm7):
    with pytest.raises(RobotModelError, match=r"ikine_a is the analytic solution for the "
                       r"PUMA560.*'arm7'.*use ikine\(\)"):
        arm7.ikine_a(np.eye(4))


def test_ikine_a_bad_config(puma):
    with pytest.raises(RobotModelError, match=r"config must pick at most one of l\|r"):
        puma.ikine_a(np.eye(4), "lrx")
    assert puma.ikine_a(puma.fkine(puma.pose("qn")), "r").success   # missing letters: u, n


def test_urdf_export_of_puma_is_not_puma(puma, tmp_path):
    p = tmp_path / "p.urdf"
    p.write_text(puma.to_urdf())
    with pytest.raises(RobotModelError, match="no DH table"):
        RobotModel.from_urdf(p).ikine_a(np.eye(4))
