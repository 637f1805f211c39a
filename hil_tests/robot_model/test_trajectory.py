"""jtraj, ctraj, ctraj_to_joints: the Toolbox's polynomial, exact ends, straight lines, reports."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from robot_model import RobotModelError
from robot_model.ik import pose_error
from robot_model.trajectory import Trajectory, ctraj, ctraj_to_joints, jtraj


def test_jtraj_matches_rtb(puma, rtb):
    tr = jtraj(puma.pose("qz"), puma.pose("qr"), rtb["jtraj_t"])
    assert isinstance(tr, Trajectory) and len(tr) == 51 and tr.n == 6
    assert_allclose(tr.q, rtb["jtraj_q"], atol=1e-13)
    assert_allclose(tr.qd, rtb["jtraj_qd"], atol=1e-12)
    assert_allclose(tr.qdd, rtb["jtraj_qdd"], atol=1e-11)
    v = jtraj(puma.pose("qz"), puma.pose("qn"), rtb["jtraj_t"], qd0=np.full(6, 0.1),
              qd1=np.full(6, -0.2))
    assert_allclose(v.q, rtb["jtraj_v_q"], atol=1e-13)
    assert_allclose(v.qd, rtb["jtraj_v_qd"], atol=1e-12)
    assert_allclose(v.qdd, rtb["jtraj_v_qdd"], atol=1e-11)


def test_jtraj_ends_are_exact():
    q0, qf = np.array([0.1, -0.4, 2.0]), np.array([1.3, 0.2, -1.7])
    tr = jtraj(q0, qf, np.linspace(0, 5, 5001))
    assert tr.q.shape == (5001, 3)
    assert (tr.q[0] == q0).all() and (tr.q[-1] == qf).all()
    assert (tr.qd[[0, -1]] == 0).all() and (tr.qdd[[0, -1]] == 0).all()
    v = jtraj(q0, qf, np.linspace(1, 3, 11), qd0=[1, 2, 3], qd1=[-1, 0, 1])
    assert (v.qd[0] == [1, 2, 3]).all() and (v.qd[-1] == [-1, 0, 1]).all()
    assert (v.qdd[[0, -1]] == 0).all() and (v.q[-1] == qf).all()


def test_jtraj_derivatives_match_numerical_differentiation():
    t = np.linspace(0.5, 2.5, 20001)
    tr = jtraj(np.array([0.0, 1.0]), np.array([2.0, -1.0]), t, qd0=[0.5, 0.0])
    dt = t[1] - t[0]
    assert_allclose(np.gradient(tr.q, dt, axis=0)[1:-1], tr.qd[1:-1], atol=1e-6)
    assert_allclose(np.gradient(tr.qd, dt, axis=0)[1:-1], tr.qdd[1:-1], atol=1e-5)


def test_jtraj_via_points():
    q0, qv, qf = np.zeros(2), np.array([1.0, -0.5]), np.array([2.0, 0.5])
    t = np.linspace(0, 3, 301)
    tr = jtraj(q0, qf, t, via=[qv], via_t_s=[1.0])
    assert_allclose(tr.q[100], qv, atol=0)
    # joint 1 keeps going (mean slope), joint 2 turns round (velocity 0 there)
    assert tr.qd[100][0] == pytest.approx(0.5 * (1.0 / 1.0 + 1.0 / 2.0))
    assert tr.qd[100][1] == 0.0
    for a in (tr.q, tr.qd):                              # continuous across the knot
        assert np.abs(np.diff(a, axis=0)).max() < 0.05
    assert (tr.q[-1] == qf).all() and (tr.qd[-1] == 0).all()
    eq = jtraj(q0, qf, t, via=[qv])                      # default: knots equally spaced
    assert_allclose(eq.q[150], qv, atol=0)


def test_jtraj_sample_count():
    tr = jtraj(np.zeros(1), np.ones(1), 11)
    assert_allclose(tr.t, np.linspace(0, 1, 11))
    assert tr.q[5, 0] == pytest.approx(0.5)


@pytest.mark.parametrize("args, kwargs, match", [
    ((np.zeros(2), np.zeros(3), 10), {}, r"qf must have shape \(2,\), got \(3,\)"),
    ((np.zeros((2, 2)), np.zeros(2), 10), {}, r"q0 must be a joint vector of shape \(n,\)"),
    ((np.zeros(2), np.zeros(2), 1), {}, r"sample count must be >= 2"),
    ((np.zeros(2), np.zeros(2), [0, 1, 1, 2]), {}, r"t must be strictly increasing"),
    ((np.zeros(2), [0, np.nan], 10), {}, r"qf must be finite"),
    ((np.zeros(2), np.ones(2), np.linspace(0, 1, 5)), {"via": [[1, 1]], "via_t_s": [1.5]},
     r"via_t_s must be strictly increasing and inside"),
    ((np.zeros(2), np.ones(2), 5), {"qd0": [1]}, r"qd0 must have shape \(2,\)"),
])
def test_jtraj_bad_input(args, kwargs, match):
    with pytest.raises(RobotModelError, match=match):
        jtraj(*args, **kwargs)


def test_ctraj_is_a_straight_line_with_smooth_timing(puma):
    T0 = puma.fkine(puma.pose("qn"))
    T1 = T0.copy()
    T1[:3, 3] += [0.1, 0.15, -0.1]
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T1[:3, :3] = T0[:3, :3] @ R
    Ts = ctraj(T0, T1, np.linspace(0, 2, 201))
    assert Ts.shape == (201, 4, 4)
    assert_allclose(Ts[0], T0, atol=1e-15)
    assert_allclose(Ts[-1], T1, atol=1e-12)
    d = Ts[:, :3, 3] - T0[:3, 3]
    u = (T1[:3, 3] - T0[:3, 3]) / np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    assert_allclose(d - np.outer(d @ u, u), 0, atol=1e-12)      # on the line
    s = d @ u / np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    assert (np.diff(s) >= 0).all() and s[1] < 1e-4                # quintic: slow start
    for Tk in Ts:                                                  # one rotation axis
        assert np.linalg.det(Tk[:3, :3]) == pytest.approx(1.0)
    assert_allclose(pose_error(Ts[100], T0)[3:] / np.linalg.norm(pose_error(Ts[100], T0)[3:]),
                    T0[:3, :3] @ [0, 0, 1], atol=1e-9)   # R0 Rz(s) R0^T


def test_ctraj_to_joints_follows_the_line(puma):
    T0 = puma.fkine(puma.pose("qn"))
    T1 = T0.copy()
    T1[:3, 3] += [0.0, 0.2, -0.1]
    Ts = ctraj(T0, T1, 40)
    Q, report = ctraj_to_joints(puma, Ts, "qn")
    assert report.ok, report.summary()
    assert report.summary() == "ok"
    for Tk, q in zip(Ts, Q):
        assert np.linalg.norm(pose_error(Tk, puma.fkine(q))) <= 1e-10
    assert np.abs(np.diff(Q, axis=0)).max() < 0.1                  # no branch jump


def test_ctraj_to_joints_reports_singularity_and_limits(puma):
    # a line that passes through the wrist singularity q5 = 0
    qa = np.array([0.0, 0.6, -2.6, 0.0, 0.3, 0.0])
    qb = np.array([0.0, 0.6, -2.6, 0.0, -0.3, 0.0])
    Ts = ctraj(puma.fkine(qa), puma.fkine(qb), 21)
    Q, report = ctraj_to_joints(puma, Ts, qa)
    assert not report.ok and report.near_singular
    assert "near a singularity" in report.summary()
    assert report.sigma_min.shape == (21,)
    # a start beyond joint 3's limit is reported, not hidden
    qc = np.array([0.2, 0.5, 0.9, 0.1, 0.5, 0.1])
    _, rep2 = ctraj_to_joints(puma, ctraj(puma.fkine(qc), puma.fkine(qc + 0.01), 5), qc)
    assert rep2.beyond_limits == (0, 1, 2, 3, 4)


def test_ctraj_to_joints_unreachable_rows_are_nan(puma):
    T0 = puma.fkine(puma.pose("qn"))
    T1 = T0.copy()
    T1[:3, 3] = [2.0, 0.0, 0.6]
    Q, report = ctraj_to_joints(puma, ctraj(T0, T1, 10), "qn")
    assert report.failed and np.isnan(Q[report.failed[-1]]).all()
    assert "IK failed" in report.summary()


def test_ctraj_bad_input(puma):
    with pytest.raises(RobotModelError, match=r"T0 must have shape \(4, 4\)"):
        ctraj(np.eye(3), np.eye(4), 5)
    with pytest.raises(RobotModelError, match=r"Ts must have shape \(N, 4, 4\)"):
        ctraj_to_joints(puma, np.eye(4), "qn")
