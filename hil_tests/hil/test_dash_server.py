"""The tuning page's server over real loopback sockets, in front of a real admin endpoint
(controller_target.admin.AdminServer serviced by a firmware thread, as in its own tests):
the page and its assets, the CSRF token, the session token kept server-side, bad input,
and the Host / Origin checks."""

from __future__ import annotations

import http.client
import json
import re
import time

import pytest

from hil.dash.server import (MAX_BODY_BYTES, PageTokens, DashServer, host_allowed,
                             origin_allowed, split_host)
from hil_tests.controller_target.test_admin import TOKEN, Rig


@pytest.mark.parametrize("host, ok", [
    ("127.0.0.1:8080", True), ("localhost:8080", True), ("LOCALHOST:8080", True),
    ("[::1]:8080", True), ("127.0.0.2:8080", True),
    ("127.0.0.1:8081", False), ("127.0.0.1", False), ("evil.example:8080", False),
    ("localhost.evil.example:8080", False), ("::1:8080", False), ("", False), (None, False),
    ("[::1:8080", False), ("localhost:80x", False),
    # DNS rebinding: names that merely start like a loopback address
    ("127.0.0.1.nip.io:8080", False), ("127.evil.example:8080", False)])
def test_host_must_be_a_loopback_name_with_our_port(host, ok):
    assert host_allowed(host, 8080, "127.0.0.1") is ok


def test_a_non_loopback_bind_address_is_its_own_allowed_name():
    assert host_allowed("192.168.1.5:8080", 8080, "192.168.1.5")
    assert not host_allowed("192.168.1.6:8080", 8080, "192.168.1.5")


@pytest.mark.parametrize("origin, ok", [
    (None, True), ("http://127.0.0.1:8080", True), ("http://localhost:8080", True),
    ("https://127.0.0.1:8080", False), ("http://127.0.0.1:9090", False), ("null", False),
    ("http://evil.example", False), ("http://evil.example:8080", False), ("", False),
    ("http://127.0.0.1.nip.io:8080", False)])
def test_origin_is_absent_or_our_own(origin, ok):
    assert origin_allowed(origin, 8080, "127.0.0.1") is ok


def test_split_host():
    assert split_host("[::1]:80") == ("::1", 80) and split_host("a:1") == ("a", 1)
    assert split_host("a") == ("a", None) and split_host(":80") is None


def test_page_tokens_expire_oldest_first():
    tokens = PageTokens(keep=3)
    issued = [tokens.issue() for _ in range(4)]
    assert len(set(issued)) == 4 and len(issued[0]) >= 32
    assert not tokens.valid(issued[0]) and all(tokens.valid(t) for t in issued[1:])
    assert not tokens.valid("") and not tokens.valid(None) and not tokens.valid(issued[1][:-1])


# ---------------------------------------------------------------------- over HTTP
class Page:
    """An HTTP client of the dash server: loads the page once, keeps its CSRF token."""

    def __init__(self, dash: DashServer) -> None:
        self.dash = dash
        status, headers, body = self.raw("GET", "/")
        assert status == 200 and headers["Content-Type"].startswith("text/html")
        self.html = body.decode()
        self.csrf = re.search(r'name="dash-csrf" content="([^"]+)"', self.html).group(1)

    def raw(self, method, path, body=None, headers=None):
        c = http.client.HTTPConnection("127.0.0.1", self.dash.port, timeout=10)
        try:
            h = {"Host": f"127.0.0.1:{self.dash.port}", **(headers or {})}
            h = {k: v for k, v in h.items() if v is not None}
            c.request(method, path, body=body, headers=h)
            r = c.getresponse()
            return r.status, dict(r.getheaders()), r.read()
        finally:
            c.close()

    def api(self, method, path, body=None, headers=None):
        h = {"X-Dash-Token": self.csrf, **(headers or {})}
        if body is not None and not isinstance(body, bytes):
            body = json.dumps(body).encode()
            h.setdefault("Content-Type", "application/json")
        status, _, data = self.raw(method, path, body, h)
        return status, json.loads(data)

    def state(self):
        status, view = self.api("GET", "/api/state?since=0")
        assert status == 200
        return view


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def token_file(tmp_path):
    p = tmp_path / "admin.token"
    p.write_text(TOKEN + "\n")
    p.chmod(0o600)
    return p


@pytest.fixture
def dash(rig, token_file):
    d = DashServer(rig.address, port=0, token_file=token_file).start()
    yield d
    d.stop()


