"""Friction compensation from the nominal model and its thermal gain table."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.control.friction import (FrictionCompParams, friction_compensation,
                                                thermal_gain)
from controller_target.hal import ParameterError

B = np.array([2.0, 1.0])
TC = np.array([[20.0, -25.0], [5.0, -4.0]])   # [Tc+, Tc-], the dataset's sign on Tc-


def params(**kw):
    return FrictionCompParams(B, TC, **kw)


def test_along_a_move_it_is_the_nominal_friction_at_the_reference_velocity():
    p = params(error_gain_per_s=0.0, smoothing_rad_s=0.005)
    qd_ref = np.array([0.5, -0.2])
    tau = friction_compensation(np.zeros(2), np.zeros(2), qd_ref, np.full(2, 25.0), p)
    assert_allclose(tau, B * qd_ref + np.array([20.0, -4.0]) * np.tanh(np.abs(qd_ref) / 0.005))


def test_in_a_hold_the_error_turns_the_coulomb_term_on_towards_the_reference():
    p = params(error_gain_per_s=5.0, smoothing_rad_s=0.005)
    e = np.array([1e-3, -1e-3])        # q_ref - q: joint 1 must move up, joint 2 down
    tau = friction_compensation(e, np.zeros(2), np.zeros(2), np.full(2, 25.0), p)
    assert_allclose(tau, [20.0 * np.tanh(1.0), -4.0 * np.tanh(1.0)])   # 76 % at v_s / lambda
    assert_allclose(friction_compensation(np.zeros(2), np.zeros(2), np.zeros(2),
                                          np.full(2, 25.0), p), 0.0)
    far = friction_compensation(np.array([0.1, -0.1]), np.zeros(2), np.zeros(2),
                                np.full(2, 25.0), p)
    assert_allclose(far, [20.0, -4.0], rtol=1e-12)   # saturates at the Coulomb level


def test_the_gain_follows_the_temperature_table():
    p = params(temp_points_c=(25.0, 45.0, 85.0), gain_points=(1.0, 0.9, 0.6))
    assert_allclose(thermal_gain(np.array([0.0, 25.0, 35.0, 65.0, 85.0, 120.0]), p),
                    [1.0, 1.0, 0.95, 0.75, 0.6, 0.6])
    qd_ref = np.array([1.0, 1.0])
    cold = friction_compensation(np.zeros(2), np.zeros(2), qd_ref, np.array([25.0, 25.0]), p)
    hot = friction_compensation(np.zeros(2), np.zeros(2), qd_ref, np.array([65.0, 35.0]), p)
    assert_allclose(hot, cold * [0.75, 0.95])


@pytest.mark.parametrize("kw,match", [
    ({"temp_points_c": (25.0, 20.0), "gain_points": (1.0, 0.9)}, "increasing"),
    ({"temp_points_c": (25.0,), "gain_points": (1.0, 0.9)}, "one gain per temperature"),
    ({"gain_points": (-1.0,)}, "gains >= 0"),
    ({"smoothing_rad_s": 0.0}, "velocity > 0"),
    ({"error_gain_per_s": -1.0}, "gain >= 0"),
])
def test_bad_parameters_say_what_is_expected(kw, match):
    with pytest.raises(ParameterError, match=match):
        params(**kw)


def test_the_firmware_applies_the_thermal_gain_of_its_estimate():
    from hil_tests.conftest import lockstep_pair
    from hil_config.schema import from_dict
    cfg = from_dict({"controller": {"friction": {"temp_points_c": [25.0, 85.0],
                                                 "gain_points": [1.0, 0.5]}}})
    fw = lockstep_pair(cfg).firmware
    fw.temp_c = np.full(6, 55.0)
    e = np.full(6, 0.05)
    tau = friction_compensation(e, np.zeros(6), np.zeros(6), fw.temp_c, fw.friction_p)
    tc = np.abs(fw.model.drive.coulomb_joint_nm[:, 0])
    assert_allclose(tau, 0.75 * tc * np.tanh(5.0 * 0.05 / 0.005))
