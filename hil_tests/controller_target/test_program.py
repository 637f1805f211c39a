"""controller_target as a real process against a real plant_server: the default scenario in
lockstep and realtime, the report at exit, and e-stop / reset / gain changes on the admin port."""

import json
import time


from hil_tests.conftest import admin_request
from hil_tests.programs import plant, program, ready


def controller(port, *args):
    return ready(program("controller_target", "--connect", f"127.0.0.1:{port}", "--admin-port",
                         "0", *args))


def test_default_scenario_in_lockstep_reports_at_exit(tmp_path):
    report = tmp_path / "report.json"
    with plant("--mode", "lockstep") as p:
        c = controller(p.port, "--mode", "lockstep", "--report", str(report))
        assert c.wait(120) == 0
    rep = json.loads(report.read_text())
    assert rep["exit"] == "ok" and rep["exit_detail"] == "scenario done"
    assert [s["state"] for s in rep["states"][:4]] == ["INIT_CHECK", "READY", "RUNNING", "HOLD"]
    assert len(rep["joints"]) == 6 and rep["timing"]["ticks"] > 5000
    assert "rmse [rad]" in c.stderr  # the exit statistics line


def test_realtime_run_keeps_its_period(tmp_path):
    report = tmp_path / "report.json"
    with plant("--mode", "realtime") as p:
        c = controller(p.port, "--mode", "realtime", "--duration", "2", "--report", str(report))
        assert c.wait(60) == 0
    rep = json.loads(report.read_text())
    t = rep["timing"]
    # every period of the run is either ticked or counted as an overrun (none silently lost):
    # the deadlines 0, 1 ms, ... before 2 s, and the one at 2 s if that tick is released on
    # time (duration_s is the last release, later than 2 s if the VM woke it late)
    assert 2.0 <= rep["duration_s"] < 2.3
    assert 2000 <= t["ticks"] + t["overruns"] <= 2001
    assert t["lateness_us"]["count"] == t["ticks"]


def test_estop_reset_and_gain_change_over_the_admin_port(tmp_path):
    report = tmp_path / "report.json"
    with plant("--mode", "lockstep") as p:
        c = controller(p.port, "--mode", "lockstep", "--duration", "600", "--report", str(report))
        admin = ("127.0.0.1", int(c.ready_line.split("admin ")[1].split()[0].rsplit(":", 1)[1]))
        deadline = time.monotonic() + 30
        while admin_request(admin, {"cmd": "status"})["state"] != "RUNNING":
            assert time.monotonic() < deadline
        r = admin_request(admin, {"cmd": "set", "kp": {"2": 120}})
        assert r["ok"] and r["applied"]["kp"]["new"][1] == 120.0
        bad = admin_request(admin, {"cmd": "set", "kp": {"7": 1}})
        assert not bad["ok"] and "out of range" in bad["error"]
        r = admin_request(admin, {"cmd": "estop"})
        assert r["ok"] and r["state"] in ("ESTOP", "SAFE_STOP")
        # ESTOP ramps the duty to zero, then SAFE_STOP: up to 5 ticks later (asserted on the
        # report below), so a status sent at once may still see ESTOP
        deadline = time.monotonic() + 5
        while (state := admin_request(admin, {"cmd": "status"})["state"]) != "SAFE_STOP":
            assert state == "ESTOP" and time.monotonic() < deadline
        refused = admin_request(admin, {"cmd": "start"})
        assert not refused["ok"] and "send reset first" in refused["error"]
        assert admin_request(admin, {"cmd": "reset"})["state"] == "INIT_CHECK"
        deadline = time.monotonic() + 10
        while admin_request(admin, {"cmd": "status"})["state"] != "READY":
            assert time.monotonic() < deadline
        assert admin_request(admin, {"cmd": "start"})["state"] == "RUNNING"
        garbage = admin_request(admin, {"cmd": "launch"})
        assert not garbage["ok"] and "unknown cmd" in garbage["error"]
        c.stop()
    rep = json.loads(report.read_text())
    path = [s["state"] for s in rep["states"]]
    i = path.index("ESTOP")
    assert path[i:i + 5] == ["ESTOP", "SAFE_STOP", "INIT_CHECK", "READY", "RUNNING"]
    estop, safe = rep["states"][i], rep["states"][i + 1]
    assert safe["tick"] - estop["tick"] <= 5  # duty zero within 5 ms at 1 kHz
    assert rep["gain_changes"][0]["applied"]["kp"]["new"][1] == 120.0


def test_unreachable_plant_is_one_line_and_exit_1(free_port):
    c = program("controller_target", "--connect", f"127.0.0.1:{free_port}", "--admin-port", "0",
                "--mode", "lockstep", "--connect-timeout", "1")
    assert c.wait(30) == 1
    assert f"cannot reach the plant at 127.0.0.1:{free_port}: Connection refused (tried for 1 s)" in c.stderr
    assert "Traceback" not in c.stderr


def test_bad_period_flag_says_what_is_expected():
    c = program("controller_target", "--period", "fast")
    assert c.wait(30) == 2
    assert "period 'fast': expected a duration like 1ms" in c.stderr
