"""Plant core against analytic cases: free fall, pendulum period, energy, end stops, drives."""

import dataclasses
import math

import numpy as np
import pytest

from hil_config.schema import from_dict
from robot_model import RobotModel
from plant_server.core import Plant, PlantParams
from plant_server.stops import StopParams

from hil_tests.plant_server import pendulum as P


def make_plant(model, **plant_cfg):
    plant_cfg.setdefault("brake_on_disable", False)  # let the arm move with the drives off
    cfg = from_dict({"plant": plant_cfg})
    return Plant(model, PlantParams.from_config(cfg, model))


@pytest.fixture
def pend(tmp_path):
    return RobotModel.from_urdf(P.write(tmp_path))


def run_until(plant, cond, dt=1e-3, t_max=5.0, duty=None):
    duty = np.zeros(plant.n) if duty is None else duty
    prev = plant.state
    while plant.t_s < t_max:
        s = plant.step(duty, dt)
        if cond(prev, s):
            return prev, s
        prev = s
    raise AssertionError("condition not reached")


def test_free_fall_from_horizontal_reaches_the_bottom_at_the_energy_speed(pend):
    plant = make_plant(pend, friction="none", physics_rate_hz=20000)
    plant.reset([0.0])
    a, b = run_until(plant, lambda a, b: b.q_rad[0] >= math.pi / 2, dt=1e-4)
    # interpolate the speed at the crossing
    f = (math.pi / 2 - a.q_rad[0]) / (b.q_rad[0] - a.q_rad[0])
    w = a.qd_rad_s[0] + f * (b.qd_rad_s[0] - a.qd_rad_s[0])
    assert w == pytest.approx(P.speed_at_bottom_from_horizontal(), rel=2e-4)


def test_initial_angular_acceleration_is_m_g_l_over_i(pend):
    plant = make_plant(pend, friction="none", physics_rate_hz=20000)
    plant.reset([0.0])
    s = plant.step(np.zeros(1), 1e-3)
    alpha = P.M_KG * P.G * P.L_M / P.I_PIVOT
    # semi-implicit Euler with N substeps of h under a constant acceleration:
    # q_N = alpha h^2 N (N + 1) / 2 (-> alpha t^2 / 2 as h -> 0)
    n, h = 20, 1e-3 / 20
    assert s.q_rad[0] == pytest.approx(alpha * h * h * n * (n + 1) / 2, rel=1e-6)
    assert s.qd_rad_s[0] == pytest.approx(alpha * 1e-3, rel=1e-6)


@pytest.mark.parametrize("amplitude", [0.05, 1.0])
def test_pendulum_period_matches_the_exact_formula(pend, amplitude):
    plant = make_plant(pend, friction="none", physics_rate_hz=5000)
    bottom = math.pi / 2
    plant.reset([bottom - amplitude])
    crossings = []
    prev = plant.state
    while len(crossings) < 3 and plant.t_s < 10:
        s = plant.step(np.zeros(1), 1e-3)
        x0, x1 = prev.q_rad[0] - bottom, s.q_rad[0] - bottom
        if x0 < 0 <= x1:  # upward crossing of the bottom
            crossings.append(prev.t_s + (s.t_s - prev.t_s) * (-x0) / (x1 - x0))
        prev = s
    measured = (crossings[2] - crossings[0]) / 2
    assert measured == pytest.approx(P.period(amplitude), rel=1e-3)


def _puma_free(integrator, seconds):
    m = RobotModel.puma560(armature=True)
    params = PlantParams.from_config(from_dict({"plant": {"friction": "none", "integrator": integrator}}), m)
    params = dataclasses.replace(params, stops=StopParams(np.full(6, -1e9), np.full(6, 1e9)))
    plant = Plant(m, params)
    plant.reset(m.pose("qn"))
    e0 = plant.energy_j()
    worst = 0.0
    for k in range(int(seconds * 1000)):
        plant.step(np.zeros(6), 1e-3)
        if k % 20 == 0:
            worst = max(worst, abs(plant.energy_j() - e0))
    return worst, plant


def test_energy_of_unforced_frictionless_puma_stays_bounded_over_10_s():
    # semi-implicit Euler at 5 kHz: the energy oscillates by ~0.04 J (measured, see
    # docs/benchmarks.md) while the arm swings through ~20 J of kinetic energy; no drift.
    worst, plant = _puma_free("semi_implicit_euler", 10.0)
    assert worst < 0.1
    assert np.isfinite(plant.state.q_rad).all()


def test_rk4_conserves_energy_to_round_off():
    worst, _ = _puma_free("rk4", 1.0)
    assert worst < 1e-8


def test_end_stop_holds_a_link_pushed_into_it(tmp_path):
    model = RobotModel.from_urdf(P.write(tmp_path, lower=-0.5, upper=0.5))
    plant = make_plant(model, friction="none")
    plant.reset([0.0])
    for _ in range(3000):
        s = plant.step(np.zeros(1), 1e-3)
    k = 2.0e4
    tau_g = P.M_KG * P.G * P.L_M * math.cos(0.5)
    assert s.q_rad[0] == pytest.approx(0.5 + tau_g / k, abs=1e-5)
    assert abs(s.qd_rad_s[0]) < 1e-6


def test_fast_impact_does_not_tunnel_through_the_stop(tmp_path):
    model = RobotModel.from_urdf(P.write(tmp_path, lower=-0.5, upper=0.5))
    plant = make_plant(model, friction="none")
    plant.reset([0.0], qd0=[60.0])
    peak = 0.0
    for _ in range(300):
        s = plant.step(np.zeros(1), 1e-3)
        peak = max(peak, s.q_rad[0])
        assert np.isfinite(s.q_rad).all()
    omega = math.sqrt(2.0e4 / P.I_PIVOT)
    assert 0.5 < peak < 0.5 + 1.5 * 60.0 / omega
    assert s.q_rad[0] < 0.6


