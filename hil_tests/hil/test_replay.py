"""``hil replay`` end to end: a recorded ``hil up`` session is checked, summarised (equal to
the live report), served to a plain-socket client and exported; two lockstep sessions give
identical wire frames; a gain change shows where it diverges; a killed controller leaves a
readable recording that says when it was cut short; bad input is one line."""

import json
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from hil.runners.inprocess import run_lockstep
from hil_tests.programs import REPO, plant, program
from protocol import encode
import hil_recording as R
from hil_config.schema import Config, with_overrides
from hil_recording.reader import read_session


def hil(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


UP = ("up", "--mode", "lockstep", "--duration", "2", "--port", "0", "--admin-port", "0", "--json")


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """One recorded ``hil up`` session: (path, the live report)."""
    path = tmp_path_factory.mktemp("replay") / "s.rrd"
    r = hil(*UP, "--record", str(path))
    assert r.returncode == 0, r.stderr
    assert f"recorded to {path}" in r.stderr
    assert not R.part_path(path, "plant").exists()   # merged, parts deleted
    return path, json.loads(r.stdout)


def test_check_passes_on_an_unchanged_controller(session):
    path, _ = session
    r = hil("replay", str(path), "--check", "--json")
    assert r.returncode == 0, r.stderr + r.stdout
    result = json.loads(r.stdout)
    assert result["ok"] and result["ticks"] == 2000 and result["mode"] == "lockstep"
    r = hil("replay", str(path), "--check")
    assert r.stdout.startswith("check passed: 2000 ticks, command frames identical byte for byte")


def test_summary_matches_the_live_report(session):
    path, live = session
    r = hil("replay", str(path), "--json")
    assert r.returncode == 0, r.stderr
    replayed = json.loads(r.stdout)
    assert {k: replayed[k] for k in live} == live
    assert replayed["recording"]["matches_live_report"] and not replayed["recording"]["cut_short"]
    text = hil("replay", str(path)).stdout
    assert "identical to the report the controller wrote at exit" in text
    assert "RUNNING -> ESTOP" in text


def test_two_lockstep_sessions_give_identical_wire_frames(session, tmp_path):
    path, _ = session
    other = tmp_path / "again.rrd"
    assert hil(*UP, "--record", str(other)).returncode == 0
    a, b = read_session(path), read_session(other)
    assert a.recording_id != b.recording_id
    for entity in (R.WIRE_STATE_SENT, R.WIRE_STATE_RECEIVED, R.WIRE_COMMAND_SENT,
                   R.WIRE_COMMAND_RECEIVED):
        assert a.wire[entity].frames == b.wire[entity].frames, entity
        np.testing.assert_array_equal(a.wire[entity].tick, b.wire[entity].tick)
    assert len(a.wire[R.WIRE_STATE_SENT]) == 2002   # + the answer to the drives-off command


def _first_difference(path, cfg, on_step=None):
    """Oracle: run the changed controller in process, closed loop, and find its first
    command that differs from the recorded one (before it, replay and closed loop agree)."""
    recorded = read_session(path).wire[R.WIRE_COMMAND_SENT].frames
    replayed = []
    run_lockstep(cfg, 2.0, on_step=lambda k, f, c: (replayed.append(encode(c)),
                                                   on_step and on_step(k)))
    k = next(i for i, (a, b) in enumerate(zip(recorded, replayed)) if a != b)
    ra, rb = (np.frombuffer(x, "<f4") for x in (recorded[k], replayed[k]))
    j = int(np.flatnonzero(ra != rb)[0])
    return k, j + 1, float(ra[j]), float(rb[j])


def test_check_reports_the_first_divergence_of_a_changed_gain(session):
    path, _ = session
    r = hil("replay", str(path), "--check", "--set", "controller.kp[2]=120", "--json")
    assert r.returncode == 1, r.stderr
    d = json.loads(r.stdout)["divergence"]
    cfg = with_overrides(read_session(path).config, {"controller.kp": [100, 120, 80, 40, 30, 20]})
    k, joint, recorded, replayed = _first_difference(path, cfg)
    assert (d["tick"], d["joint"]) == (k, joint) == (k, 2)
    assert d["recorded"] == pytest.approx(recorded) and d["replayed"] == pytest.approx(replayed)
    text = hil("replay", str(path), "--check", "--set", "controller.kp[2]=120").stdout
    assert text.startswith(f"first divergence at tick {k} (t = {k / 1000:.3f} s), joint 2: "
                           f"recorded duty {recorded:+.9g}, replayed duty {replayed:+.9g}")


def test_check_reports_the_first_divergence_of_an_injected_admin_request(session):
    path, _ = session
    req = {"cmd": "set", "kd": {"1": 2.0}}
    r = hil("replay", str(path), "--check", "--inject", f"900:{json.dumps(req)}", "--json")
    assert r.returncode == 1
    d = json.loads(r.stdout)["divergence"]
    holder = {}

    def on_step(k):   # after tick 899, before tick 900, like the executive's admin drain
        if k == 899:
            holder["fw"].apply_admin(req)

    import hil.runners.inprocess as ip
    real = ip.make_cores

    def make(cfg):
        s = real(cfg)
        holder["fw"] = s.firmware
        return s
    ip.make_cores = make
    try:
        k, joint, _, _ = _first_difference(path, read_session(path).config, on_step)
    finally:
        ip.make_cores = real
    assert d["tick"] >= 900 and (d["tick"], d["joint"]) == (k, joint)


def test_serve_streams_the_recorded_states_to_a_plain_socket_client(session):
    path, _ = session
    frames = read_session(path).wire[R.WIRE_STATE_SENT].frames
    with program("hil", "replay", str(path), "--serve", "--port", "0") as server:
        server.wait_ready()
        assert "wire=raw n=6 state 48B command 24B mode=lockstep frames=2002" in server.ready_line
        s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        got = []
        for i in range(len(frames)):
            buf = b""
            while len(buf) < 48:
                chunk = s.recv(48 - len(buf))
                assert chunk, f"closed after {i} frames"
                buf += chunk
            got.append(buf)
            s.sendall(struct.pack("<6f", *([0.0] * 6)))
        assert s.recv(1) == b""      # the recording ended: the server closes
        s.close()
        assert server.wait(10) == 0
    assert got == frames
    assert struct.unpack("<12f", got[0])[:6] == pytest.approx([0, 0, -np.pi / 2, 0, 0, 0], abs=1e-6)
    assert "served 2002 of 2002 state frames" in server.stderr


def test_serve_closes_a_silent_controller_at_the_step_timeout_and_refuses_a_second(session):
    """``--serve`` is plant_server's own shell: a controller that connects and sends nothing
    no longer hangs it; it is closed after plant.step_timeout_s (1 s, from the recorded
    config), a second controller meanwhile is refused, and the next one is served from
    where the recording stands (nothing was stepped: its first frame again)."""
    path, _ = session
    frames = read_session(path).wire[R.WIRE_STATE_SENT].frames
    with program("hil", "replay", str(path), "--serve", "--port", "0") as server:
        server.wait_ready()
        t0 = time.monotonic()
        silent = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        assert silent.makefile("rb").read(48) == frames[0]
        second = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        assert second.recv(1) == b""                       # refused: one controller at a time
        second.close()
        assert silent.recv(1) == b""                       # closed by the step timeout
        waited = time.monotonic() - t0
        silent.close()
        assert 0.9 < waited < 5.0
        server.wait_for_stderr("no command for 1 s in lockstep")
        again = socket.create_connection(("127.0.0.1", server.port), timeout=5)
        assert again.makefile("rb").read(48) == frames[0]
        again.close()
        server.stop(signal.SIGINT)
        assert server.wait(10) == 0
    assert "refused controller" in server.stderr
    assert "served 1 of 2002 state frames (2 sent to 2 controller connection(s), 1 refused)" \
        in server.stderr


def test_export_npz_and_csv(session, tmp_path):
    path, _ = session
    rec = read_session(path)
    r = hil("replay", str(path), "--export", "npz", "--out", str(tmp_path / "s.npz"))
    assert r.returncode == 0, r.stderr
    z = np.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(z["plant/q"], rec.series["plant/q"].values)
    np.testing.assert_array_equal(z["controller/q_ref@tick"], rec.series["controller/q_ref"].tick)
    r = hil("replay", str(path), "--export", "csv", "--out", str(tmp_path / "s.csv"))
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "s.csv").read_text().splitlines()
    head = lines[0].split(",")
    assert head[:4] == ["source", "tick", "sim_time_s", "wall_time_s"] and "plant/q[1]" in head
    assert len(lines) == 1 + 2002 + 2000
    row = next(ln for ln in lines if ln.startswith("controller,1500,")).split(",")
    assert float(row[head.index("controller/q_ref[2]")]) == rec.series["controller/q_ref"].values[1500, 1]
    # every time cell is a plain number (numpy 2's repr would write np.float64(0.001))
    for ln in lines[1:]:
        cells = ln.split(",")
        for c in cells[2:4]:
            float(c)
    # npz: numpy adds the suffix; the message names the file that was written
    r = hil("replay", str(path), "--export", "npz", "--out", str(tmp_path / "t.data"))
    assert r.returncode == 0 and str(tmp_path / "t.data.npz") in r.stdout, r.stdout
    # an --out that cannot be written, a port out of range: one line, no traceback
    for args, message, code in (
            (["--export", "csv", "--out", str(tmp_path / "no" / "x.csv")], "cannot write", 1),
            (["--serve", "--port", "99999"], "--port 99999: expected a TCP port 0..65535", 2)):
        r = hil("replay", str(path), *args)
        assert r.returncode == code and message in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_killed_controller_leaves_a_readable_recording_that_says_when(tmp_path):
    """Both programs by hand (no hil up, so no merge: replay reads the parts); SIGKILL the
    controller mid-session; the summary says cut short and when, and the recording reaches
    to within 20 ms plus one flush interval (10 ms) of the kill (docs/recording.md)."""
    session = tmp_path / "k.rrd"
    with plant("--record", str(session)) as p:
        with program("controller_target", "--connect", f"127.0.0.1:{p.port}", "--no-admin",
                     "--duration", "600", "--record", str(session)) as c:
            c.wait_ready()
            c.wait_for_stderr("READY -> RUNNING")
            time.sleep(1.0)
            c.proc.send_signal(signal.SIGKILL)
            killed_at = time.time()
            c.proc.wait(5)
        p.wait_for_stderr("disconnected")
        assert p.stop(signal.SIGINT) == 0
    r = hil("replay", str(session), "--json")
    assert r.returncode == 0, r.stderr
    assert "hil replay: converting the raw parts k.plant.raw, k.controller.raw (the session " \
           "was not merged" in r.stderr
    rep = json.loads(r.stdout)
    assert json.loads(hil("replay", str(tmp_path), "--json").stdout) == rep   # the directory
    info = rep["recording"]
    assert info["cut_short"] and info["cut_short_roles"] == ["controller"]
    assert len(info["files"]) == 2
    gap = killed_at - info["last_wall_time_s"]["controller"]
    print(f"the controller's part ends {gap * 1e3:.1f} ms before the kill")
    assert 0 <= gap <= 0.020 + Config().record.flush_interval_s, (
        f"the recording ends {gap * 1e3:.0f} ms before the kill")
    assert rep["exit"].startswith("cut short: the controller's recording ends at t = ")
    assert rep["timing"]["ticks"] > 500 and rep["joints"][0]["rmse_rad"] > 0
    text = hil("replay", str(session)).stdout
    assert "recording cut short: the controller's part ends at t = " in text
    assert hil("replay", str(session), "--check").returncode == 0  # up to where it ends


