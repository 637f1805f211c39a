"""PD + gravity: the law by hand, and steady states on the PUMA560 against the fixed point."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.control.pd import PUMA560_KD, PUMA560_KP, pd_gravity
from controller_target.hal.encoder import EncoderParams, EncoderReader, counter_value

KP = np.array(PUMA560_KP)
# The steady state does not depend on Kd; three times the seed's Kd settles in a few seconds.
KD = 3.0 * np.array(PUMA560_KD)
Q_REF = np.array([0.2, 0.6, -1.2, 0.3, 0.5, 0.1])


def test_law_by_hand():
    tau = pd_gravity(q_rad=np.array([0.1, -0.2]), qd_rad_s=np.array([0.5, 0.0]),
                     q_ref_rad=np.array([0.3, -0.2]), qd_ref_rad_s=np.array([0.0, 1.0]),
                     kp=np.array([100.0, 50.0]), kd=np.array([10.0, 4.0]),
                     g_nm=np.array([3.0, -7.0]))
    # 100 (0.2) + 10 (-0.5) + 3 = 18;  50 (0) + 4 (1) - 7 = -3
    assert_allclose(tau, [18.0, -3.0])


def test_seed_gains():
    assert PUMA560_KP == (100.0, 150.0, 80.0, 40.0, 30.0, 20.0)
    assert PUMA560_KD == (10.0, 12.0, 8.0, 5.0, 4.0, 3.0)


def settle(plant, law_g, rigid_arm, t_s=6.0, dt=1e-3, encoder=None):
    q, qd = Q_REF.copy(), np.zeros(6)
    reader = EncoderReader(encoder) if encoder is not None else None
    for _ in range(int(t_s / dt)):
        qm = reader.read(counter_value(q, encoder)) if reader else q
        tau = pd_gravity(qm, qd, Q_REF, np.zeros(6), KP, KD, law_g(qm))
        q, qd = rigid_arm(plant, q, qd, tau, dt)
    return q, qd


def fixed_point(plant, g_law):
    """Solve Kp (q_ref - q) + g_law(q) = g_true(q) for q by iteration."""
    q = Q_REF.copy()
    for _ in range(200):
        q = Q_REF - (plant.gravload(q) - g_law(q)) / KP
    return q


def test_without_gravity_compensation_the_arm_settles_at_the_fixed_point(puma, rigid_arm):
    zero = lambda q: np.zeros(6)  # noqa: E731
    q, qd = settle(puma, zero, rigid_arm)
    q_star = fixed_point(puma, zero)
    assert np.abs(q_star - Q_REF).max() > 0.05  # a visible sag (joint 2: 0.28 rad)
    assert_allclose(q, q_star, atol=1e-6)
    assert np.abs(qd).max() < 1e-3


def test_with_exact_compensation_the_error_is_at_the_encoder_resolution(puma, rigid_arm):
    enc = EncoderParams(puma.drive.gear_ratio, puma.drive.encoder_lines, 12345)
    q, _ = settle(puma, puma.gravload, rigid_arm, encoder=enc)
    err = np.abs(q - Q_REF)
    assert (err < enc.resolution_rad).all(), (err / enc.resolution_rad)


def test_a_15_percent_heavier_link_3_in_the_nominal_model_shows_up_as_predicted(puma, rigid_arm):
    nominal = puma.nominal(link_mass_scale=[1, 1, 1.15, 1, 1, 1])
    q, _ = settle(puma, nominal.gravload, rigid_arm)
    q_star = fixed_point(puma, nominal.gravload)
    assert np.abs(q_star - Q_REF).max() > 1e-3
    assert_allclose(q, q_star, atol=1e-6)


def test_the_hold_fixed_point_of_a_pendulum_against_newtons_method():
    # one joint, g(q) = m g l sin(q) = 30 sin(q) N m, Kp = 100: Kp e = 30 sin(q_ref - e)
    from controller_target.control.pd import hold_fixed_point
    g = lambda q: 30.0 * np.sin(q)  # noqa: E731
    q_ref = np.array([1.0])
    e = hold_fixed_point(q_ref, 100.0, g)
    x = 0.0
    for _ in range(50):   # Newton on f(x) = 100 x - 30 sin(1 - x)
        x -= (100 * x - 30 * np.sin(1 - x)) / (100 + 30 * np.cos(1 - x))
    assert e[0] == pytest.approx(x, abs=1e-12) and x > 0.2
    assert abs(hold_fixed_point(q_ref, 100.0, g, g)[0]) < 1e-12     # exact compensation
    # an error-driven compensation c(e) = 20 tanh(e / 1e-3) on top: 100 e + c(e) = g
    c = lambda e: 20.0 * np.tanh(e / 1e-3)  # noqa: E731
    e2 = hold_fixed_point(q_ref, 100.0, g, comp=c)[0]
    assert 100 * e2 + c(e2) == pytest.approx(30 * np.sin(1 - e2), abs=1e-9)
    assert e2 < x
