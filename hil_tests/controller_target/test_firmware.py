"""The firmware core on the simulated plant, in-process (lockstep, through the wire codec):
steady-state errors against the fixed points the dynamics predict."""

import math

import numpy as np
import pytest

from hil_config.schema import from_dict
from robot_model import RobotModel

from hil_tests.conftest import lockstep_pair, run_lockstep

Q_REF = [0.0, math.pi / 4, -math.pi / 2, 0.0, 0.0, 0.0]
KP = np.array([100, 150, 80, 40, 30, 20], dtype=float)


def hold(**controller):
    """A hold of Q_REF on a frictionless plant with the bare law (no friction compensation,
    which would add its own torque at rest, see hil_tests/hil/test_report.py; no computed
    torque, whose rne(q_ref) includes g(q_ref) when gravity_comp is off)."""
    controller.setdefault("friction", {"compensation": "none"})
    controller.setdefault("computed_torque_ff", False)
    cfg = from_dict({
        "plant": {"friction": "none"},
        "controller": controller,
        "scenario": {"q0": Q_REF, "waypoints": [Q_REF], "move_s": 0.01, "hold_s": 6.0,
                     "start_delay_s": 0.0},
    })
    s = run_lockstep(cfg)
    rep = s.firmware.report()
    assert rep["final_state"] == "HOLD", rep["states"]
    return np.array([j["ss_err_rad"] for j in rep["joints"]]), s


def fixed_point(model, q_ref, kp, tau_offset=lambda q: 0.0):
    """Solve kp e = g(q_ref - e) + offset for e by iteration (the PD-only equilibrium)."""
    e = np.zeros(6)
    for _ in range(200):
        q = np.array(q_ref) - e
        e = (model.gravload(q) + tau_offset(q)) / kp
    return e


def test_pd_without_gravity_compensation_sags_to_the_fixed_point():
    ss, s = hold(gravity_comp=False)
    model = RobotModel.puma560()
    e = fixed_point(model, Q_REF, KP)
    assert abs(e[1]) > 0.05  # joint 2 really sags
    np.testing.assert_allclose(ss, e, atol=5e-4)


def test_pd_with_exact_gravity_compensation_holds_at_the_quantisation_level():
    ss, s = hold(gravity_comp=True)
    fw = s.firmware
    enc = fw.enc.resolution_rad
    pwm = fw.pwm.torque_resolution_nm / KP
    assert np.all(np.abs(ss) <= enc + pwm + 1e-6), (ss, enc, pwm)


def test_a_15_percent_mass_error_leaves_the_predicted_error():
    cfg_mass = {"gravity_comp": True, "nominal": {"mass_scale": 1.15}}
    ss, s = hold(**cfg_mass)
    true = RobotModel.puma560()
    nominal = true.nominal(mass_scale=1.15)
    # equilibrium: kp e + g_nom(q) = g_true(q)  ->  kp e = g_true(q) - g_nom(q)
    e = np.zeros(6)
    for _ in range(100):
        q = np.array(Q_REF) - e
        e = (true.gravload(q) - nominal.gravload(q)) / KP
    assert abs(e[1]) > 0.01
    np.testing.assert_allclose(ss, e, atol=5e-4)


def test_estop_zeroes_the_duty_within_5_ms_on_the_simulated_clock():
    cfg = from_dict({"scenario": {"duration_s": 1.0}})
    sess = lockstep_pair(cfg)
    fw, ctrl, ep = sess.firmware, sess.controller, sess.endpoint
    fw.link_event("link_up", "test")
    frame = ep.state_frame(sess.plant.state)
    duties = []
    for k in range(400):
        if k == 300:
            reply = fw.apply_admin({"cmd": "estop"})
            assert reply["ok"] and reply["state"] in ("ESTOP", "SAFE_STOP")
        cmd = ctrl.step(k, frame)
        duties.append((fw.state.value, cmd.duty.copy()))
        frame, _ = ep.lockstep(cmd)
    assert np.abs(duties[299][1]).max() > 0           # running before
    zero_from = next(k for k in range(300, 400) if not duties[k][1].any())
    assert zero_from - 300 <= 5                        # seed 002 section 6.3: within 5 ms
    assert duties[399][0] == "SAFE_STOP"
    # leaving SAFE_STOP needs a reset and passes INIT_CHECK again, never straight to RUNNING
    assert not fw.apply_admin({"cmd": "start"})["ok"]
    assert fw.apply_admin({"cmd": "reset"})["state"] == "INIT_CHECK"