def test_reported_torque_is_the_saturated_actuator_torque(tmp_path):
    model = RobotModel.from_urdf(P.write(tmp_path, effort=20.0))
    plant = make_plant(model, friction="none")
    plant.reset([math.pi / 2])
    plant.set_drives(True)
    s = plant.step(np.array([1.0]), 1e-3)
    assert s.tau_nm[0] == pytest.approx(20.0)
    s = plant.step(np.array([-0.25]), 1e-3)
    assert s.tau_nm[0] == pytest.approx(-5.0)
    plant.set_drives(False)
    s = plant.step(np.array([1.0]), 1e-3)
    assert s.tau_nm[0] == 0.0


def test_latency_switch_applies_the_new_duty_after_the_given_substeps(tmp_path):
    model = RobotModel.from_urdf(P.write(tmp_path, effort=20.0))
    plant = make_plant(model, friction="none")
    plant.reset([math.pi / 2])
    plant.set_drives(True)
    plant.step(np.array([0.0]), 1e-3)
    s = plant.step(np.array([1.0]), 1e-3, switch_substeps=1)  # 1 of 5 substeps at the old duty
    assert s.tau_nm[0] == pytest.approx(20.0 * 4 / 5)


def test_electrical_lag_is_first_order(tmp_path):
    model = RobotModel.from_urdf(P.write(tmp_path, effort=20.0))
    cfg = from_dict({"plant": {"friction": "none", "actuator": {"electrical_lag_s": 0.002}}})
    plant = Plant(model, PlantParams.from_config(cfg, model))
    plant.reset([math.pi / 2])
    plant.set_drives(True)
    for _ in range(2):
        s = plant.step(np.array([1.0]), 1e-3)
    i_peak = plant.actuator.p.peak_current_a[0]
    assert s.current_a[0] == pytest.approx(i_peak * (1 - math.exp(-1.0)), rel=1e-9)


def test_viscous_coulomb_friction_resists_motion(tmp_path):
    model = RobotModel.from_urdf(P.write(tmp_path, damping=0.5, friction=2.0))
    plant = make_plant(model)
    plant.reset([math.pi / 2], qd0=[3.0])
    s = plant.step(np.zeros(1), 1e-3)
    assert s.friction_nm[0] == pytest.approx(0.5 * 3.0 + 2.0, rel=1e-3)
    plant.reset([math.pi / 2], qd0=[-3.0])
    s = plant.step(np.zeros(1), 1e-3)
    assert s.friction_nm[0] == pytest.approx(-(0.5 * 3.0 + 2.0), rel=1e-3)


def test_lugre_sticks_below_breakaway_and_slides_above(tmp_path):
    # horizontal rest at the bottom; a constant torque below Fs only deflects the bristles
    model = RobotModel.from_urdf(P.write(tmp_path, effort=10.0, friction=2.0))
    plant = make_plant(model, friction="lugre")
    plant.reset([math.pi / 2])
    plant.set_drives(True)
    for _ in range(1000):
        s = plant.step(np.array([0.15]), 1e-3)  # 1.5 N m < Fc = 2 N m
    assert abs(s.q_rad[0] - math.pi / 2) < 1e-3
    assert abs(s.qd_rad_s[0]) < 1e-3
    for _ in range(500):
        s = plant.step(np.array([0.5]), 1e-3)  # 5 N m > Fs = 2.6 N m
    assert s.qd_rad_s[0] > 0.5


def test_brakes_hold_the_arm_when_drives_are_disabled():
    m = RobotModel.puma560()
    plant = make_plant(m, brake_on_disable=True)
    plant.reset(m.pose("qs"))
    for _ in range(200):
        s = plant.step(np.zeros(6), 1e-3)
    np.testing.assert_array_equal(s.q_rad, m.pose("qs"))
    assert s.braked


def test_same_seed_same_bytes():
    m = RobotModel.puma560()

    def roll(seed):
        plant = make_plant(m, q_noise_std_rad=1e-4)
        plant.reset(m.pose("qs"), seed=seed)
        plant.set_drives(True)
        out = []
        for k in range(200):
            duty = np.full(6, 0.05 * math.sin(k / 20))
            s = plant.step(duty, 1e-3, switch_substeps=1)
            out.append(np.concatenate((s.q_meas_rad, s.tau_nm, s.qd_rad_s)).tobytes())
        return out

    a, b = roll(7), roll(7)
    assert a == b
    assert roll(8) != a


def test_noise_has_the_configured_spread():
    m = RobotModel.puma560()
    plant = make_plant(m, q_noise_std_rad=1e-3, brake_on_disable=True)
    plant.reset(m.pose("qs"), seed=3)
    errs = [plant.step(np.zeros(6), 1e-3).q_meas_rad - m.pose("qs") for _ in range(2000)]
    assert np.std(errs) == pytest.approx(1e-3, rel=0.05)


def test_thermal_model_is_first_order_towards_i2_r_rth():
    m = RobotModel.puma560()
    plant = make_plant(m, physics_rate_hz=400)  # coarse physics: this test is about heat
    plant.reset(m.pose("qs"))
    plant.set_drives(True)
    duty = m.gravload(m.pose("qs")) / m.drive.peak_torque_nm
    for _ in range(200):
        s = plant.step(duty, 0.25)  # 50 s
    th = plant.p.thermal
    steady = th.ambient_c + s.current_a ** 2 * th.resistance_ohm * th.thermal_resistance_k_w
    expected = steady + (th.ambient_c - steady) * np.exp(-50.0 / th.time_constant_s)
    np.testing.assert_allclose(s.temperature_c, expected, rtol=1e-6)
