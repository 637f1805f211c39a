"""The PUMA560 dataset: published gravity torque, poses, limits, sources and assumptions."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from robot_model import puma560 as P


def test_published_gravity_torque_at_qn(puma):
    """Corke & Armstrong-Helouvry data: g(qn) is about [0, 31.6, 6.04, 0, 0.028, 0] N m."""
    g = puma.gravload(puma.pose("qn"))
    # each published figure to its last digit (half a unit of it), the zeros exactly
    published = np.array([0, 31.6, 6.04, 0, 0.028, 0])
    half_digit = np.array([1e-9, 0.05, 0.005, 1e-9, 0.0005, 1e-9])
    assert (np.abs(g - published) <= half_digit).all(), g


def test_dh_table_and_pedestal():
    assert P.LINKS[0].d_m == pytest.approx(0.67183)          # 26.45 in incl. the pedestal
    assert [L.a_m for L in P.LINKS] == [0, 0.4318, 0.0203, 0, 0, 0]
    assert [L.d_m for L in P.LINKS][1:] == [0, 0.15005, 0.4318, 0, 0]
    assert sum(L.mass_kg for L in P.LINKS) == pytest.approx(0 + 17.4 + 4.8 + 0.82 + 0.34 + 0.09)


def test_poses_and_limits(puma):
    assert_allclose(P.POSES["qs"], [0, 0, -np.pi / 2, 0, 0, 0])
    assert_allclose(P.POSES["qr"], [0, np.pi / 2, -np.pi / 2, 0, 0, 0])
    assert_allclose(np.rad2deg(puma.qlim_rad),
                    [[-160, 160], [-45, 225], [-225, 45], [-110, 170], [-100, 100], [-266, 266]])


def test_qs_stretches_the_arm_along_x(puma):
    """By hand: x = a2 + d4, y = -d3 (shoulder offset), z = d1 - a3, tool axis along +x."""
    T = puma.fkine(puma.pose("qs"))
    assert_allclose(T[:3, 3], [0.4318 + 0.4318, -0.15005, P.LINKS[0].d_m - 0.0203], atol=1e-12)
    assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)


def test_assumptions_are_marked(puma):
    drive = puma.drive
    assert_allclose(drive.peak_torque_nm, [97.6, 186.4, 89.4, 24.2, 20.1, 21.3])
    assert_allclose(drive.encoder_lines, 250)
    assumed = [n for n in drive.notes if "ASSUMED" in n]
    assert len(assumed) == 4 and any("Corke 1996" in n for n in assumed)
    assert puma.notes == drive.notes