def test_admin_set_validates_and_applies_atomically():
    fw = lockstep_pair(from_dict({})).firmware
    before = fw.kp.copy()
    bad = fw.apply_admin({"cmd": "set", "kp": {"2": 120, "9": 1}})
    assert not bad["ok"] and "joint 9 is out of range; joints are 1..6" in bad["error"]
    np.testing.assert_array_equal(fw.kp, before)  # nothing half-applied
    neg = fw.apply_admin({"cmd": "set", "kd": -1})
    assert not neg["ok"] and "expected a value in [0, 100000]" in neg["error"]
    nan = fw.apply_admin({"cmd": "set", "kp": [1, 2, float("nan"), 4, 5, 6]})
    assert not nan["ok"] and "expected a finite number" in nan["error"]
    unk = fw.apply_admin({"cmd": "set", "kq": 1})
    assert not unk["ok"] and "unknown setting(s) 'kq'" in unk["error"]
    ok = fw.apply_admin({"cmd": "set", "kp": {"2": 120}, "kd": 15})
    assert ok["ok"]
    assert ok["applied"]["kp"] == {"old": before.tolist(), "new": [100, 120, 80, 40, 30, 20]}
    assert fw.kd.tolist() == [15.0] * 6
    assert fw.gain_changes[-1]["tick"] == 0


def test_a_line_waypoint_moves_the_tool_in_a_straight_line():
    from robot_model import RobotModel
    target = [0.4, 0.9, -2.6, 0.3, 0.9, 0.2]
    cfg = from_dict({"scenario": {"q0": "qn", "waypoints": [{"line": target}], "move_s": 1.0,
                                  "hold_s": 0.3, "start_delay_s": 0.0},
                     "plant": {"friction": "none"},
                     "controller": {"kp": [1600, 2400, 1280, 640, 480, 320],
                                    "kd": [40, 48, 32, 20, 16, 12]}})
    s = run_lockstep(cfg)
    data = s.firmware.record.data
    m = RobotModel.puma560()
    p0, p1 = m.fkine(m.pose("qn"))[:3, 3], m.fkine(np.array(target))[:3, 3]
    # every reference sample's tool position lies on the segment p0 -> p1
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    for row in data[::50]:
        p = m.fkine(row[1:7])[:3, 3]
        off = (p - p0) - np.dot(p - p0, d) * d
        assert np.linalg.norm(off) < 1e-4
    np.testing.assert_allclose(m.fkine(data[-1, 1:7])[:3, 3], p1, atol=1e-6)


def test_an_infeasible_line_is_refused_and_the_arm_holds():
    cfg = from_dict({"scenario": {"q0": "qn", "waypoints": [{"line": "qr"}], "move_s": 1.0,
                                  "hold_s": 0.3, "duration_s": 0.5}})
    s = run_lockstep(cfg)
    rep = s.firmware.report()
    hold = [e for e in rep["states"] if e["state"] == "HOLD"]
    assert hold and "trajectory refused: Cartesian move to waypoint 1 is not feasible" in hold[0]["cause"]
    assert "near a singularity" in hold[0]["cause"]


def _bare_firmware(**overrides):
    from controller_target.firmware import Firmware
    from controller_target.program import nominal_model
    cfg = from_dict(overrides)
    return Firmware(cfg, nominal_model(cfg))


def test_init_check_that_never_passes_times_out_with_the_reason():
    fw = _bare_firmware(controller={"safety": {"init_timeout_s": 0.5}})
    fw.link_event("link_up", "test")
    assert fw.state.value == "INIT_CHECK"
    k = 0
    while fw.state.value == "INIT_CHECK" and k < 2000:
        duty, enable = fw.tick(k, k * fw.T, None)          # no frame ever arrives
        assert not duty.any() and not enable               # drives off, exact zero duty
        k += 1
    assert fw.state.value in ("ESTOP", "SAFE_STOP") and k == 501
    fail = [e for e in fw.events if e["event"] == "init_failed"][0]
    assert "after 0.5 s" in fail["cause"] and "0 valid state frame(s) of the 3" in fail["cause"]


def test_every_drives_off_state_commands_exact_zero_duty():
    # the plant brakes on all-zero duty (docs/protocol.md): BOOT, INIT_CHECK, SAFE_STOP
    cfg = from_dict({"scenario": {"duration_s": 1.0}})
    sess = lockstep_pair(cfg)
    fw, ctrl, ep = sess.firmware, sess.controller, sess.endpoint
    frame = ep.state_frame(sess.plant.state)
    seen = {}
    for k in range(300):
        if k == 100:
            fw.apply_admin({"cmd": "estop"})
        cmd = ctrl.step(k, frame)
        seen.setdefault(fw.state.value, []).append(np.abs(cmd.duty).max())
        frame, _ = ep.lockstep(cmd)
    assert max(seen["SAFE_STOP"]) == 0.0 and max(seen["INIT_CHECK"]) == 0.0
    assert max(seen["RUNNING"]) > 0