def test_bad_input_is_one_line(tmp_path):
    (tmp_path / "x.rrd").write_text("not a recording")
    (tmp_path / "y.plant.raw").write_text("not a raw part")
    cases = [
        (["replay", str(tmp_path / "y.plant.raw")], "y.plant.raw is not a hil raw log"),
        (["up", "--set", "plant.physics_pacing=fast", "--port", "0", "--admin-port", "0"],
         "plant.physics_pacing = 'fast': expected one of 'on_demand', 'substeps'"),
        (["replay", str(tmp_path / "x.rrd")], "is not a readable rerun recording"),
        (["replay", str(tmp_path / "missing.rrd")], "no such recording"),
        (["replay", str(tmp_path / "x.rrd"), "--export", "csv"], "--export needs --out FILE"),
        (["up", "--viewer", "maybe", "--port", "0", "--admin-port", "0"],
         "record.viewer = 'maybe': expected one of 'none', 'spawn', 'web'"),
    ]
    for args, message in cases:
        r = hil(*args)
        assert r.returncode == 2, (args, r.stderr)
        assert message in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_recording_without_controller_data(tmp_path):
    session = tmp_path / "p.rrd"
    with plant("--record", str(session)) as p:
        s = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        s.recv(48)
        s.close()
        p.wait_for_stderr("disconnected")
        p.stop(signal.SIGINT)
    for mode in ([], ["--check"]):
        r = hil("replay", str(session), *mode)
        assert r.returncode == 2
        assert "has no controller data (it holds: plant)" in r.stderr
        assert "Traceback" not in r.stderr
    assert hil("replay", str(session), "--export", "npz", "--out",
               str(tmp_path / "p.npz")).returncode == 0


