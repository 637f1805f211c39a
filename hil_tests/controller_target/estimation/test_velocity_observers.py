"""Velocity observers against a quantised ramp of known velocity (the analytic truth)."""

import math

import numpy as np
import pytest

from controller_target.control.smith import NominalDynamics
from controller_target.estimation.velocity_observers import ObserverParams, VelocityObserver
from controller_target.hal import ParameterError
from controller_target.hal.velocity import VelocityParams, velocity_init, velocity_step

DT = 1e-3
RES = 1e-4   # rad per count, the PUMA560's joint 1


class FreeMass:
    n = 1

    class drive:  # noqa: N801
        viscous_joint_nms_rad = np.zeros(1)
        coulomb_joint_nm = np.zeros((1, 2))

    def accel(self, q, qd, tau):
        return tau / 2.0


def observe(kind, v_true, ticks=600, **kw):
    obs = VelocityObserver(NominalDynamics.from_model(FreeMass(), 0.005),
                           ObserverParams(kind, **kw), np.array([RES]))
    obs.reset(np.zeros(1))
    out = []
    for k in range(1, ticks):
        q = np.floor(np.array([v_true(k * DT)]) / RES) * RES   # the encoder's count
        out.append(obs.step(q, np.zeros(1), DT)[0])
    return np.array(out), obs


def ramp(v, t_acc=0.4):
    """q(t) of a joint that accelerates uniformly to v in t_acc (3.75 rad/s^2 for 1.5 rad/s,
    inside the SMO's injection bound w phi = 5 rad/s^2), then cruises."""
    return lambda t: v * t * t / (2 * t_acc) if t < t_acc else v * (t - t_acc / 2)


@pytest.mark.parametrize("kind", ["ekf", "smo", "switched"])
@pytest.mark.parametrize("v", [0.03, 1.5])   # low and high speed, rad/s
def test_each_observer_converges_to_a_constant_velocity_below_the_quantisation_ripple(kind, v):
    q_true = ramp(v)
    est, _ = observe(kind, q_true, ticks=900)
    settled = est[600:]
    # the filtered difference ripples by about a count per tick around v
    vel = velocity_init(np.zeros(1))
    diff = []
    for k in range(1, 900):
        vel, d = velocity_step(vel, np.floor(np.array([q_true(k * DT)]) / RES) * RES,
                               VelocityParams(150.0), DT)
        diff.append(d[0])
    ripple_diff = np.ptp(diff[600:])
    assert abs(settled.mean() - v) < 0.01 * max(v, 0.1)
    assert np.ptp(settled) < 0.5 * ripple_diff, (np.ptp(settled), ripple_diff)


def test_the_boundary_layer_bounds_the_smo_chatter():
    p = dict(smo_bandwidth_hz=40.0, smo_boundary_rad_s=0.02)
    q_true = ramp(0.8)
    est, _ = observe("smo", lambda t: q_true(t) + 0.005 * math.sin(20 * t), ticks=900, **p)
    w = 2 * math.pi * 40.0
    # the model of a free mass with tau = 0 keeps qd: every change is the bounded injection
    assert np.abs(np.diff(est)).max() <= DT * w * 0.02 + 1e-12
    assert abs(est[-1] - (0.8 + 0.1 * math.cos(20 * 0.899))) < 0.02   # 2 rad/s^2 < w phi


def test_the_switch_uses_the_ekf_slow_and_the_smo_fast_with_hysteresis():
    obs = VelocityObserver(NominalDynamics.from_model(FreeMass(), 0.005),
                           ObserverParams("switched", switch_speed_rad_s=0.5,
                                          switch_hysteresis_rad_s=0.1), np.array([RES]))
    obs.reset(np.zeros(1))
    q, used = 0.0, []
    speeds = np.concatenate((np.linspace(0, 1.0, 800), np.linspace(1.0, 0, 800)))
    for v in speeds:
        q += v * DT
        obs.step(np.array([q]), np.zeros(1), DT)
        used.append(bool(obs.use_smo[0]))
    used = np.array(used)
    up = np.flatnonzero(used)[0]
    down = np.flatnonzero(~used[up:])[0] + up
    assert 0.6 <= speeds[up] <= 0.63            # leaves the EKF above 0.5 + 0.1
    assert 0.37 <= speeds[down] <= 0.4           # returns below 0.5 - 0.1
    assert used[up:down].all()


def test_bad_observer_parameters_are_refused():
    with pytest.raises(ParameterError, match="expected one of 'difference'"):
        ObserverParams("kalman")
    with pytest.raises(ParameterError, match="switch_hysteresis_rad_s"):
        ObserverParams("switched", switch_speed_rad_s=0.5, switch_hysteresis_rad_s=0.5)


@pytest.mark.parametrize("kind", ["ekf", "smo", "switched"])
def test_a_step_without_the_measurement_is_the_model_alone(kind):
    """``measure=False`` (the firmware's hold over a stall): the estimate follows the
    nominal model, a free mass of 2 kg m^2 pushed by 1 N m (qd grows by dt / 2 per sample),
    whatever the measurement says; the measured samples after it correct it again."""
    _, obs = observe(kind, lambda t: 0.0, ticks=50)   # at rest, converged
    v0 = obs.step(np.zeros(1), np.zeros(1), DT)[0]
    got = [obs.step(np.array([5.0]), np.ones(1), DT, measure=False)[0] for _ in range(2)]
    assert got == pytest.approx([v0 + 0.5 * DT, v0 + 1.0 * DT], abs=1e-12)
    # the 5 rad jump measured: the correction is more than the model's own 0.5 mrad/s (the
    # SMO's is bounded by w phi dt, 5 mrad/s)
    assert obs.step(np.array([5.0]), np.ones(1), DT)[0] > got[-1] + 0.004
