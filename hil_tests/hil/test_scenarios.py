"""The built-in scenarios, in-process (lockstep through the wire codec): what each promises."""

import numpy as np
import pytest

from hil import report as R
from hil.runners.inprocess import run_lockstep
from hil.scenarios.assemble import apply_variant, effective_config


def run(scenario, overrides=None, variant=None):
    cfg, variants = effective_config(None, scenario, overrides or {})
    if variant is not None:
        cfg = apply_variant(cfg, next(v for v in variants if v.name == variant))
    s = run_lockstep(cfg)
    return cfg, s, s.firmware.report()


def test_the_default_scenario_ends_within_3_mrad_on_every_joint_with_friction_on():
    cfg, s, rep = run(None)
    assert cfg.plant.friction == "viscous_coulomb"
    assert rep["final_state"] == "HOLD"
    ss = np.array([j["ss_err_rad"] for j in rep["joints"]])
    rmse = np.array([j["rmse_rad"] for j in rep["joints"]])
    assert np.all(np.abs(ss) <= 3e-3), ss
    assert np.all(rmse < 2e-3), rmse


def test_the_seeds_bare_law_stays_available_and_sags_inside_its_friction_band():
    cfg, s, rep = run("seed-bare")
    ss = np.array([j["ss_err_rad"] for j in rep["joints"]])
    tc1 = np.abs(s.plant.model.drive.coulomb_joint_nm[0]).max()
    assert 0.1 < abs(ss[0]) <= tc1 / 100.0 + 1e-3, ss   # stuck inside +-Tc/Kp on joint 1


def test_the_smith_predictor_earns_its_place():
    """With 8 ms each way, PD + G with 4 x the seed's gains loses stability (the torque
    assertion e-stops it); the same loop with the predictor tracks. A pass-through predictor
    would e-stop as well."""
    _, _, bare = run("smith", variant="PD + G")
    assert any(t["state"] == "ESTOP" and t["event"] == "torque_assert" for t in bare["states"])
    cfg, s, smith = run("smith", variant="PD + G + Smith predictor")
    assert s.firmware.smith is not None and s.firmware.smith_p.delay_ticks == pytest.approx(
        1.2 * (16 + 0.125))
    assert not any(t["state"] == "ESTOP" for t in smith["states"])
    assert smith["final_state"] == "HOLD"
    for j in smith["joints"]:
        assert abs(j["ss_err_rad"]) < 3e-3
        assert j["rmse_lag_comp_rad"] < 1e-3      # the arm follows the delayed reference
        assert j["overshoot_pct"] < 1.0


def test_a_fractional_link_delay_runs_deterministically():
    a = []
    b = []
    cfg, _ = effective_config(None, None, {"link.delay_ms": 2.7, "scenario.duration_s": 0.6,
                                           "controller.smith.enabled": True})
    run_lockstep(cfg, on_step=lambda k, f, c: a.append(c.duty.tobytes()))
    run_lockstep(cfg, on_step=lambda k, f, c: b.append(c.duty.tobytes()))
    assert a == b and len(a) == 600


def test_fixed_points_are_none_for_a_moving_scenario_and_zero_with_exact_compensation():
    cfg, _ = effective_config(None, None, {})
    assert R.fixed_point(cfg) is None
    cfg, variants = effective_config(None, "gravity-comp", {})
    fp = R.fixed_point(apply_variant(cfg, variants[1]))      # PD + G, friction off
    assert fp["ss_err_rad"] == [0.0] * 6 and fp["band_rad"] is None
