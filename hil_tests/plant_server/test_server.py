"""plant_server end to end: a separate process and a client made of socket + struct only,
reading and writing fixed-size blocks the way a Simulink TCP/IP block does."""

import json
import signal
import socket
import struct
import threading
import time

import numpy as np
import pytest

from protocol import (CommandFrame, Decoder, FrameKind, HelloFrame, RefuseFrame, StateFrame,
                      encode)
from robot_model import RobotModel

from hil_tests.conftest import BlockClient
from hil_tests.programs import plant


def lockstep_rollout(port, steps, duty=(0.0,) * 6):
    c = BlockClient(port)
    qs = [c.state()[0]]
    raw = []
    for _ in range(steps):
        c.send(duty)
        q, tau = c.state()
        qs.append(q)
        raw.append(np.concatenate((q, tau)).astype("<f4").tobytes())
    c.close()
    return np.array(qs), raw


def test_zero_duty_arm_falls_as_the_dynamics_predict(tmp_path):
    m = RobotModel.puma560()
    cfg = tmp_path / "nofriction.toml"
    # zero duty parks the arm on its brakes (standstill brake): without brakes it falls
    cfg.write_text('[plant]\nfriction = "none"\nbrake_on_disable = false\n')
    with plant("--mode", "lockstep", "--config", str(cfg)) as p:
        qs, _ = lockstep_rollout(p.port, 20)
    q0 = m.pose("qs")
    np.testing.assert_allclose(qs[0], q0, atol=1e-7)
    # from rest under gravity alone: q_N = qdd0 h^2 N (N + 1) / 2 for N semi-implicit Euler
    # substeps of h (the curve bends slightly as the pose changes: 1 % tolerance)
    qdd0 = m.accel(q0, np.zeros(6), np.zeros(6))
    n_sub, h = 50, 1e-3 / 5
    expected = 0.5 * qdd0 * h * h * n_sub * (n_sub + 1)
    moving = np.abs(expected) > 1e-6
    np.testing.assert_allclose((qs[10] - q0)[moving], expected[moving], rtol=0.01, atol=5e-8)
    assert qs[20][1] < qs[10][1] < q0[1]  # joint 2 (upper arm) drops


def test_lockstep_is_deterministic_byte_for_byte():
    with plant("--mode", "lockstep") as p1:
        _, a = lockstep_rollout(p1.port, 200, duty=(0.05, -0.1, 0.02, 0.0, 0.01, 0.0))
    with plant("--mode", "lockstep") as p2:
        _, b = lockstep_rollout(p2.port, 200, duty=(0.05, -0.1, 0.02, 0.0, 0.01, 0.0))
    assert a == b


def test_reconnect_resumes_from_the_same_state():
    down = [0.0, -0.05, 0.0, 0.0, 0.0, 0.0]  # non-zero duty: drives on, joint 2 sinks
    with plant("--mode", "lockstep") as p:
        c = BlockClient(p.port)
        start = c.state()
        for _ in range(50):
            c.send(down)
            last = c.state()
        assert last[0][1] < start[0][1]
        c.close()
        p.wait_for_stderr("disconnected")
        c2 = BlockClient(p.port)
        first = c2.state()
        np.testing.assert_array_equal(first[0], last[0])
        c2.send(down)
        assert c2.state()[0][1] < first[0][1]
        c2.close()


def test_second_controller_is_refused_and_the_first_undisturbed():
    with plant("--mode", "lockstep") as p:
        c = BlockClient(p.port)
        c.state()
        intruder = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        assert intruder.recv(100) == b""  # closed at once (raw mode has no text channel)
        intruder.close()
        p.wait_for_stderr(r"refused controller .* is already connected")
        c.send([0.0] * 6)
        c.state()
        c.close()


def test_second_controller_gets_a_refuse_frame_in_framed_mode():
    with plant("--mode", "lockstep", "--wire", "framed") as p:
        first = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        d1 = Decoder(FrameKind.STATE, 6, "framed")
        d1.feed(first.recv(200))
        assert isinstance(d1.next_frame(), HelloFrame)
        second = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        d = Decoder(FrameKind.STATE, 6, "framed")
        data = b""
        while chunk := second.recv(4096):
            data += chunk
        d.feed(data)
        f = d.next_frame()
        assert isinstance(f, RefuseFrame)
        assert "already connected" in f.reason
        first.close()
        second.close()


