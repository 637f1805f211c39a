"""URDF in and out: the 7-joint arm fixture, drive defaults, export round trip, bad files."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from robot_model import RobotModel, URDFError

from hil_tests.robot_model.conftest import ARM7_URDF, numeric_jacobian


def test_arm7_loads_and_works(arm7):
    assert arm7.n == 7 and arm7.name == "arm7" and arm7.tool_frame == "flange"
    assert arm7.joint_names == tuple(f"j{i}" for i in range(1, 8))
    q = np.linspace(-0.6, 0.9, 7)
    T = arm7.fkine(q)
    assert T.shape == (4, 4) and arm7.fkine_all(q).shape == (8, 4, 4)
    assert_allclose(arm7.fkine(np.zeros(7))[:3, 3], [0, 0, 0.1575 + 0.2025 + 0.2045 + 0.2155
                                                     + 0.1845 + 0.2155 + 0.081 + 0.045],
                    atol=1e-12)                                   # straight up at q = 0
    assert_allclose(arm7.jacob0(q), numeric_jacobian(arm7, q), atol=1e-7)
    assert arm7.jacob0(q).shape == arm7.jacobe(q).shape == (6, 7)
    assert arm7.rne(q, q, q).shape == (7,)
    assert_allclose(arm7.rne_batch(np.tile(q, (3, 1)), np.tile(q, (3, 1)), np.tile(q, (3, 1))),
                    np.tile(arm7.rne(q, q, q), (3, 1)), atol=1e-12)
    target = arm7.fkine(q + 0.15)
    r = arm7.ikine(target, q0=q)
    assert r.success, r.reason
    assert_allclose(arm7.fkine(r.q), target, atol=1e-9)
    assert arm7.pose("qz").shape == (7,)


def test_arm7_drive_from_urdf(arm7):
    d = arm7.drive
    assert_allclose(d.peak_torque_nm, [176, 176, 110, 110, 110, 40, 100])   # j7: no effort
    assert_allclose(d.viscous_joint_nms_rad, [0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 0.0])
    assert_allclose(d.coulomb_joint_nm[:, 0], [0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 0.0])
    assert_allclose(d.gear_ratio, 1) and not d.armature_kgm2.any()
    assert_allclose(d.torque_constant_nm_a, 0.1) and (d.encoder_lines == 4096).all()
    assert any("j7" in n and "100 N m" in n for n in arm7.notes)
    assert_allclose(arm7.qlim_rad[0], [-2.96, 2.96])


@pytest.mark.parametrize("which", ["puma_rigid", "arm7"])
def test_to_urdf_round_trip(which, request, tmp_path):
    m = request.getfixturevalue(which)
    path = tmp_path / "out.urdf"
    path.write_text(m.to_urdf())
    u = RobotModel.from_urdf(path)
    rng = np.random.default_rng(5)
    for q, qd, qdd in rng.uniform(-2, 2, (4, 3, m.n)):
        assert_allclose(u.rne(q, qd, qdd), m.rne(q, qd, qdd), atol=1e-11)
        assert_allclose(u.fkine(q), m.fkine(q), atol=1e-12)
    assert_allclose(u.qlim_rad, m.qlim_rad, atol=0)
    assert_allclose(u.drive.peak_torque_nm, m.drive.peak_torque_nm)
    assert_allclose(u.drive.viscous_joint_nms_rad, m.drive.viscous_joint_nms_rad)


def test_puma_urdf_has_primitive_geometry(puma):
    text = puma.to_urdf()
    assert text.count("<cylinder") >= 6 and "<box" in text
    with_payload = puma.with_payload(3.0).to_urdf()       # payload goes into link 6
    assert 'mass value="3.09' in with_payload


def _write(tmp_path, text, name="bad.urdf"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_urdf_that_does_not_parse(tmp_path):
    p = _write(tmp_path, "<robot name='x'><link name='a'>")
    with pytest.raises(URDFError, match=r"cannot load URDF '.*bad.urdf': not well-formed XML"):
        RobotModel.from_urdf(p)


def test_urdf_parser_message_is_included(tmp_path):
    p = _write(tmp_path, """<robot name="x"><link name="a"/><link name="b"/>
        <joint name="j" type="revolute"><parent link="a"/><child link="b"/></joint></robot>""")
    with pytest.raises(URDFError, match=r"bad.urdf'.*REVOLUTE but it does not specify limits"):
        RobotModel.from_urdf(p)
    assert issubclass(URDFError, ValueError)


def test_urdf_missing_file(tmp_path):
    with pytest.raises(URDFError, match=r"'.*nope.urdf' does not exist; pass the path"):
        RobotModel.from_urdf(tmp_path / "nope.urdf")


def test_urdf_continuous_joint_and_tree(tmp_path):
    cont = _write(tmp_path, """<robot name="x"><link name="a"/><link name="b"/>
        <joint name="spin" type="continuous"><parent link="a"/><child link="b"/>
        <axis xyz="0 0 1"/></joint></robot>""")
    with pytest.raises(URDFError, match=r"joint\(s\) spin are not one-coordinate joints"):
        RobotModel.from_urdf(cont)
    lim = '<limit lower="-1" upper="1" effort="1" velocity="1"/>'
    tree = _write(tmp_path, f"""<robot name="x"><link name="a"/><link name="b"/><link name="c"/>
        <joint name="j1" type="revolute"><parent link="a"/><child link="b"/>{lim}</joint>
        <joint name="j2" type="revolute"><parent link="a"/><child link="c"/>{lim}</joint>
        </robot>""", "tree.urdf")
    with pytest.raises(URDFError, match=r"a tree, not a serial chain"):
        RobotModel.from_urdf(tree)
    with pytest.raises(URDFError, match=r"no link 'hand' for the tool"):
        RobotModel.from_urdf(ARM7_URDF, tool_frame="hand")
    none = _write(tmp_path, '<robot name="x"><link name="a"/></robot>', "empty.urdf")
    with pytest.raises(URDFError, match=r"no movable joint"):
        RobotModel.from_urdf(none)
