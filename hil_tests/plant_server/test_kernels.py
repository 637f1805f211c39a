"""The compiled plant (plant_server.kernels) computes what the numpy code computed, bit for bit.

Each per-joint kernel against the numpy expression it replaced, on random and edge inputs
(signed zeros, values at the limits, NaN); then the whole compiled plant against its numpy
path (the one RK4 and LuGre run on) on the general path: electrical lag, brakes, end stops.
The fast path is held to the committed reference traces (hil_tests/test_reference_traces.py).
"""

import numpy as np
import pytest

from hil_config.schema import from_dict
from plant_server import kernels as K
from plant_server.actuator import Actuator, ActuatorParams
from plant_server.core import Plant, PlantParams
from plant_server.friction import Friction, FrictionParams
from plant_server.stops import StopParams, stop_torque
from robot_model import RobotModel

N = 6
rng = np.random.default_rng(16)


def same_bits(a, b) -> bool:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and bool((a.view(np.uint64) == b.view(np.uint64)).all())


def samples(rows: int, scale: float) -> np.ndarray:
    """(rows, N) random values with signed zeros and a few exact repeats mixed in."""
    x = rng.normal(0.0, scale, (rows, N)) * rng.choice([1e-6, 1e-2, 1.0, 10.0], (rows, N))
    x[rng.random((rows, N)) < 0.05] = 0.0
    x[rng.random((rows, N)) < 0.05] = -0.0
    return x


def test_the_current_command_is_np_clip_bit_for_bit():
    peak = np.array([97.6, 186.4, 89.4, 24.2, 20.1, 21.3])
    km, g = np.full(N, 0.2), np.array([62.6, 107.8, 53.7, 76.0, 71.9, 76.7])
    lim = peak / (g * km) * np.array([1.0, 0.5, 2.0, 0.9, 1.0, 0.0])   # one limit 0
    act = Actuator(ActuatorParams(peak, km, g, lim))
    i_peak, i_lim = act._i_peak, act._i_lim
    duties = np.vstack([samples(2000, 1.0), np.full(N, 1.0), np.full(N, -1.0),
                        i_lim / i_peak, -i_lim / i_peak, np.full(N, np.nan)])
    for duty in duties:
        act.command(duty, True)
        assert same_bits(act._i_cmd, np.clip(duty * i_peak, -i_lim, i_lim)), duty


def test_the_electrical_lag_and_the_torque_are_the_numpy_formulas():
    p = ActuatorParams(np.full(N, 50.0), np.full(N, 0.2), np.full(N, 60.0), np.full(N, 10.0),
                       electrical_lag_s=3e-4)
    act = Actuator(p)
    current = np.zeros(N)
    for duty in samples(500, 1.0):
        act.command(duty, True)
        i_cmd = act._i_cmd.copy()
        tau = act.torque(2e-4)
        current = i_cmd + (current - i_cmd) * np.exp(-2e-4 / 3e-4)   # the former numpy code
        assert same_bits(act.current_a, current)
        assert same_bits(tau, current * act._nm_per_a)


def test_viscous_coulomb_friction_is_the_numpy_formula_bit_for_bit():
    p = FrictionParams("viscous_coulomb", rng.uniform(0, 10, N), rng.uniform(0, 5, N),
                       rng.uniform(0, 5, N), smoothing_rad_s=0.005)
    fr = Friction(p)
    for v in np.vstack([samples(3000, 0.5), np.full(N, np.nan)]):
        level = np.where(v >= 0.0, p.coulomb_pos_nm, p.coulomb_neg_nm)
        expected = p.viscous_nms_rad * v + level * np.tanh(v * (1.0 / p.smoothing_rad_s))
        assert same_bits(fr.torque(v, 2e-4), expected), v


@pytest.mark.parametrize("stiffness", [2.0e4, np.linspace(1e3, 2e4, N)])
def test_the_stop_torque_is_the_numpy_formula_bit_for_bit(stiffness):
    p = StopParams(np.full(N, -1.0), np.full(N, 1.0), stiffness, np.linspace(10.0, 400.0, N))
    for q, v in zip(samples(3000, 1.0) * 1.2, samples(3000, 2.0)):
        over, under = q - p.q_max_rad, q - p.q_min_rad
        got = stop_torque(q, v, p)
        if over.max() <= 0.0 and under.min() >= 0.0:
            assert got is None
            continue
        k = np.where(over > 0.0, over, np.where(under < 0.0, under, 0.0))
        vin = np.where(over > 0.0, np.maximum(v, 0.0),
                       np.where(under < 0.0, np.minimum(v, 0.0), 0.0))
        assert same_bits(got, -p.stiffness_nm_rad * k - p.damping_nms_rad * vin), (q, v)


