"""The admin endpoint over real loopback sockets, with a stand-in executive thread that
services it at a 1 ms "tick boundary" (the firmware core, no plant)."""

from __future__ import annotations

import json
import logging
import socket
import threading
import time

import pytest

from controller_target import admin as admin_mod
from controller_target.admin import MAX_CLIENTS, AdminServer, json_depth_ok
from controller_target.firmware import Firmware
from controller_target.program import nominal_model
from controller_target.trace import TraceRing
from hil_config.schema import from_dict

TOKEN = "s3cret-token"


class Rig:
    """AdminServer + firmware + a thread calling ``service`` every millisecond."""

    def __init__(self) -> None:
        cfg = from_dict({})
        self.fw = Firmware(cfg, nominal_model(cfg))
        self.trace = TraceRing(self.fw.n, cfg.controller.period_s, rate_hz=100)
        self.admin = AdminServer("127.0.0.1", 0, n=self.fw.n, period_s=self.fw.T, token=TOKEN,
                                 trace=self.trace)
        self.admin.start()
        self.applied: list = []
        self.ticks = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _apply(self, req):
        self.applied.append(req.cmd)
        return self.fw.apply_admin(req)

    def _loop(self) -> None:
        k = 0
        while not self._stop.is_set():
            self.fw.tick(k, k * self.fw.T, None)
            self.trace.maybe_add(k, k * self.fw.T, self.fw.state, self.fw.q_ref, self.fw.q,
                                 self.fw.duty)
            self.admin.service(self._apply, lambda: {"firmware": self.fw.snapshot()})
            self.ticks = k = k + 1
            time.sleep(0.001)

    @property
    def address(self):
        return ("127.0.0.1", self.admin.bound_port)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.admin.stop()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def connect(rig) -> socket.socket:
    s = socket.create_connection(rig.address, timeout=5)
    return s


def ask(s: socket.socket, req) -> dict:
    data = req if isinstance(req, bytes) else json.dumps(req).encode() + b"\n"
    s.sendall(data)
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(65536)
        assert chunk, f"connection closed before a reply to {data[:60]!r}"
        buf += chunk
    return json.loads(buf)


def request(rig, req) -> dict:
    with connect(rig) as s:
        return ask(s, req)


def test_changes_need_the_token_and_estop_does_not(rig):
    for cmd in ("set", "start", "stop", "reset"):
        req = {"cmd": cmd, **({"kp": 50} if cmd == "set" else {})}
        r = request(rig, req)
        assert not r["ok"] and "needs the session token" in r["error"], (cmd, r)
        r = request(rig, {**req, "token": "wrong"})
        assert not r["ok"] and "wrong session token" in r["error"], (cmd, r)
    assert rig.applied == []              # nothing reached the control thread
    r = request(rig, {"cmd": "set", "kp": {"2": 120}, "token": TOKEN})
    assert r["ok"] and r["applied"]["kp"]["new"][1] == 120.0
    r = request(rig, {"cmd": "estop"})    # no token: the red button always works
    assert r["ok"] and r["state"] in ("ESTOP", "SAFE_STOP")
    assert rig.applied == ["set", "estop"]


def test_status_shows_a_change_at_once(rig):
    with connect(rig) as s:
        assert ask(s, {"cmd": "set", "kd": 7, "token": TOKEN})["ok"]
        st = ask(s, {"cmd": "status"})
        assert st["ok"] and st["gains"]["kd"] == [7.0] * 6 and st["gain_changes"] == 1


def test_a_browser_style_post_is_refused_before_its_body(rig):
    # what a web page's fetch(..., {method: "POST", mode: "no-cors", body}) sends
    body = b'{"cmd": "estop"}\n'
    http = (b"POST / HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: http://evil.example\r\n"
            b"Content-Type: text/plain\r\nContent-Length: %d\r\n\r\n" % len(body)) + body
    with connect(rig) as s:
        r = ask(s, http)
        assert not r["ok"] and "not HTTP" in r["error"]
        assert s.recv(100) == b""          # closed: the body line was never read
    time.sleep(0.05)
    assert rig.applied == [] and rig.fw.state.value == "BOOT"


def test_deep_nesting_and_long_lines_get_an_error_not_a_crash(rig):
    with connect(rig) as s:
        r = ask(s, b"[" * 4000 + b"\n")   # 15000 would be refused for its length alone
        assert not r["ok"] and "nests JSON deeper" in r["error"]
        assert ask(s, {"cmd": "status"})["ok"]      # the connection still serves
    with connect(rig) as s:
        r = ask(s, b'{"cmd": "status", "x": "' + b"a" * 10000 + b'"}\n')
        assert not r["ok"] and "longer than" in r["error"]
    assert request(rig, {"cmd": "status"})["ok"]   # and the server too
    assert json_depth_ok(b'{"cmd": "set", "kp": {"2": 1}, "cause": "[[[[[[["}')
    assert not json_depth_ok(b'[[[[[1]]]]]')


