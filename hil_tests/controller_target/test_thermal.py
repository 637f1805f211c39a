"""Thermal estimate: steady state, time constant, exactness of the update, derating curve."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.hal import ParameterError
from controller_target.thermal import (ThermalEstimateParams, derating_factor, steady_temperature_c,
                                       thermal_init, thermal_step)

# Motor 1: R = 1.6 ohm, R_th = 2 K/W, tau = 30 s; motor 2: 3.9 ohm, 4 K/W, 20 s.
P = ThermalEstimateParams(resistance_ohm=np.array([1.6, 3.9]), thermal_resistance_k_w=np.array([2.0, 4.0]),
                  time_constant_s=np.array([30.0, 20.0]), ambient_c=25.0, temp_warn_c=80.0,
                  temp_limit_c=110.0)


def test_steady_state_is_ambient_plus_i2_r_rth():
    i = np.array([3.0, 1.5])
    # 25 + 9 1.6 2 = 53.8; 25 + 2.25 3.9 4 = 60.1
    assert_allclose(steady_temperature_c(i, P), [53.8, 60.1])
    t = thermal_init(P)
    for _ in range(4000):  # 400 s = 13 and 20 time constants
        t = thermal_step(t, i, P, 0.1)
    assert_allclose(t, [53.8, 60.1], rtol=1e-5)


def test_one_time_constant_covers_63_percent():
    i = np.array([3.0, 1.5])
    t = thermal_init(P)
    for _ in range(30000):  # 30 s at 1 kHz: one time constant of motor 1, 1.5 of motor 2
        t = thermal_step(t, i, P, 1e-3)
    rise = np.array([53.8 - 25.0, 60.1 - 25.0])
    assert_allclose(t - 25.0, rise * (1 - np.exp(-np.array([30.0 / 30.0, 30.0 / 20.0]))),
                    rtol=1e-9)
    assert (t[0] - 25.0) / rise[0] == pytest.approx(1 - math.exp(-1))


def test_update_is_exact_for_any_step():
    i = np.array([2.0, 2.0])
    one = thermal_step(thermal_init(P), i, P, 10.0)
    many = thermal_init(P)
    for _ in range(1000):
        many = thermal_step(many, i, P, 0.01)
    assert_allclose(one, many, rtol=1e-12)


def test_cooling_without_current():
    t = thermal_step(np.array([105.0, 90.0]), np.zeros(2), P, 30.0)
    assert_allclose(t, [25 + 80 * math.exp(-1), 25 + 65 * math.exp(-1.5)])


def test_derating_curve():
    t = np.array([25.0, 80.0, 87.5, 95.0, 109.0, 110.0, 130.0])
    p = ThermalEstimateParams(np.ones(7), np.ones(7), np.ones(7))
    assert_allclose(derating_factor(t, p), [1.0, 1.0, 0.75, 0.5, 1 / 30, 0.0, 0.0])


def test_bad_parameters():
    with pytest.raises(ParameterError, match="temp_warn_c < temp_limit_c"):
        ThermalEstimateParams(np.ones(1), np.ones(1), np.ones(1), temp_warn_c=120.0, temp_limit_c=110.0)
    with pytest.raises(ParameterError, match=r"time_constant_s\[0\] = 0.0: expected a value > 0"):
        ThermalEstimateParams(np.ones(1), np.ones(1), np.zeros(1))


def test_from_config_takes_the_drive_defaults(puma):
    from hil_config.schema import SafetyConfig, ThermalConfig

    p = ThermalEstimateParams.from_config(ThermalConfig(), SafetyConfig(), puma.drive)
    assert_allclose(p.resistance_ohm, puma.drive.winding_resistance_ohm)
    assert (p.ambient_c, p.temp_warn_c, p.temp_limit_c) == (25.0, 80.0, 110.0)
    p = ThermalEstimateParams.from_config(ThermalConfig(time_constant_s=5.0), SafetyConfig(), puma.drive)
    assert_allclose(p.time_constant_s, 5.0)