def test_check_replays_a_link_loss_and_reconnect_through_the_loop(tmp_path, monkeypatch):
    """A lockstep session (in process, recorded through the programs' hooks, 2.5 ms of
    emulated transport delay) whose link is lost at tick 600 and comes back at once: the
    check passes, and the firmware is told what it was told live, in order (the loss with
    the recorded code and cause, one link_up each time, not the first one twice); without
    the delay lines' reset at the reconnect it would diverge."""
    import controller_target.firmware as fwmod
    import hil.runners.inprocess as ip
    from controller_target.link import LinkLost
    from hil.replay import check
    from hil_config.schema import Config, dumps

    cfg = with_overrides(Config(), {"link.delay_ms": 2.5})
    part = R.part_path(tmp_path / "s.rrd", "controller")
    crec = R.ControllerRecorder(path=part, recording_id="loss", n=6, config_text=dumps(cfg),
                                flush_interval_s=0.02)
    real_recv = ip.MemoryLockstepLink.recv_state
    calls = []

    def recv_state(self, timeout_s):
        calls.append(None)
        if len(calls) == 601:   # the release of tick 600
            self.close()
            raise LinkLost("the plant closed the connection (test)", "link_lost")
        return real_recv(self, timeout_s)

    monkeypatch.setattr(ip.MemoryLockstepLink, "recv_state", recv_state)
    s = run_lockstep(cfg, 0, max_steps=1500, recorders=(None, crec))
    crec.close(end={"report": {"exit": "ok"}})
    monkeypatch.undo()
    assert s.loop.stats.reconnects == 1
    rec = read_session(part)
    recorded = [(e.at, e.data["code"], e.data["cause"]) for e in rec.role_events(R.CONTROLLER, "link")]
    assert recorded == [(0, "link_up", "in-process link"),
                        (600, "link_lost", "the plant closed the connection (test)"),
                        (600, "link_up", "in-process link")]

    told, inside = [], [0]   # what the loop tells the firmware (not its own deferred link_up)

    def spy(real, log):
        def method(fw, *args):
            if log and not inside[0]:
                told.append(args)
            inside[0] += 1
            try:
                return real(fw, *args)
            finally:
                inside[0] -= 1
        return method

    monkeypatch.setattr(fwmod.Firmware, "link_event", spy(fwmod.Firmware.link_event, True))
    monkeypatch.setattr(fwmod.Firmware, "tick", spy(fwmod.Firmware.tick, False))
    result = check(rec)
    assert result["ok"] and result["ticks"] == result["ticks_checked"] == 1500, result["message"]
    assert told == [(code, cause) for _, code, cause in recorded], told

    import controller_target.driver as drv
    monkeypatch.setattr(drv.LockstepDriver, "reset", lambda self: None)
    assert not check(rec)["ok"]