def wait_for(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


def test_the_page_and_its_assets_are_served_from_the_package(dash):
    page = Page(dash)
    for src in re.findall(r'(?:src|href)="(/assets/[^"]+)"', page.html):
        status, headers, body = page.raw("GET", src)
        assert status == 200 and len(body) > 100, src
        assert headers["Content-Type"].split(";")[0] in ("text/javascript", "text/css")
        assert headers["X-Content-Type-Options"] == "nosniff"
    assert "uPlot.iife.min.js" in page.html and "http" not in page.html.split("<body>")[1]
    assert page.raw("GET", "/assets/../server.py")[0] == 404
    assert page.raw("GET", "/assets/VENDORED.md")[0] == 404
    assert page.raw("GET", "/assets/index.html")[0] == 404
    assert Page(dash).csrf != page.csrf     # one token per page load


def test_state_shows_the_controllers_gains_and_trace(dash, rig):
    page = Page(dash)
    view = wait_for(lambda: (v := page.state())["status"] and len(v["trace"]["t_s"]) >= 3 and v)
    assert view["status"]["gains"]["kp"] == rig.fw.kp.tolist()
    assert view["error"] is None and view["trace"]["rate_hz"] == pytest.approx(100.0)
    assert all(b - a == pytest.approx(0.01) for a, b in zip(view["trace"]["t_s"], view["trace"]["t_s"][1:]))
    later = page.api("GET", f"/api/state?since={view['trace']['next']}&epoch={view['trace']['epoch']}")[1]
    assert len(later["trace"]["t_s"]) < len(view["trace"]["t_s"]) + 50


def test_a_change_from_the_page_reaches_the_controller_with_the_session_token(dash, rig):
    page = Page(dash)
    wait_for(lambda: page.state()["status"])
    status, reply = page.api("POST", "/api/set", {"kp": {"2": 120}, "smith_delay_s": 0.004})
    assert status == 200 and reply["ok"], reply
    assert reply["applied"]["kp"]["new"][1] == 120.0 and rig.fw.kp[1] == 120.0
    assert TOKEN not in json.dumps(reply)
    wait_for(lambda: page.state()["status"]["gains"]["kp"][1] == 120.0)
    assert page.state()["status"]["gain_changes"] == 1
    status, reply = page.api("POST", "/api/estop", {})
    assert status == 200 and reply["ok"] and reply["state"] in ("ESTOP", "SAFE_STOP")
    assert rig.applied == ["set", "estop"]


def test_without_the_session_token_changes_are_refused_and_estop_still_works(rig, tmp_path):
    d = DashServer(rig.address, port=0, token_file=tmp_path / "missing.token").start()
    try:
        page = Page(d)
        status, reply = page.api("POST", "/api/start", {})
        assert status == 502 and "no token file at" in reply["error"]
        status, reply = page.api("POST", "/api/estop", {})
        assert status == 200 and reply["ok"]
    finally:
        d.stop()
    assert rig.applied == ["estop"]


@pytest.mark.parametrize("body, headers, code, text", [
    (b'{"kp": {"2": 120}}', {"Content-Type": "text/plain"}, 415, "expected application/json"),
    (b'{"kp": {"2": 120}}', {"Content-Type": "application/x-www-form-urlencoded"}, 415, "application/json"),
    (b"kp=120", {"Content-Type": "application/json"}, 400, "body is not JSON"),
    (b"[1, 2]", {"Content-Type": "application/json"}, 400, "must be a JSON object"),
    (b'{"kp": {"2": -5}}', {"Content-Type": "application/json"}, 400, r"kp\[2\] = -5"),
    (b'{"kp": {"9": 5}}', {"Content-Type": "application/json"}, 400, "joint 9 is out of range"),
    (b'{"kp": "high"}', {"Content-Type": "application/json"}, 400, "expected a finite number"),
    (b'{"token": "x", "kp": 1}', {"Content-Type": "application/json"}, 400, "unknown field"),
    (b'{"cmd": "reset"}', {"Content-Type": "application/json"}, 400, "unknown field"),
    (b"{}", {"Content-Type": "application/json"}, 400, "set needs at least one"),
    (b'{"kp": [' + b"1," * MAX_BODY_BYTES + b'1]}', {"Content-Type": "application/json"}, 413,
     "at most 4096 bytes"),
])
def test_bad_set_bodies_get_one_line_and_reach_nothing(dash, rig, body, headers, code, text):
    page = Page(dash)
    wait_for(lambda: page.state()["status"])
    status, reply = page.api("POST", "/api/set", body, headers)
    assert status == code and not reply["ok"] and re.search(text, reply["error"]), reply
    assert rig.applied == []


def test_commands_take_no_fields_and_unknown_paths_are_404(dash, rig):
    page = Page(dash)
    assert page.api("POST", "/api/start", {"token": "x"})[0] == 400
    assert page.api("POST", "/api/launch", {})[0] == 404
    assert page.api("GET", "/api/nothing")[0] == 404
    assert page.api("GET", "/api/state?since=abc")[0] == 400
    assert rig.applied == []


@pytest.mark.parametrize("headers, code", [
    ({"X-Dash-Token": None}, 403),                                 # no page token
    ({"X-Dash-Token": "guessed"}, 403),                            # not one we issued
    ({"Host": "evil.example:{port}"}, 421),                        # DNS rebinding
    ({"Host": "127.0.0.1:1"}, 421),
    ({"Origin": "http://evil.example"}, 403),                      # another site's page
    ({"Origin": "null"}, 403),
    ({"Origin": "http://localhost:{port}", "Sec-Fetch-Site": "cross-site"}, 403),
])
def test_requests_from_elsewhere_are_refused(dash, rig, headers, code):
    page = Page(dash)
    headers = {k: v.format(port=dash.port) if v else v for k, v in headers.items()}
    for method, path, body in (("POST", "/api/estop", {}), ("POST", "/api/set", {"kp": 1}),
                               ("GET", "/api/state", None)):
        status, reply = page.api(method, path, body, headers)
        assert status == code and not reply["ok"], (method, path, reply)
    assert rig.applied == []
    if "Host" in headers:
        assert page.raw("GET", "/", headers=headers)[0] == 421   # not even the page
    ok = page.api("POST", "/api/estop", {}, {"Origin": f"http://localhost:{dash.port}",
                                             "Sec-Fetch-Site": "same-origin"})
    assert ok[0] == 200 and rig.applied == ["estop"]

