"""Velocity estimate: alpha by hand, step response, ramp slope and lag, cutoff behaviour."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.hal import ParameterError
from controller_target.hal.velocity import VelocityParams, lag_s, velocity_init, velocity_step

T = 1e-3


def run(q_of_t, params, n_ticks, dt=T):
    st = velocity_init(np.atleast_1d(q_of_t(0.0)))
    out = []
    for k in range(1, n_ticks + 1):
        st, v = velocity_step(st, np.atleast_1d(q_of_t(k * dt)), params, dt)
        out.append(v.copy())
    return np.array(out)


def test_alpha_by_hand():
    p = VelocityParams(150.0)
    assert p.alpha(T) == pytest.approx(1 - math.exp(-2 * math.pi * 150 * 1e-3))
    assert p.alpha(T) == pytest.approx(0.61034, abs=1e-5)


def test_step_response_of_the_filter_matches_alpha():
    # A position ramp starting at t = 0 is a velocity step of 2 rad/s: v_k = 2 (1 - (1-a)^k).
    p = VelocityParams(50.0)
    a = p.alpha(T)
    v = run(lambda t: 2.0 * t, p, 20)[:, 0]
    k = np.arange(1, 21)
    assert_allclose(v, 2.0 * (1 - (1 - a) ** k), rtol=1e-12)


def test_constant_velocity_is_exact_after_settling():
    v = run(lambda t: 0.3 - 1.5 * t, VelocityParams(150.0), 100)
    assert_allclose(v[-1], [-1.5], rtol=1e-9)


def test_velocity_ramp_lags_by_the_documented_time():
    # q = a t^2 / 2: the estimate settles to a (t - lag) with lag = T/2 + T (1 - alpha)/alpha.
    p, acc = VelocityParams(150.0), 4.0
    v = run(lambda t: 0.5 * acc * t * t, p, 200)[:, 0]
    t = np.arange(1, 201) * T
    assert lag_s(p, T) == pytest.approx(1.1384e-3, rel=1e-3)
    assert_allclose(v[-50:], acc * (t[-50:] - lag_s(p, T)), rtol=1e-9)


def test_cutoff_behaviour_passes_low_and_attenuates_high_frequencies():
    p = VelocityParams(20.0)

    def gain(f_hz):
        w = 2 * math.pi * f_hz
        v = run(lambda t: math.sin(w * t) / w, p, 2000)[1000:, 0]  # true velocity amplitude 1
        return v.max()

    assert gain(1.0) == pytest.approx(1.0, abs=0.01)
    assert gain(20.0) == pytest.approx(1 / math.sqrt(2), abs=0.06)  # -3 dB near the cutoff
    assert gain(200.0) < 0.2


def test_bad_cutoff_and_period():
    with pytest.raises(ParameterError, match="cutoff_hz = 0.0: expected a finite frequency > 0"):
        VelocityParams(0.0)
    with pytest.raises(ParameterError, match="dt_s = 0.0: expected a period > 0"):
        velocity_step(velocity_init([0.0]), np.zeros(1), VelocityParams(10.0), 0.0)
