"""PWM mapping: current, resolution step, saturation, deadband, rounding symmetry."""

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from controller_target.hal import ParameterError
from controller_target.hal.pwm import (PwmParams, duty_to_current, duty_to_torque,
                                       torque_to_duty)

# Two joints: peak 100 N m through G = -50 with Km = 0.2 N m/A -> I_peak = 100 / (50 0.2) = 10 A;
# peak 20 N m through G = 80 with Km = 0.05 -> I_peak = 20 / 4 = 5 A. 1000 timer counts.
P = PwmParams(peak_torque_nm=np.array([100.0, 20.0]), gear_ratio=np.array([-50.0, 80.0]),
              torque_constant_nm_a=np.array([0.2, 0.05]), counts_per_period=1000)


def test_current_mapping_by_hand():
    assert_allclose(P.peak_current_a, [10.0, 5.0])
    out = torque_to_duty(np.array([25.0, -5.0]), P)
    assert_allclose(out.duty, [0.25, -0.25])
    assert_array_equal(out.counts, [250, -250])
    assert_allclose(out.current_a, [2.5, -1.25])
    # positive duty is positive joint torque, whatever the sign of G
    assert_allclose(duty_to_torque(out.duty, P), [25.0, -5.0])
    assert_allclose(duty_to_current(out.duty, P), out.current_a)


def test_resolution_step_is_one_count():
    assert_allclose(P.torque_resolution_nm, [0.1, 0.02])
    # 0.1 N m = 1 count on joint 1; 0.149 rounds to 1 count, 0.151 to 2; half rounds away from 0
    taus = np.array([0.149, 0.151, 0.05, -0.05, 0.0499])
    counts = [torque_to_duty(np.array([t, 0.0]), P).counts[0] for t in taus]
    assert counts == [1, 2, 1, -1, 0]
    fine = np.linspace(-1.0, 1.0, 4001)
    duties = np.unique([torque_to_duty(np.array([t, 0.0]), P).duty[0] for t in fine])
    assert_allclose(np.diff(duties), 1e-3, rtol=1e-9)


def test_mapping_is_odd():
    taus = np.linspace(-150, 150, 301)
    for t in taus:
        a = torque_to_duty(np.array([t, t / 5]), P)
        b = torque_to_duty(np.array([-t, -t / 5]), P)
        assert_array_equal(a.counts, -b.counts)


def test_saturation_and_flag():
    out = torque_to_duty(np.array([250.0, -20.0]), P)
    assert_allclose(out.duty, [1.0, -1.0])
    assert_array_equal(out.counts, [1000, -1000])
    assert_array_equal(out.saturated, [True, False])  # exactly the peak is not saturation
    assert_allclose(out.current_a, [10.0, -5.0])


def test_deadband_zeroes_small_commands_only():
    p = PwmParams(np.array([100.0]), np.array([1.0]), np.array([1.0]), 1000, deadband=0.02)
    assert torque_to_duty(np.array([1.99]), p).duty[0] == 0.0
    assert torque_to_duty(np.array([-1.99]), p).duty[0] == 0.0
    assert torque_to_duty(np.array([2.0]), p).duty[0] == pytest.approx(0.02)
    assert torque_to_duty(np.array([30.0]), p).duty[0] == pytest.approx(0.3)


def test_non_finite_torque_is_refused():
    with pytest.raises(ParameterError, match=r"tau_nm\[1\] is nan: expected a finite torque"):
        torque_to_duty(np.array([0.0, np.nan]), P)
    with pytest.raises(ParameterError, match=r"tau_nm must have shape \(2,\), got \(3,\)"):
        torque_to_duty(np.zeros(3), P)


@pytest.mark.parametrize("kw,match", [
    ({"counts_per_period": 1}, "counts_per_period = 1: expected a whole number of timer counts"),
    ({"deadband": 1.0}, r"deadband = 1.0: expected a duty magnitude in \[0, 1\)"),
    ({"gear_ratio": np.array([0.0, 1.0])}, r"gear_ratio\[0\] is 0"),
    ({"peak_torque_nm": np.array([0.0, 1.0])}, r"peak_torque_nm\[0\] = 0.0: expected a value > 0"),
])
def test_bad_parameters(kw, match):
    base = dict(peak_torque_nm=np.array([1.0, 1.0]), gear_ratio=np.array([1.0, 1.0]),
                torque_constant_nm_a=np.array([1.0, 1.0]))
    with pytest.raises(ParameterError, match=match):
        PwmParams(**{**base, **kw})


def test_from_config_uses_the_drive_unless_the_actuator_overrides():
    from hil_config.schema import ActuatorConfig, PwmConfig

    class Drive:
        gear_ratio = np.array([-50.0, 80.0])
        peak_torque_nm = np.array([100.0, 20.0])
        torque_constant_nm_a = np.array([0.2, 0.05])

    p = PwmParams.from_config(PwmConfig(), ActuatorConfig(), Drive())
    assert p.counts_per_period == 4000 and p.deadband == 0.0
    assert_allclose(p.peak_current_a, [10.0, 5.0])
    p = PwmParams.from_config(PwmConfig(counts_per_period=100), ActuatorConfig(peak_torque_nm=50.0),
                              Drive())
    assert_allclose(p.peak_torque_nm, [50.0, 50.0])