def test_status_and_report_do_not_grow_with_the_run():
    from controller_target.status import status_reply
    fw = _bare_firmware()
    rng = np.random.default_rng(0)
    t = np.arange(1000) * 1e-3
    ref, q = rng.normal(size=(1000, 6)), rng.normal(size=(1000, 6))
    fw.tracking.extend(t, ref, q)
    short = status_reply({"firmware": fw.snapshot()})
    size0 = sum(v.nbytes for v in vars(fw.snapshot()["tracking"]).values()
                if isinstance(v, np.ndarray))
    for _ in range(1800):                                  # 30 simulated minutes at 1 kHz
        fw.tracking.extend(t, ref, q)
    for i in range(5000):                                   # a gain-change flood
        fw.apply_admin({"cmd": "set", "kp": {"2": 100 + i % 7}})
    size1 = sum(v.nbytes for v in vars(fw.snapshot()["tracking"]).values()
                if isinstance(v, np.ndarray))
    long = status_reply({"firmware": fw.snapshot()})
    assert size1 <= size0 and len(long) == len(short)
    rep = fw.report()
    assert rep["gain_changes_total"] == 5000 and len(rep["gain_changes"]) <= 512
    assert rep["samples"] == 1801 * 1000


def _stall_at_speed(stall_ticks=10, observer="difference"):
    """The default scenario in lockstep to the first move's fastest stretch of joint 5
    (about 1.3 rad/s), then a stall of both programs, as a VM gives: the plant integrates
    ``stall_ticks`` periods with the command it holds; the controller's next release comes
    ``stall_ticks`` periods late and reads the newest frame in its socket, the one sent
    before the stall; the fresh frames follow. Returns (firmware, [(joint-5 velocity
    estimate, the plant's true velocity)] for the ticks after the stall)."""
    cfg = from_dict({"scenario": {"duration_s": 5.0},
                     "controller": {"velocity": {"observer": observer}}})
    sess = lockstep_pair(cfg)
    fw, ctrl, ep = sess.firmware, sess.controller, sess.endpoint
    frame = ep.state_frame(sess.plant.state)
    k_stall = 2900
    for k in range(k_stall):
        frame, _ = ep.lockstep(ctrl.step(k, frame))
    assert fw.state.value == "RUNNING" and abs(sess.plant.state.qd_rad_s[4]) > 1.2
    waited = frame                                     # in the socket when the stall began
    cmd = ctrl.step(k_stall, frame)
    for _ in range(stall_ticks + 1):                   # the plant goes on with the held duty
        frame, _ = ep.lockstep(cmd)
    k = k_stall + 1 + stall_ticks
    after = []
    for i in range(30):
        cmd = ctrl.step(k + i, waited if i == 0 else frame)
        after.append((ctrl.out.qd[4], sess.plant.state.qd_rad_s[4]))
        frame, _ = ep.lockstep(cmd)
    return fw, after


@pytest.mark.parametrize("observer", ["difference", "ekf", "smo", "switched"])
def test_a_stall_of_both_programs_holds_the_velocity_instead_of_reading_a_jump(observer):
    """After a late release the frame taken may have waited out the stall in the socket:
    differenced as if it were the arm of now it reads as an arm that stood still, and the
    next fresh frame as a jump (8 rad/s on a wrist at 1.3 rad/s). The estimate is held at
    that sample and the next (an observer predicts over them with its model and does not
    use them), so the session stays RUNNING. Oracle: the plant's own velocity."""
    fw, after = _stall_at_speed(observer=observer)
    assert fw.state.value == "RUNNING", fw.events[-3:]
    assert fw.velocity_holds == 1
    for est, true in after:
        assert abs(est - true) < 0.3, after


def test_without_the_hold_the_ekf_reads_the_waited_frame_as_the_arm_slowing(monkeypatch):
    """The EKF without the hold: its model advances over the stall, the frame that waited
    in the socket says the arm did not move, and the update pulls the estimate 2 rad/s off
    (what the observers' hold is there for)."""
    import controller_target.firmware as F
    monkeypatch.setattr(F, "VEL_HOLD_SAMPLES", 0)
    _, after = _stall_at_speed(observer="ekf")
    assert abs(after[0][0] - after[0][1]) > 1.0, after[:3]


def test_without_the_hold_that_stall_reads_as_a_jump_and_trips_the_torque_assertion(monkeypatch):
    """The same stall with the hold switched off: the mechanism the hold is there for."""
    import controller_target.firmware as F
    monkeypatch.setattr(F, "VEL_HOLD_SAMPLES", 0)
    fw, after = _stall_at_speed()
    assert max(abs(est - true) for est, true in after[:3]) > 3.0
    assert any(e["event"] == "torque_assert" for e in fw.events), fw.events[-3:]