def test_the_winding_temperature_is_the_numpy_formula_bit_for_bit():
    res, rth, tc = rng.uniform(0.5, 2, N), rng.uniform(0.5, 3, N), rng.uniform(10, 200, N)
    decay = np.exp(-1e-3 / tc)
    for temp, i2 in zip(rng.uniform(20, 150, (2000, N)), samples(2000, 5.0) ** 2):
        t_ss = 25.0 + i2 * res * rth
        got = [K.winding_temperature_c(temp[j], i2[j], 25.0, res[j], rth[j], decay[j])
               for j in range(N)]
        assert same_bits(got, t_ss + (temp - t_ss) * decay)


def test_the_stop_reach_check_is_the_numpy_expression_with_its_nan_rules():
    p = np.zeros((K.PARAM_ROWS, N))
    p[K.Q_MIN], p[K.Q_MAX] = -2.0, 2.0
    qs = np.vstack([samples(2000, 1.0) * 2.0, np.full(N, np.nan), np.full(N, np.inf)])
    vs = np.vstack([samples(2000, 3.0), np.full(N, 1.0), np.full(N, np.nan)])
    for q, v in zip(qs, vs):
        room = min(float((p[K.Q_MAX] - q).min()), float((q - p[K.Q_MIN]).min()))
        reach = (float(np.abs(v).max()) + 2000.0 * 1e-3) * 1e-3
        assert K.stops_needed(p, q, v, 1e-3, 2000.0, 1e-3) == (room <= reach + 1e-3), (q, v)


# ------------------------------------------------------------------ the whole plant
def _plants(**plant_cfg):
    """(compiled, numpy) plants of the PUMA560 with the same config and start."""
    cfg = from_dict({"plant": plant_cfg})
    model = RobotModel.from_config(cfg.robot)
    out = []
    for compiled in (True, False):
        plant = Plant(model, PlantParams.from_config(cfg, model))
        plant._compiled = compiled   # the numpy path is the oracle
        plant.reset(model.qlim_rad.mean(axis=1) + 0.3 * np.ptp(model.qlim_rad, axis=1))
        out.append(plant)
    return out


@pytest.mark.parametrize("plant_cfg, steps", [
    ({"actuator": {"electrical_lag_s": 3e-4}}, 1500),
    ({"actuator": {"electrical_lag_s": 3e-4}, "friction": "none"}, 1500),
    ({"actuator": {"electrical_lag_s": 3e-4}, "brake_on_disable": True}, 1500),
    # without a lag the plant leaves the general path when no joint is near a stop (k 1000)
    ({"brake_on_disable": True}, 1000),
], ids=["lag", "lag-no-friction", "lag-brakes", "stops-brakes"])
def test_the_compiled_general_path_is_the_numpy_path_bit_for_bit(plant_cfg, steps):
    """Drives slammed into the stops and held there, disabled (braked) and enabled again,
    then moved away; the new duty landing 0, 2 and 7 (never) substeps into the period."""
    compiled, numpy_plant = _plants(**plant_cfg)
    duty = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])
    wave = 0.1 * np.sin(np.arange(steps)[:, None] / 50.0 + np.arange(N))
    for k in range(steps):
        enable = not (600 <= k < 700)
        d = duty if k < 400 else (-0.5 * duty if k < 1000 else wave[k])
        states = []
        for plant in (compiled, numpy_plant):
            if enable != plant.drives_enabled:
                plant.set_drives(enable)
            states.append(plant.step(d, 1e-3, switch_substeps=(0, 2, 7)[k % 3]))
        a, b = states
        for field in ("q_rad", "qd_rad_s", "q_meas_rad", "tau_nm", "friction_nm", "current_a",
                      "temperature_c"):
            assert same_bits(getattr(a, field), getattr(b, field)), (k, field)
        assert (a.t_s, a.drives_enabled, a.braked) == (b.t_s, b.drives_enabled, b.braked)
        if k == 399:   # it did reach the stops
            lim = compiled.p.stops
            assert ((compiled.q > lim.q_max_rad) | (compiled.q < lim.q_min_rad)).any()