def test_fifty_idle_connections_do_not_stop_an_estop(rig):
    idle = [connect(rig) for _ in range(50)]
    try:
        time.sleep(0.2)
        assert rig.admin.clients <= MAX_CLIENTS
        r = request(rig, {"cmd": "estop"})
        assert r["ok"] and r["state"] in ("ESTOP", "SAFE_STOP")
    finally:
        for s in idle:
            s.close()


def test_an_idle_connection_is_closed_with_the_reason(rig, monkeypatch):
    monkeypatch.setattr(admin_mod, "IDLE_TIMEOUT_S", 0.2)
    with connect(rig) as s:
        s.settimeout(5)
        line = s.recv(4096)
        assert b"idle for 0.2 s" in line
        assert s.recv(100) == b""


def test_bad_values_name_the_field_and_are_not_applied(rig):
    for req, text in (({"cmd": "set", "kp": {"9": 1}}, "out of range"),
                      ({"cmd": "set", "kp": True}, "expected a finite number"),
                      ({"cmd": "set", "kp": "20"}, "expected a finite number"),
                      ({"cmd": "set", "smith_delay_s": -1}, "expected seconds"),
                      ({"cmd": "launch"}, "unknown cmd"),
                      ({"cmd": "trace", "since": -1}, "expected a sample index")):
        r = request(rig, {**req, "token": TOKEN})
        assert not r["ok"] and text in r["error"], (req, r)
    assert rig.applied == []


def test_trace_serves_decimated_rows_after_an_index(rig):
    time.sleep(0.3)
    r = request(rig, {"cmd": "trace", "since": 0})
    assert r["ok"] and r["rate_hz"] == pytest.approx(100.0) and r["next"] >= 2
    assert len(r["t_s"]) == r["next"] - r["first"] and len(r["q_rad"][0]) == 6
    assert all(b - a == pytest.approx(0.01) for a, b in zip(r["t_s"], r["t_s"][1:]))
    again = request(rig, {"cmd": "trace", "since": r["next"]})
    assert again["first"] == r["next"]


def test_a_status_flood_costs_the_loop_one_snapshot_per_tick(rig):
    calls = {"n": 0}
    real = rig.fw.snapshot

    def counting():
        calls["n"] += 1
        return real()
    rig.fw.snapshot = counting
    socks = [connect(rig) for _ in range(4)]
    ticks0 = rig.ticks
    replies = 0
    for _ in range(100):
        for s in socks:
            s.sendall(b'{"cmd": "status"}\n')
        for s in socks:
            buf = b""
            while not buf.endswith(b"\n"):
                buf += s.recv(65536)
            replies += 1
    ticks = rig.ticks - ticks0
    for s in socks:
        s.close()
    assert replies == 400
    assert calls["n"] <= ticks + 1       # never more than one snapshot per tick boundary


def test_values_json_allows_but_python_cannot_use_get_a_reply(rig):
    with connect(rig) as s:
        r = ask(s, b'{"cmd": "set", "kp": 1' + b"0" * 400 + b', "token": "' + TOKEN.encode()
                + b'"}\n')
        assert not r["ok"] and "kp" in r["error"]
        r = ask(s, b'{"cmd": "set", "kp": 1, "token": "\\ud800"}\n')
        assert not r["ok"] and "wrong session token" in r["error"]
        r = ask(s, b'{"cmd": "estop", "cause": "\\ud800 pressed"}\n')
        assert r["ok"]
    assert rig.applied == ["estop"]


def test_stopping_with_clients_connected_prints_no_traceback(caplog):
    """The session ends while one client idles and another has just asked for a status
    with the loop stopped: the admin thread closes both quietly. (Python 3.11's stream
    callback calls ``exception()`` on a cancelled handler task and the event loop logged
    that CancelledError with its traceback on the controller's stderr.)"""
    r = Rig()
    idle = connect(r)
    waiting = connect(r)
    try:
        ask(idle, {"cmd": "status"})          # both handlers are running
        r._stop.set()
        r._thread.join(2)                     # no more tick boundaries
        waiting.sendall(b'{"cmd": "status"}\n')
        time.sleep(0.02)
        with caplog.at_level(logging.DEBUG, logger="asyncio"):
            r.admin.stop()
        assert not r.admin._thread.is_alive()
        assert [rec.getMessage() for rec in caplog.records if rec.name == "asyncio"] == []
        for s in (idle, waiting):             # closed, not left open (a reply may come first)
            s.settimeout(5)
            while s.recv(4096):
                pass
    finally:
        idle.close()
        waiting.close()
