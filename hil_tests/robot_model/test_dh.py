"""DH table -> Pinocchio: link frames equal the product of A_i = Rz Tz Tx Rx (hand-coded)."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
from numpy.testing import assert_allclose

from robot_model.dh import DHLink, build_dh_model, inertia_from_rtb


def A(link: DHLink, q: float) -> np.ndarray:
    th = q + link.offset_rad
    ct, st, ca, sa = math.cos(th), math.sin(th), math.cos(link.alpha_rad), math.sin(link.alpha_rad)
    return np.array([[ct, -st * ca, st * sa, link.a_m * ct], [st, ct * ca, -ct * sa, link.a_m * st],
                     [0, sa, ca, link.d_m], [0, 0, 0, 1]])


LINKS = [DHLink(0.3, 0.1, math.pi / 2, offset_rad=0.2, mass_kg=2.0, com_m=(0.1, 0.0, 0.05),
                inertia_kgm2=inertia_from_rtb(0.01, 0.02, 0.03, 0.001, 0.0, 0.002)),
         DHLink(0.0, 0.4, 0.0, mass_kg=1.0, com_m=(-0.2, 0, 0)),
         DHLink(0.1, 0.0, -math.pi / 2, offset_rad=-0.4)]


def test_link_frames_are_dh_products():
    tool = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.05]))
    model = build_dh_model(LINKS, "test", tool=tool)
    data = model.createData()
    q = np.array([0.3, -0.7, 1.1])
    pin.framesForwardKinematics(model, data, q)
    T = np.eye(4)
    for i, link in enumerate(LINKS, start=1):
        T = T @ A(link, q[i - 1])
        assert_allclose(data.oMf[model.getFrameId(f"link{i}")].homogeneous, T, atol=1e-14)
    assert_allclose(data.oMf[model.getFrameId("tool")].homogeneous, T @ tool.homogeneous,
                    atol=1e-14)


def test_inertia_attached_in_link_frame():
    """The body's mass and COM in the world equal the DH link frame's transform of (m, r)."""
    model = build_dh_model(LINKS, "test")
    data = model.createData()
    q = np.array([0.5, 0.2, -0.3])
    pin.centerOfMass(model, data, q)
    pin.framesForwardKinematics(model, data, q)
    com = np.zeros(3)
    for i, link in enumerate(LINKS, start=1):
        T = data.oMf[model.getFrameId(f"link{i}")].homogeneous
        com += link.mass_kg * (T[:3, :3] @ np.array(link.com_m) + T[:3, 3])
    assert_allclose(data.com[0], com / sum(L.mass_kg for L in LINKS), atol=1e-14)
    I1 = model.inertias[1]
    X = LINKS[0].static_transform()
    assert_allclose(I1.inertia, X.rotation @ np.array(LINKS[0].inertia_kgm2) @ X.rotation.T,
                    atol=1e-15)


def test_inertia_from_rtb_order():
    I = np.array(inertia_from_rtb(1, 2, 3, 4, 5, 6))   # [Ixx, Iyy, Izz, Ixy, Iyz, Ixz]
    assert_allclose(I, [[1, 4, 6], [4, 2, 5], [6, 5, 3]])
