"""``hil up`` end to end: real processes, real TCP, the JSON report, Ctrl-C, bad input."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil_tests.programs import REPO


def hil(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_lockstep_run_reports_json():
    r = hil("up", "--mode", "lockstep", "--duration", "3", "--json", "--port", "0", "--admin-port", "0")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["mode"] == "lockstep" and rep["exit"] == "ok"
    assert rep["duration_s"] == pytest.approx(3.0)
    assert rep["timing"]["ticks"] == 3000
    assert set(rep["timing"]["lateness_us"]) >= {"p50", "p99", "max"}
    assert len(rep["joints"]) == 6
    for j in rep["joints"]:
        assert set(j) >= {"rmse_rad", "max_abs_err_rad", "ss_err_rad", "ise", "overshoot_pct"}
        assert 0 < j["rmse_rad"] < 1.0
    seq = [(s["state"], s["cause"]) for s in rep["states"]]
    assert [s for s, _ in seq[:3]] == ["INIT_CHECK", "READY", "RUNNING"]
    assert all(c for _, c in seq)
    # lockstep never skips a tick: no velocity hold, and the text report says so
    from hil.report import render
    assert rep["timing"]["velocity_holds"] == 0
    assert "stale ticks 0, velocity holds 0, drive-watchdog trips 0" in render(rep)


def test_two_lockstep_runs_give_the_same_report():
    a = json.loads(hil("up", "--duration", "1", "--json", "--port", "0", "--admin-port", "0").stdout)
    b = json.loads(hil("up", "--duration", "1", "--json", "--port", "0", "--admin-port", "0").stdout)
    assert a["joints"] == b["joints"]


def test_gravity_comp_scenario_prints_both_steady_state_errors():
    r = hil("up", "--scenario", "gravity-comp", "--port", "0", "--admin-port", "0", "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    names = [v["name"] for v in rep["variants"]]
    assert names == [f"{law}, friction {f}" for f in ("off", "on")
                     for law in ("PD only", "PD + G", "PD + G + FC")]
    pd, pdg, pdgf = (abs(v["joints"][1]["ss_err_rad"]) for v in rep["variants"][:3])
    assert pd > 10 * pdg  # joint 2 sags without compensation
    for v in rep["variants"]:   # each measured error next to its analytic rest point
        ss = [j["ss_err_rad"] for j in v["joints"]]
        fp = v["fixed_point"]["ss_err_rad"]
        if "friction off" in v["name"]:
            assert abs(ss[1] - fp[1]) < 2e-3, (v["name"], ss, fp)
        else:
            lo, hi = v["fixed_point"]["band_rad"][1]
            assert lo - 1e-4 <= ss[1] <= hi + 1e-4, (v["name"], ss, v["fixed_point"])
    from hil.report import render_variants   # the text table of the same reports
    text = render_variants([(v["name"], v) for v in rep["variants"]])
    assert "comparison per joint" in text and "analytic" in text and "rest band" in text


@pytest.mark.parametrize("args,message", [
    (["--scenario", "nope"], "unknown scenario 'nope'; built-in scenarios:"),
    (["--set", "controller.kpp=1"], "unknown config key 'controller.kpp'; did you mean 'controller.kp'?"),
    (["--set", "link.wire=udp"], "link.wire = 'udp': expected one of 'raw', 'framed'"),
    (["--config", "/nonexistent.toml"], "config file '/nonexistent.toml' does not exist"),
    (["--record", "/nonexistent/dir/s.rrd"], "--record /nonexistent/dir/s.rrd: directory "
                                             "/nonexistent/dir does not exist; create it first"),
])
def test_bad_input_is_one_line_and_starts_nothing(args, message, tmp_path):
    r = hil("up", "--workdir", str(tmp_path), *args)
    assert r.returncode == 2
    assert message in r.stderr
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "pids.json").exists()
    assert not Path("/nonexistent").exists()


def test_port_in_use_names_the_holder(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = hil("up", "--port", str(port), "--admin-port", "0", "--workdir", str(tmp_path))
    assert r.returncode == 1
    assert f"port {port} (plant data) is in use by pid {os.getpid()}" in r.stderr


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    status = Path(f"/proc/{pid}/status").read_text() if Path(f"/proc/{pid}").exists() else ""
    return "zombie" not in status


@pytest.mark.parametrize("sig,said,code", [(signal.SIGINT, "interrupted (Ctrl-C)", 130),
                                           (signal.SIGTERM, "interrupted (SIGTERM)", 143)])
def test_ctrl_c_stops_both_children_in_order(tmp_path, sig, said, code):
    p = subprocess.Popen([sys.executable, "-m", "hil", "up", "--mode", "realtime", "--port", "0",
                          "--admin-port", "0", "--duration", "0", "--workdir", str(tmp_path)],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pids_file = tmp_path / "pids.json"
    try:
        deadline = time.monotonic() + 60
        while not pids_file.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        pids = json.loads(pids_file.read_text())
        time.sleep(2.0)  # both running
        p.send_signal(sig)
        out, err = p.communicate(timeout=30)
    finally:
        # a failure above must not leave a realtime session running at SCHED_FIFO for the
        # rest of the suite (one did, for 26 minutes): hil up stops both children on SIGTERM
        if p.poll() is None:
            p.terminate()
            p.communicate(timeout=30)
    assert p.returncode == code, err
    assert said in out
    assert not _alive(pids["plant"]) and not _alive(pids["controller"])
    report = json.loads((tmp_path / "controller_report.json").read_text())
    assert report["timing"]["ticks"] > 500


def test_live_gain_change_in_realtime_changes_the_response(tmp_path, free_port):
    # PD only, no friction, holding a pose: joint 2 sags by g/Kp; raising Kp 4x cuts the sag 4x
    admin = free_port
    p = subprocess.Popen([sys.executable, "-m", "hil", "up", "--mode", "realtime", "--port", "0",
                          "--admin-port", str(admin), "--scenario", "gravity-comp", "--set",
                          "plant.friction=\"none\"", "--set", "scenario.hold_s=30",
                          # a loaded CI machine stalls for tens of ms now and then: this test is
                          # about the gain change, so it tolerates stalls the defaults would not
                          "--set", "controller.safety.stale_ticks=1000",
                          "--set", "plant.cmd_timeout_s=2.0", "--workdir",
                          str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        def status():
            r = hil("tune", "--show", "--json", "--admin", f"127.0.0.1:{admin}", timeout=10)
            return json.loads(r.stdout) if r.returncode == 0 else None

        deadline = time.monotonic() + 60
        st = None
        while time.monotonic() < deadline:
            st = status()
            if st and st["state"] == "RUNNING" and st["t_s"] > 3.0:
                break
            time.sleep(0.2)
        sag_before = st["q_ref_rad"][1] - st["q_rad"][1]
        r = hil("tune", "--kp", "2=600", "--admin", f"127.0.0.1:{admin}")
        assert r.returncode == 0, r.stderr
        assert "kp [100.0, 150.0, 80.0, 40.0, 30.0, 20.0] -> [100.0, 600.0" in r.stdout
        bad = hil("tune", "--kp", "9=100", "--admin", f"127.0.0.1:{admin}")
        assert bad.returncode != 0 and "Traceback" not in bad.stderr
        assert "joint 9 is out of range; joints are 1..6" in bad.stderr, bad.stderr
        time.sleep(3.0)
        st = status()
        sag_after = st["q_ref_rad"][1] - st["q_rad"][1]
        assert sag_before > 0.1
        assert sag_after == pytest.approx(sag_before / 4, rel=0.3)
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    assert "gain change at t=" in out and "kp" in out


def test_via_proxy_lockstep_session_is_unchanged_by_the_proxy():
    args = ("up", "--duration", "1", "--json", "--port", "0", "--admin-port", "0")
    direct = json.loads(hil(*args).stdout)
    r = hil(*args, "--via-proxy", "--set", "link.proxy_port=0", "--set", "link.proxy_control_port=0")
    assert r.returncode == 0, r.stderr
    assert "fault proxy on 127.0.0.1:" in r.stderr
    assert json.loads(r.stdout)["joints"] == direct["joints"]


def test_hil_fault_add_latency_changes_a_live_session(tmp_path, free_port):
    p = subprocess.Popen([sys.executable, "-m", "hil", "up", "--mode", "realtime", "--duration", "0",
                          "--port", "0", "--admin-port", str(free_port), "--via-proxy", "--set",
                          "link.proxy_port=0", "--set", "link.proxy_control_port=0", "--set",
                          "scenario.hold_s=30", "--json", "--workdir", str(tmp_path)], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # hil up prints the proxy's addresses before the run: read stderr until that line
        line = ""
        while "fault proxy on" not in line:
            line = p.stderr.readline()
            assert line, "hil up ended before the proxy was up"
        control = line.split("control ")[1].split()[0]
        time.sleep(1.5)
        # a VM stall longer than the 5 ms stale limit may have tripped the session already:
        # bring it back to RUNNING first, so that what we see is the fault's doing
        from hil.admin_client import request  # in-process: no extra Python on a busy CPU
        address = ("127.0.0.1", free_port)
        for _ in range(5):
            st = request(address, {"cmd": "status"})
            if st["state"] == "RUNNING":
                break
            request(address, {"cmd": "reset"})
            time.sleep(0.2)
            request(address, {"cmd": "start"})
            time.sleep(0.2)
        t_fault = st["t_s"]
        r = hil("fault", "add", "latency", "--ms", "20", "--stream", "downstream", "--control", control)
        assert r.returncode == 0, r.stderr
        time.sleep(1.0)
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    rep = json.loads(out)
    # 20 ms of extra latency opens a 20 ms gap in the state frames: the 5 ms stale-data watchdog
    # trips (the seed's e-stop), visibly, in the live session's report
    trips = [s for s in rep["states"] if s["event"] == "stale_data" and s["t_s"] >= t_fault]
    assert trips, str([(s["t_s"], s["state"], s["event"]) for s in rep["states"]] + [t_fault])


def test_tune_without_a_controller_says_so():
    with socket.socket() as s:          # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = hil("tune", "--show", "--admin", f"127.0.0.1:{port}", timeout=30)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"127.0.0.1:{port}" in r.stderr, r.stderr
    r = hil("tune", "--kp", "2=abc", "--admin", f"127.0.0.1:{port}", timeout=30)
    assert r.returncode != 0 and "'2=abc'" in r.stderr and "Traceback" not in r.stderr


def _status(admin):
    r = hil("tune", "--show", "--json", "--admin", admin, timeout=15)
    return json.loads(r.stdout) if r.returncode == 0 else None


def _wait_state(admin, states, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    st = None
    while time.monotonic() < deadline:
        st = _status(admin)
        if st and st["state"] in states:
            return st
        time.sleep(0.1)
    raise AssertionError(f"not in {states} after {timeout_s} s: {st and st['state']}")


# a loaded machine stalls now and then for tens of ms (docs/benchmarks.md has the floor);
# these tests are about recovering and running on, so they tolerate stalls the defaults
# (the seed's 5 ms) would e-stop on, and the torque spike a stall leaves behind (the
# reference ran on while the loop did not: Kp x the error trips the torque assertion)
TOLERANT = ("--set", "controller.safety.stale_ticks=1000", "--set", "plant.cmd_timeout_s=2.0",
            "--set", "controller.safety.torque_assert_nm=1e6")


def test_realtime_estop_reset_start_recovers_and_duration_0_runs_on(tmp_path, free_port):
    admin = f"127.0.0.1:{free_port}"
    p = subprocess.Popen([sys.executable, "-m", "hil", "up", "--mode", "realtime", "--port", "0",
                          "--admin-port", str(free_port), "--duration", "0", *TOLERANT,
                          "--workdir", str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        _wait_state(admin, ("RUNNING",))
        time.sleep(1.0)
        r = hil("estop", "--admin", admin)
        assert r.returncode == 0, r.stderr
        st = _wait_state(admin, ("SAFE_STOP",), 5)
        q_stopped = st["q_rad"]
        time.sleep(1.5)                                      # the brakes hold the arm
        held = _status(admin)
        assert held["state"] == "SAFE_STOP"
        assert max(abs(a - b) for a, b in zip(held["q_rad"], q_stopped)) < 1e-3
        assert hil("estop", "--admin", admin).returncode == 0   # pressed again: fine
        assert hil("reset", "--admin", admin).returncode == 0
        _wait_state(admin, ("READY",), 10)                   # INIT_CHECK passes: nothing sagged
        r = hil("start", "--admin", admin)
        assert r.returncode == 0 and "RUNNING" in r.stdout, r.stderr
        # the default scenario is 6.7 s long; duration 0 in realtime runs on, repeating it
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline:
            st = _status(admin)
            if st and st["t_s"] > 9.0 + held["t_s"]:
                break
            time.sleep(0.5)
        assert p.poll() is None, "the session ended by itself"
        assert st["state"] in ("RUNNING", "HOLD")
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    assert "scenario repeats" in out or "repeat" in json.dumps(out), out[-3000:]