def test_duty_out_of_range_is_rejected_and_the_connection_kept():
    with plant("--mode", "lockstep") as p:
        c = BlockClient(p.port)
        c.state()
        c.send([0.2] * 6)
        assert np.abs(c.state()[1]).max() > 0  # drives on: torque applied
        c.send([0.0, 1.5, 0.0, 0.0, 0.0, 0.0])
        q, tau = c.state()
        assert np.all(tau == 0.0)  # rejected: drives disabled for that period
        c.send([float("nan")] + [0.0] * 5)
        q, tau = c.state()
        assert np.all(tau == 0.0)
        c.send([0.2] * 6)
        assert np.abs(c.state()[1]).max() > 0  # valid commands re-enable the drives
        c.close()
        line = p.wait_for_stderr(r"duty\[1\] \(joint 2\) = 1\.5 is outside \[-1, 1\]")
        assert "drives disabled" in line
        p.wait_for_stderr(r"duty\[0\] is nan")


@pytest.mark.parametrize("garbage,why", [
    (struct.pack(">6f", 0.5, 0.5, 0.5, 0.5, 0.5, 0.5), "big-endian"),
    (struct.pack("<6f", 1e20, 0, 0, 0, 0, 0), "implausible"),
])
def test_undecodable_stream_closes_with_the_reason(garbage, why):
    with plant("--mode", "lockstep") as p:
        c = BlockClient(p.port)
        c.state()
        c.s.sendall(garbage)
        with pytest.raises((EOFError, ConnectionResetError)):
            c.state()
        p.wait_for_stderr(why)
        # the plant survives and serves the next controller
        c2 = BlockClient(p.port)
        c2.state()
        c2.close()


def test_lockstep_step_timeout_closes_a_silent_controller():
    with plant("--mode", "lockstep", "--step-timeout", "0.3") as p:
        c = BlockClient(p.port)
        c.state()
        t0 = time.monotonic()
        with pytest.raises(EOFError):
            c.state()  # we never send a command
        waited = time.monotonic() - t0
        assert 0.25 < waited < 3.0
        p.wait_for_stderr(r"no command for 0\.3 s in lockstep")


def test_realtime_streams_at_1khz_and_the_watchdog_trips_after_50_ms(tmp_path):
    stats = tmp_path / "stats.json"
    with plant("--mode", "realtime", "--wire", "framed", "--stats", str(stats)) as p:
        s = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        dec = Decoder(FrameKind.STATE, 6, "framed")
        s.sendall(encode(HelloFrame(6, 0.001, "realtime", 2), "framed"))
        frames = []

        def pump(until):
            while time.monotonic() < until:
                dec.feed(s.recv(65536))
                while isinstance(f := dec.next_frame(), (StateFrame, HelloFrame)):
                    if isinstance(f, StateFrame):
                        frames.append((time.monotonic(), f))

        t0 = time.monotonic()
        seq = 0
        # 0.3 s of commands at ~1 kHz, enable flag set, a non-zero duty (all-zero would
        # keep the drives off: standstill brake)
        while time.monotonic() - t0 < 0.3:
            t_last = time.monotonic()
            s.sendall(encode(CommandFrame([0.01] + [0.0] * 5, seq=seq, flags=1), "framed"))
            seq += 1
            pump(time.monotonic() + 0.001)
        assert frames[-1][1].drives_enabled
        pump(t_last + 0.4)
        s.close()
        assert p.stop(signal.SIGTERM) == 0
    # one state frame per millisecond of simulated time; a slow reader loses frames
    # (latest-value semantics) but never sees them bunched or late-stamped
    steps = np.diff([f.sim_time_s for _, f in frames])
    assert np.median(steps) == pytest.approx(0.001, abs=1e-6)
    np.testing.assert_allclose(steps / 0.001, np.round(steps / 0.001), atol=1e-6)
    off = next(t for t, f in frames if t > t_last and not f.drives_enabled)
    assert 0.045 < off - t_last < 0.25  # 50 ms watchdog (+ scheduling on a loaded CI machine)
    assert "drive watchdog: no valid command for" in p.stderr
    # the trip is logged with its time on the machine's monotonic clock (hil bench soak pairs
    # it with its probe of the CPU): after the last command, before the frame that showed it
    (when,), = json.loads(stats.read_text())["watchdog_events"]
    assert t_last + 0.045 < when <= off


def test_sigterm_exits_cleanly_and_writes_stats(tmp_path):
    stats = tmp_path / "stats.json"
    p = plant("--mode", "lockstep", "--stats", str(stats))
    c = BlockClient(p.port)
    c.state()
    for _ in range(10):
        c.send([0.0] * 6)
        c.state()
    assert p.stop(signal.SIGTERM) == 0
    data = json.loads(stats.read_text())
    assert data["steps"] == 10 and data["commands"] == 10 and data["connections"] == 1
    assert "drives disabled" in p.stderr
    c.close()


