"""PID with anti-windup: the law by hand, Tt defaults, bounded windup, faster recovery."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.control.pid import (PidParams, default_tracking_time_s, pid_init,
                                           pid_step)
from controller_target.hal import ParameterError

ONE = np.ones(1)
BIG = np.array([1e9])


def params(aw="back_calculation", kp=2.0, ki=4.0, kd=0.0, tt=None):
    return PidParams(kp=np.array([kp]), ki=np.array([ki]), kd=np.array([kd]), anti_windup=aw,
                     tracking_time_s=tt)


def test_unsaturated_law_and_integral_by_hand():
    p = params(kp=10.0, ki=5.0, kd=2.0)
    i = pid_init(1)
    for k in range(1, 101):  # e = 0.2 held for 100 ticks of 1 ms: I = 5 0.2 0.001 k
        i, un, sat = pid_step(i, 0.2 * ONE, -0.5 * ONE, p, 1e-3, BIG, ff_nm=3.0)
        # tau uses the integral before this tick's update
        assert un[0] == pytest.approx(10 * 0.2 + 2 * -0.5 + 5 * 0.2 * 1e-3 * (k - 1) + 3.0)
        assert sat[0] == un[0]
    assert i[0] == pytest.approx(5 * 0.2 * 1e-3 * 100)


def test_default_tracking_time_follows_control_toolbox():
    kp, ki, kd = np.array([2.0, 2.0, 2.0]), np.array([4.0, 4.0, 0.0]), np.array([1.0, 0.0, 1.0])
    assert_allclose(default_tracking_time_s(kp, ki, kd), [math.sqrt(1 / 4), 2 / 4, math.inf])


@pytest.mark.parametrize("aw", ["back_calculation", "conditional"])
def test_windup_is_bounded_under_saturation(aw):
    # Error of 1 held against a limit of 1 N m (the plant does not respond): the integral stays
    # bounded with anti-windup and grows without bound without it.
    lim = np.array([1.0])
    for scheme, bounded in ((aw, True), ("none", False)):
        p, i = params(scheme), pid_init(1)
        for _ in range(20000):
            i, un, sat = pid_step(i, ONE, np.zeros(1), p, 1e-3, lim)
        assert sat[0] == 1.0
        if bounded:
            assert abs(i[0]) < 1.0
        else:
            assert i[0] == pytest.approx(4.0 * 20.0, rel=1e-6)


def test_back_calculation_equilibrium_by_hand():
    # At rest under saturation: Ki e + (sat - unsat)/Tt = 0 -> unsat = sat + Ki e Tt.
    p, i = params("back_calculation", kp=2.0, ki=4.0, tt=0.5), pid_init(1)
    for _ in range(20000):
        i, un, sat = pid_step(i, ONE, np.zeros(1), p, 1e-3, np.array([1.0]))
    assert un[0] == pytest.approx(1.0 + 4.0 * 1.0 * 0.5, rel=1e-6)
    assert i[0] == pytest.approx(1.0 + 2.0 - 2.0, abs=1e-6)  # unsat - Kp e


def test_conditional_freezes_only_when_the_error_pushes_into_saturation():
    p = params("conditional", kp=2.0, ki=4.0)
    i0 = np.array([0.5])
    i, un, _ = pid_step(i0, ONE, np.zeros(1), p, 1e-3, np.array([1.0]))  # unsat 2.5 > 1, e > 0
    assert i[0] == 0.5
    i, un, _ = pid_step(i0, -ONE, np.zeros(1), p, 1e-3, np.array([1.0]), ff_nm=5.0)
    # unsat = -2 + 0.5 + 5 = 3.5 > 1 but e < 0 drives it out: integrate
    assert i[0] == pytest.approx(0.5 - 4.0 * 1e-3)


def simulate_first_order_plant(aw, t_s=10.0, dt=1e-3):
    """x' = (u - x) / 1 s, u = sat(PID), limit 1.2, step to r = 1 (needs u = 1: near the limit)."""
    p, i, x = params(aw), pid_init(1), 0.0
    xs = np.empty(int(t_s / dt))
    for k in range(xs.size):
        i, _, sat = pid_step(i, np.array([1.0 - x]), np.zeros(1), p, dt, np.array([1.2]))
        x += dt * (sat[0] - x)
        xs[k] = x
    outside = np.flatnonzero(np.abs(xs - 1.0) > 0.02)
    settle_s = (outside[-1] + 1) * dt if outside.size else 0.0
    return xs.max() - 1.0, settle_s


def test_anti_windup_recovers_faster_than_none_on_a_saturated_plant():
    over_none, settle_none = simulate_first_order_plant("none")
    over_bc, settle_bc = simulate_first_order_plant("back_calculation")
    over_ci, settle_ci = simulate_first_order_plant("conditional")
    assert over_none > 0.15 and settle_none > 5.0  # 18 % overshoot, 5.3 s to +-2 %
    for over, settle in ((over_bc, settle_bc), (over_ci, settle_ci)):
        assert over < over_none / 3
        assert settle < 0.6 * settle_none


def test_bad_parameters():
    with pytest.raises(ParameterError, match="anti_windup = 'clamp': expected one of"):
        params("clamp")
    with pytest.raises(ParameterError, match=r"ki\[0\] = -1.0: expected a value >= 0"):
        params(ki=-1.0)
    with pytest.raises(ParameterError, match="dt_s = 0.0"):
        pid_step(pid_init(1), ONE, ONE, params(), 0.0, ONE)


def test_from_config_uses_defaults_for_unset_gains():
    from hil_config.schema import ControllerConfig

    p = PidParams.from_config(ControllerConfig(ki=2.0, anti_windup="conditional"), 2,
                              kp_default=(10.0, 20.0), kd_default=(1.0, 2.0))
    assert_allclose(p.kp, [10, 20])
    assert_allclose(p.ki, [2, 2])
    assert p.anti_windup == "conditional"
