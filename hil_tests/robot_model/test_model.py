"""RobotModel: dynamics and kinematics against roboticstoolbox-python, properties, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from hil_config.schema import RobotConfig
from robot_model import RobotModel, RobotModelError

from hil_tests.robot_model.conftest import ARM7_URDF, numeric_jacobian

RTOL = 1e-9


def _rel_close(actual: np.ndarray, desired: np.ndarray) -> None:
    """|actual - desired| <= 1e-9 relative to the largest |desired| of the quantity."""
    scale = max(np.abs(desired).max(), 1e-12)
    assert np.abs(actual - desired).max() <= RTOL * scale, np.abs(actual - desired).max()


# ---------------------------------------------------------------- vs the Toolbox
@pytest.mark.parametrize("tag", ["rigid", "armature"])
def test_dynamics_match_rtb(tag, rtb):
    m = RobotModel.puma560(armature=(tag == "armature"))
    for k, (q, qd, qdd, tau) in enumerate(zip(rtb["q"], rtb["qd"], rtb["qdd"], rtb["tau"])):
        _rel_close(m.rne(q, qd, qdd), rtb[f"{tag}_rne"][k])
        _rel_close(m.gravload(q), rtb[f"{tag}_gravload"][k])
        _rel_close(m.inertia(q), rtb[f"{tag}_inertia"][k])
        _rel_close(m.coriolis(q, qd), rtb[f"{tag}_coriolis"][k])
        _rel_close(m.accel(q, qd, tau), rtb[f"{tag}_accel"][k])


def test_armature_is_jm_g2_on_the_diagonal(puma, puma_rigid):
    q = puma.pose("qn")
    assert_allclose(np.diag(puma.inertia(q) - puma_rigid.inertia(q)), puma.drive.armature_kgm2,
                    rtol=1e-12)
    assert puma.armature and not puma_rigid.armature


def test_kinematics_match_rtb(puma, rtb):
    for k, q in enumerate(rtb["q"]):
        assert_allclose(puma.fkine(q), rtb["fkine"][k], atol=1e-12)
        assert_allclose(puma.fkine_all(q), rtb["fkine_all"][k], atol=1e-12)
        assert_allclose(puma.jacob0(q), rtb["jacob0"][k], atol=1e-12)
        assert_allclose(puma.jacobe(q), rtb["jacobe"][k], atol=1e-12)
        assert puma.manipulability(q) == pytest.approx(rtb["manipulability"][k], abs=1e-12)


def test_full_rtb_rne_is_ours_minus_friction(puma, rtb):
    """The shipped Toolbox rne = rigid + Jm G^2 qdd - friction(qd): checks the friction sign."""
    for k, (q, qd, qdd) in enumerate(zip(rtb["q"], rtb["qd"], rtb["qdd"])):
        _rel_close(puma.rne(q, qd, qdd) - puma.friction(qd), rtb["shipped_rne"][k])


# ---------------------------------------------------------------- properties
def _states(n: int, count: int = 6, seed: int = 7):
    rng = np.random.default_rng(seed)
    return [tuple(rng.uniform(-2, 2, (3, n))) for _ in range(count)]


@pytest.mark.parametrize("which", ["puma", "arm7"])
def test_mass_matrix_symmetric_positive_definite(which, request):
    m = request.getfixturevalue(which)
    for q, _, _ in _states(m.n):
        M = m.inertia(q)
        assert_allclose(M, M.T, atol=0)
        assert np.linalg.eigvalsh(M).min() > 0


@pytest.mark.parametrize("which", ["puma", "arm7"])
def test_rne_identities(which, request):
    m = request.getfixturevalue(which)
    z = np.zeros(m.n)
    for q, qd, qdd in _states(m.n):
        assert_allclose(m.rne(q, z, z), m.gravload(q), atol=1e-12)
        # Coriolis check: C(q, qd) qd == rne(q, qd, 0) - g(q)
        assert_allclose(m.coriolis(q, qd) @ qd, m.rne(q, qd, z) - m.gravload(q), atol=1e-10)
        # rne = M qdd + C qd + g, and accel inverts rne
        assert_allclose(m.rne(q, qd, qdd),
                        m.inertia(q) @ qdd + m.coriolis(q, qd) @ qd + m.gravload(q), atol=1e-10)
        assert_allclose(m.accel(q, qd, m.rne(q, qd, qdd)), qdd, atol=1e-9)


def test_mdot_minus_2c_is_skew(puma):
    """Passivity: dM/dt - 2 C is skew-symmetric (C from the Christoffel symbols)."""
    q, qd, _ = _states(6, 1)[0]
    h = 1e-6
    Mdot = (puma.inertia(q + h * qd) - puma.inertia(q - h * qd)) / (2 * h)
    S = Mdot - 2 * puma.coriolis(q, qd)
    assert_allclose(S, -S.T, atol=1e-7)


def test_jacobian_matches_numerical_difference(puma):
    for q, _, _ in _states(6):
        assert_allclose(puma.jacob0(q), numeric_jacobian(puma, q), atol=1e-7)
    q = puma.pose("qn")
    R = puma.fkine(q)[:3, :3]
    Je = puma.jacobe(q)
    assert_allclose(np.vstack([R @ Je[:3], R @ Je[3:]]), puma.jacob0(q), atol=1e-12)


def test_singularity_measures(puma):
    assert puma.sigma_min(puma.pose("qz")) < 1e-10       # q5 = 0: wrist singular
    assert puma.sigma_min(puma.pose("qn")) > 0.01
    s = np.linalg.svd(puma.jacob0(puma.pose("qn")), compute_uv=False)
    assert puma.manipulability(puma.pose("qn")) == pytest.approx(np.prod(s))


def test_rne_batch_equals_single_calls(puma):
    rng = np.random.default_rng(3)
    Q, QD, QDD = rng.uniform(-2, 2, (3, 257, 6))
    ref = np.array([puma.rne(q, qd, qdd) for q, qd, qdd in zip(Q, QD, QDD)])
    for threads in (None, 1, 2):
        assert_allclose(puma.rne_batch(Q, QD, QDD, num_threads=threads), ref, atol=1e-12)
    assert puma.rne_batch(Q[:0], QD[:0], QDD[:0]).shape == (0, 6)


def test_fdyn_holds_still_under_gravity_compensation(puma):
    q0 = puma.pose("qn")
    t, q, qd = puma.fdyn(0.2, lambda t, q, qd: puma.gravload(q), q0, np.zeros(6), dt_s=0.002)
    assert t.shape == (101,) and q.shape == qd.shape == (101, 6)
    assert t[-1] == pytest.approx(0.2)
    assert_allclose(q[-1], q0, atol=1e-10)


def test_fdyn_free_motion_conserves_energy(puma_rigid):
    """No torque, no friction: kinetic + potential energy stays constant (RK4, 1 ms)."""
    m = puma_rigid
    t, q, qd = m.fdyn(0.3, lambda t, q, qd: np.zeros(6), m.pose("qn"), np.zeros(6), 0.0005)

    def energy(qk, vk):
        import pinocchio as pin
        d = m.new_data()
        return 0.5 * vk @ m.inertia(qk) @ vk + pin.computePotentialEnergy(m.pin_model, d, qk)

    e = [energy(a, b) for a, b in zip(q, qd)]
    assert np.ptp(e) < 1e-6 * (1 + abs(e[0]))
    assert np.abs(q[-1] - q[0]).max() > 0.05           # it did fall


# ---------------------------------------------------------------- payload, nominal, config
def test_payload_adds_point_mass_gravity(puma):
    """Oracle: a point mass m at p adds -J_p^T m g_vec = J_p^T [0, 0, m 9.81] to g(q)."""
    mass, com = 2.0, np.array([0.0, 0.0, 0.1])
    loaded = puma.with_payload(mass, com)
    import pinocchio as pin

    pm = puma.pin_model
    frame = pm.frames[pm.getFrameId(puma.tool_frame)]
    pm2 = pm.copy()
    pm2.addFrame(pin.Frame("probe", frame.parentJoint,
                           frame.placement * pin.SE3(np.eye(3), com), pin.FrameType.OP_FRAME))
    d2 = pm2.createData()
    for q, _, _ in _states(6, 4):
        Jp = pin.computeFrameJacobian(pm2, d2, q, pm2.getFrameId("probe"),
                                      pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        assert_allclose(loaded.gravload(q) - puma.gravload(q),
                        Jp.T @ np.array([0, 0, mass * 9.81]), atol=1e-10)
    assert loaded.payload_kg == 2.0 and puma.payload_kg == 0.0
    assert_allclose(loaded.with_payload(0.0).gravload(q), puma.gravload(q), atol=1e-12)


def test_nominal_scales_masses(puma):
    q = puma.pose("qn")
    assert_allclose(puma.nominal(mass_scale=1.15).gravload(q), 1.15 * puma.gravload(q),
                    rtol=1e-12, atol=1e-12)
    link3 = puma.nominal(link_mass_scale=[1, 1, 1.15, 1, 1, 1])
    assert link3.pin_model.inertias[3].mass == pytest.approx(4.8 * 1.15)
    assert link3.pin_model.inertias[2].mass == pytest.approx(17.4)
    assert_allclose(link3.drive.armature_kgm2, puma.drive.armature_kgm2)
    both = puma.nominal(mass_scale=1.15, payload_kg=1.0)
    assert both.payload_kg == 1.0
    assert not np.allclose(both.gravload(q), puma.nominal(mass_scale=1.15).gravload(q))
    assert_allclose(puma.gravload(q), RobotModel.puma560().gravload(q))  # original untouched


def test_from_config():
    m = RobotModel.from_config(RobotConfig())
    assert m.name == "puma560" and m.payload_kg == 0.0 and m.armature
    loaded = RobotModel.from_config(RobotConfig(payload_kg=1.5, payload_com_m=[0, 0, 0.05]))
    assert loaded.payload_kg == 1.5
    assert_allclose(loaded.payload_com_m, [0, 0, 0.05])
    arm = RobotModel.from_config(RobotConfig(model=str(ARM7_URDF)))
    assert arm.n == 7


def test_poses_and_description(puma):
    assert list(puma.named_poses) == ["qz", "qr", "qs", "qn"]
    assert_allclose(puma.pose("qn"), [0, np.pi / 4, -np.pi, 0, np.pi / 4, 0])
    assert_allclose(puma.pose([0.1] * 6), [0.1] * 6)
    p = puma.named_poses
    p["qz"][0] = 9.0
    assert puma.pose("qz")[0] == 0.0                    # copies, not views
    assert puma.qlim_rad.shape == (6, 2)
    assert puma.joint_names == tuple(f"joint{i}" for i in range(1, 7))
    assert puma.new_data() is not None and puma.pin_model.nv == 6
    assert "puma560" in repr(puma)


# ---------------------------------------------------------------- bad input
def test_unknown_pose(puma):
    with pytest.raises(RobotModelError, match=r"unknown pose 'qx'; known poses: qz, qr, qs, qn"):
        puma.pose("qx")


@pytest.mark.parametrize("call, match", [
    (lambda m: m.rne(np.zeros(5), np.zeros(6), np.zeros(6)), r"q must have shape \(6,\), got \(5,\)"),
    (lambda m: m.rne(np.zeros(6), [0] * 7, np.zeros(6)), r"qd must have shape \(6,\), got \(7,\)"),
    (lambda m: m.gravload(np.zeros((2, 6))), r"q must have shape \(6,\), got \(2, 6\).*_batch"),
    (lambda m: m.inertia("abc"), r"q must be 6 numbers"),
    (lambda m: m.accel(np.zeros(6), np.zeros(6), np.zeros(3)), r"tau must have shape \(6,\)"),
    (lambda m: m.pose([1, 2]), r"pose must have shape \(6,\), got \(2,\)"),
    (lambda m: m.rne_batch(np.zeros((4, 6)), np.zeros((4, 6)), np.zeros((3, 6))),
     r"same number of rows, got 4, 4, 3"),
    (lambda m: m.rne_batch(np.zeros((4, 5)), np.zeros((4, 6)), np.zeros((4, 6))),
     r"Q must have shape \(N, 6\), got \(4, 5\)"),
    (lambda m: m.with_payload(-1.0), r"payload mass must be a finite number >= 0 kg"),
    (lambda m: m.nominal(mass_scale=0), r"mass_scale must be a finite number > 0"),
    (lambda m: m.nominal(link_mass_scale=[1, 1, -1, 1, 1, 1]), r"link_mass_scale must be > 0"),
    (lambda m: m.fdyn(-1, lambda t, q, qd: q, np.zeros(6), np.zeros(6)), r"t_end_s must be"),
    (lambda m: m.fdyn(0.01, lambda t, q, qd: q[:2], np.zeros(6), np.zeros(6)),
     r"torque_fn must return shape \(6,\), got \(2,\)"),
])
def test_bad_shapes(puma, call, match):
    with pytest.raises(RobotModelError, match=match):
        call(puma)


@pytest.mark.parametrize("fn, args, match", [
    ("rne", ("nan_q", "z", "z"), r"q must be finite, got nan at index 2"),
    ("rne", ("z", "nan_q", "z"), r"qd must be finite, got nan at index 2"),
    ("rne", ("z", "z", "inf_q"), r"qdd must be finite, got inf at index 2"),
    ("gravload", ("nan_q",), r"q must be finite"),
    ("inertia", ("nan_q",), r"q must be finite"),
    ("coriolis", ("z", "nan_q"), r"qd must be finite"),
    ("accel", ("z", "z", "nan_q"), r"tau must be finite"),
    ("fkine", ("nan_q",), r"q must be finite"),
    ("jacob0", ("nan_q",), r"q must be finite"),
    ("friction", ("nan_q",), r"qd must be finite"),
])
def test_non_finite_input_is_named(puma, fn, args, match):
    z = np.zeros(6)
    bad = {"z": z, "nan_q": np.array([0, 0, np.nan, 0, 0, 0.0]),
           "inf_q": np.array([0, 0, np.inf, 0, 0, 0.0])}
    with pytest.raises(RobotModelError, match=match):
        getattr(puma, fn)(*[bad[a] for a in args])
    with pytest.raises(RobotModelError, match="finite"):
        puma.rne_batch(np.full((3, 6), np.nan), np.zeros((3, 6)), np.zeros((3, 6)))


def test_with_link_mass_adds_a_point_mass_at_the_link_com():
    import pinocchio as pin
    from robot_model import RobotModel as RM
    m = RM.puma560()
    m2 = m.with_link_mass([0, 1.0, 0, 0, 0, 0])
    q = m.pose("qn")
    # oracle: a 1 kg point at link 2's centre of mass adds m g times the horizontal lever of
    # that point about joint 2's axis; measured through the Jacobian of the COM position
    data = m.new_data()
    pin.forwardKinematics(m.pin_model, data, q)
    pin.updateFramePlacements(m.pin_model, data)
    com_local = m.pin_model.inertias[2].lever
    J = pin.computeJointJacobians(m.pin_model, data, q)
    Jj = pin.getJointJacobian(m.pin_model, data, 2, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    r = data.oMi[2].rotation @ com_local
    Jp = Jj[:3] - np.cross(r, Jj[3:].T).T  # velocity of the COM point
    expected = m.gravload(q) + (Jp.T @ np.array([0, 0, 9.81]))
    np.testing.assert_allclose(m2.gravload(q), expected, rtol=1e-9, atol=1e-9)