def test_bad_flag_value_is_one_line_without_traceback(tmp_path):
    from hil_tests.programs import program
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[plant]\nfriction = 'sticky'\n")
    p = program("plant_server", "--config", str(cfg))
    assert p.wait() == 2
    assert "plant.friction = 'sticky': expected one of 'none', 'viscous_coulomb', 'lugre'" in p.stderr
    assert "Traceback" not in p.stderr


def test_framed_lockstep_ignores_a_duplicated_command(tmp_path):
    stats = tmp_path / "stats.json"
    p = plant("--mode", "lockstep", "--wire", "framed", "--stats", str(stats))
    s, next_state = framed_lockstep_client(p.port)
    first = next_state()
    cmd = encode(CommandFrame([0.1] * 6, seq=0, ack=first.seq, flags=1), "framed")
    s.sendall(cmd + cmd)  # the same command twice
    second = next_state()
    s.sendall(encode(CommandFrame([0.1] * 6, seq=1, ack=second.seq, flags=1), "framed"))
    third = next_state()
    assert (second.seq, third.seq) == (first.seq + 1, first.seq + 2)  # one step per command
    s.close()
    assert p.stop() == 0
    data = json.loads(stats.read_text())
    assert data["commands_duplicated"] == 1 and data["steps"] == 2


# ---------------------------------------------------------------- safe states over TCP
def framed_lockstep_client(port):
    """Framed lockstep peer: hello exchange; returns (socket, next_state())."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    dec = Decoder(FrameKind.STATE, 6, "framed")
    s.sendall(encode(HelloFrame(6, 0.001, "lockstep", 2), "framed"))

    def next_state():
        while True:
            f = dec.next_frame()
            if isinstance(f, StateFrame):
                return f
            if not isinstance(f, HelloFrame):
                dec.feed(s.recv(4096))
    return s, next_state


@pytest.mark.parametrize("wire", ["raw", "framed"])
def test_lockstep_zero_duty_keeps_the_arm_on_its_brakes_over_tcp(wire):
    """INIT_CHECK-like: 3 s of exact zero duty (framed: drives-enable flag set); the old
    plant read them as valid commands, released the brakes and joint 2 fell to its stop."""
    with plant("--mode", "lockstep", "--wire", wire) as p:
        if wire == "raw":
            c = BlockClient(p.port)
            q0 = c.state()[0]
            qs = []
            for _ in range(3000):
                c.send([0.0] * 6)
                qs.append(c.state()[0])
            c.close()
        else:
            s, next_state = framed_lockstep_client(p.port)
            f = next_state()
            q0, qs = f.q_rad, []
            for k in range(3000):
                s.sendall(encode(CommandFrame([0.0] * 6, seq=k, ack=f.seq, flags=1), "framed"))
                f = next_state()
                assert not f.drives_enabled
                qs.append(f.q_rad)
            s.close()
    assert np.abs(np.array(qs) - q0).max() < 1e-3


def test_realtime_zero_duty_keeps_the_arm_on_its_brakes_over_tcp():
    with plant("--mode", "realtime") as p:
        c = BlockClient(p.port)
        q0 = c.state()[0]
        qs = []
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            c.send([0.0] * 6)
            qs.append(c.state()[0])
        c.close()
    assert len(qs) > 10  # round trips in 1 s (about 1000; far fewer on a loaded machine)
    assert np.abs(np.array(qs) - q0).max() < 1e-3
    assert "drives enabled" not in p.stderr


def _read_until_closed(s):
    data = b""
    try:
        while chunk := s.recv(65536):
            data += chunk
    except ConnectionResetError:
        pass
    return data


def _first_state_within(port, t0, limit_s):
    """Connect until a controller gets its first state frame (a refused one is closed at
    once); return the seconds since t0."""
    while True:
        assert time.monotonic() - t0 < limit_s, f"no controller served within {limit_s} s"
        c = BlockClient(port)
        try:
            c.state()
            return time.monotonic() - t0
        except (EOFError, ConnectionResetError):
            time.sleep(0.01)
        finally:
            c.close()


def test_a_flooding_lockstep_client_is_closed_and_the_next_served_within_1_s(tmp_path):
    stats = tmp_path / "stats.json"
    p = plant("--mode", "lockstep", "--stats", str(stats))
    try:
        flood = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        blob = struct.pack("<6f", *[0.0] * 6) * 20_000  # 480 kB of commands, never reading

        def pump():
            try:
                flood.sendall(blob)
            except OSError:
                pass

        t0 = time.monotonic()
        pusher = threading.Thread(target=pump, daemon=True)
        pusher.start()
        served_s = _first_state_within(p.port, t0, 1.0)
        line = p.wait_for_stderr("controller ran ahead in lockstep")
        assert "expected exactly one" in line and "send command k only after receiving state k" in line
        _read_until_closed(flood)  # the flooder is closed
        flood.close()
        pusher.join(5)
        assert p.stop() == 0
    finally:
        p.kill()
    assert served_s < 1.0
    data = json.loads(stats.read_text())
    assert data["steps"] == 0  # nothing the flooder queued was stepped
    assert "socket.send() raised exception" not in p.stderr
    assert "Traceback" not in p.stderr


def test_a_framed_client_without_hello_is_closed_after_the_hello_timeout(tmp_path):
    cfg = tmp_path / "hello.toml"
    cfg.write_text("[plant]\nhello_timeout_s = 0.3\n")
    with plant("--mode", "lockstep", "--wire", "framed", "--config", str(cfg)) as p:
        s = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        t0 = time.monotonic()
        data = _read_until_closed(s)  # we never send our hello
        waited = time.monotonic() - t0
        s.close()
        d = Decoder(FrameKind.STATE, 6, "framed")
        d.feed(data)
        assert isinstance(d.next_frame(), HelloFrame)
        refuse = d.next_frame()
        assert isinstance(refuse, RefuseFrame)
        assert "no hello from controller" in refuse.reason and "within 0.3 s" in refuse.reason
        assert 0.25 < waited < 3.0
        # the slot is free: a controller that says hello is served
        s2, next_state = framed_lockstep_client(p.port)
        assert next_state().seq == 0
        s2.close()


def test_a_silent_realtime_client_is_closed_after_the_idle_timeout(tmp_path):
    cfg = tmp_path / "idle.toml"
    cfg.write_text("[plant]\nidle_timeout_s = 0.3\n")
    with plant("--mode", "realtime", "--config", str(cfg)) as p:
        s = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        t0 = time.monotonic()
        data = _read_until_closed(s)  # state frames stream in; we never send a command
        waited = time.monotonic() - t0
        s.close()
        assert len(data) >= 48 * 10  # it was served (1 kHz; fewer on a loaded machine)
        assert 0.25 < waited < 3.0
        p.wait_for_stderr(r"no valid command from controller .* for 0\.3 s in realtime")
        c = BlockClient(p.port)
        c.state()  # the slot is free
        c.close()


def test_plant_stats_stay_bounded_however_long_the_run():
    from plant_server.server import DISCONNECTS_KEPT, PlantStats
    st = PlantStats()
    for i in range(1000):
        st.add_disconnect({"t_s": float(i), "peer": "127.0.0.1:1", "reason": f"r{i}"})
        st.physics_lateness.add(1e-5 * (i % 7))
    d = st.as_dict()
    assert len(d["disconnects"]) == DISCONNECTS_KEPT == 50
    assert d["disconnects"][-1]["reason"] == "r999" and d["disconnects"][0]["reason"] == "r950"
    assert d["disconnects_dropped"] == 950
    assert d["physics_lateness_us"]["count"] == 1000
    json.dumps(d)  # what --stats writes


def _recv_exact(sock, n):
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        assert chunk, f"closed after {len(buf)} of {n} bytes"
        buf += chunk
    return buf


def test_a_lockstep_client_one_command_ahead_is_closed_with_the_reason():
    with plant("--mode", "lockstep") as p:
        s = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        _recv_exact(s, 48)                                   # state 0
        cmd = struct.pack("<6f", 0.01, 0, 0, 0, 0, 0)
        s.sendall(cmd)                                       # command 0 and, before state 1
        s.sendall(cmd)                                       # has come back, command 1
        data = _read_until_closed(s)
        s.close()
        line = p.wait_for_stderr("controller ran ahead in lockstep")
        assert "expected exactly one" in line            # both paths: one read or two
        assert len(data) <= 48                               # at most the state it had earned


def test_a_lockstep_client_trickling_bytes_is_closed_at_the_step_timeout(tmp_path):
    cfg = tmp_path / "step.toml"
    cfg.write_text("[plant]\nstep_timeout_s = 0.5\n")
    with plant("--mode", "lockstep", "--config", str(cfg)) as p:
        s = socket.create_connection(("127.0.0.1", p.port), timeout=5)
        _recv_exact(s, 48)
        t0 = time.monotonic()
        s.settimeout(0.3)
        closed = False
        for _ in range(20):                                  # one byte every 0.3 s: never a command
            try:
                s.sendall(b"\x00")
                if s.recv(100) == b"":
                    closed = True
                    break
            except socket.timeout:
                continue
            except OSError:
                closed = True
                break
        waited = time.monotonic() - t0
        s.close()
        assert closed and waited < 2.0, waited
        assert "step timeout" in p.wait_for_stderr("no command for 0.5 s")
