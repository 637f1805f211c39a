"""The control API: routing and validation without sockets, then over HTTP on port 0."""

from __future__ import annotations

import asyncio
import json
import socket

import pytest

from hil.faults import api as api_mod
from hil.faults.api import (ApiError, ControlAPI, ControlClient, ControlError, encode_response,
                            parse_request_head)
from hil.faults.proxy import FaultProxy, ProxyConfig

pytestmark = pytest.mark.timeout(20)


@pytest.fixture
def api():
    return ControlAPI(FaultProxy(ProxyConfig(control=None)))


def call(api, method, path, obj=None):
    body = b"" if obj is None else obj if isinstance(obj, bytes) else json.dumps(obj).encode()
    return api.handle(method, path, body)


def test_add_list_update_remove_reset(api):
    status, reply = call(api, "POST", "/faults", {"type": "latency", "stream": "downstream",
                                                  "attributes": {"ms": 20}})
    assert status == 201 and reply["fault"]["name"] == "latency_downstream"
    assert reply["fault"]["attributes"] == {"ms": 20.0, "jitter_ms": 0.0}
    assert reply["fault"]["state"] == "active"
    call(api, "POST", "/faults", {"type": "stall", "stream": "upstream", "start_s": 2,
                                  "duration_s": 0.1, "name": "s1"})
    status, reply = call(api, "GET", "/faults")
    assert status == 200 and [f["name"] for f in reply["faults"]] == ["latency_downstream", "s1"]
    assert reply["faults"][1]["state"] == "pending"
    status, reply = call(api, "POST", "/faults/latency_downstream", {"attributes": {"ms": 40}})
    assert status == 200 and reply["fault"]["attributes"]["ms"] == 40.0
    assert call(api, "GET", "/faults/s1")[1]["fault"]["start_s"] == 2.0
    status, reply = call(api, "DELETE", "/faults/s1")
    assert status == 200 and reply["removed"]["name"] == "s1"
    assert call(api, "POST", "/reset") == (200, {"removed": ["latency_downstream"]})
    assert call(api, "GET", "/faults") == (200, {"faults": []})
    status, stats = call(api, "GET", "/stats")
    assert status == 200 and set(stats["streams"]) == {"upstream", "downstream"}
    assert stats["frame_bytes"] == {"upstream": 24, "downstream": 48}
    status, types = call(api, "GET", "/types")
    assert status == 200 and types["types"]["slicer"]["attributes"]["size"]["default"] == 1


@pytest.mark.parametrize("method, path, body, status, message", [
    ("POST", "/faults", {"type": "lag"}, 400, "unknown fault type 'lag'; expected one of: latency, "),
    ("POST", "/faults", {"type": "latency", "attributes": {"ms": 1, "bytes": 2}}, 400,
     "latency has no attribute 'bytes'; accepted: ms, jitter_ms"),
    ("POST", "/faults", {"type": "corrupt", "attributes": {"probability": 2}}, 400,
     "corrupt attribute probability = 2 is out of range: expected a number in [0, 1] per byte"),
    ("POST", "/faults", {"type": "drop", "toxicity": "often"}, 400,
     'toxicity = "often" is a string: expected a probability in [0, 1]'),
    ("POST", "/faults", b"{not json", 400, "body is not JSON"),
    ("POST", "/faults/nope", {"attributes": {}}, 404, "no fault named 'nope'; the faults are: none"),
    ("DELETE", "/faults/nope", None, 404, "no fault named 'nope'"),
    ("PUT", "/faults", None, 405, "PUT is not allowed on /faults; use GET, POST"),
    ("GET", "/reset", None, 405, "use POST"),
    ("GET", "/toxics", None, 404, "no route GET /toxics; the routes are: GET /faults, POST /faults"),
])
def test_bad_requests_get_a_4xx_that_says_what_to_send(api, method, path, body, status, message):
    got_status, reply = call(api, method, path, body)
    assert got_status == status and message in reply["error"]


def test_a_second_fault_of_the_same_name_is_a_conflict(api):
    call(api, "POST", "/faults", {"type": "blackhole"})
    status, reply = call(api, "POST", "/faults", {"type": "blackhole"})
    assert status == 409 and "'blackhole_downstream' exists already" in reply["error"]


def test_parse_request_head():
    req = parse_request_head(b"POST /faults/a%20b?x=1 HTTP/1.1\r\nHost: x\r\nContent-Length: 12\r\n\r\n")
    assert (req.method, req.path, req.content_length) == ("POST", "/faults/a%20b", 12)
    with pytest.raises(ApiError, match="bad request line 'hello': expected 'METHOD /path HTTP/1.1'"):
        parse_request_head(b"hello\r\n\r\n")
    with pytest.raises(ApiError, match="bad header line 'oops'"):
        parse_request_head(b"GET / HTTP/1.1\r\noops\r\n\r\n")
    with pytest.raises(ApiError, match="Content-Length 'ten' is not a number"):
        parse_request_head(b"GET / HTTP/1.1\r\nContent-Length: ten\r\n\r\n").content_length
    with pytest.raises(ApiError) as exc:
        parse_request_head(b"GET / HTTP/1.1\r\nContent-Length: 999999999\r\n\r\n").content_length
    assert exc.value.status == 413
    assert encode_response(404, {"error": "x"}).startswith(b"HTTP/1.1 404 Not Found\r\n")


# ----------------------------------------------------------------------------- over HTTP
def raw_request(addr, data: bytes) -> bytes:
    with socket.create_connection(addr, timeout=5) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
        return out


async def test_client_round_trip_and_refusals(proxy):
    client = ControlClient(*proxy.control_address)
    fault = await asyncio.to_thread(client.add, "latency:downstream,ms=20,jitter_ms=5")
    assert fault["attributes"] == {"ms": 20.0, "jitter_ms": 5.0}
    assert proxy.faults.get("latency_downstream").spec.attributes["ms"] == 20.0
    assert [f["name"] for f in await asyncio.to_thread(client.list)] == ["latency_downstream"]
    with pytest.raises(ControlError, match=r"the proxy refused POST /faults \(400\): slicer "
                                           r"attribute size = 0 is out of range") as exc:
        await asyncio.to_thread(client.add, {"type": "slicer", "attributes": {"size": 0}})
    assert exc.value.status == 400 and exc.value.exit_code == 2
    assert await asyncio.to_thread(client.clear) == ["latency_downstream"]
    assert (await asyncio.to_thread(client.stats))["connections"]["total"] == 0


async def test_garbage_oversize_and_silent_clients_are_answered_or_closed(proxy, monkeypatch):
    addr = proxy.control_address
    reply = await asyncio.to_thread(raw_request, addr, b"\x00\xffgarbage\r\n\r\n")
    assert reply.startswith(b"HTTP/1.1 400 ") and b"bad request line" in reply
    reply = await asyncio.to_thread(raw_request, addr, b"GET /faults HTTP/1.1\r\nX: "
                                    + b"a" * 20000 + b"\r\n\r\n")
    assert reply.startswith(b"HTTP/1.1 431 ")
    monkeypatch.setattr(api_mod, "REQUEST_TIMEOUT_S", 0.2)
    reply = await asyncio.to_thread(raw_request, addr, b"GET /faults HTTP/1.1\r\n")
    assert reply.startswith(b"HTTP/1.1 408 ")
    ok = await asyncio.to_thread(raw_request, addr, b"GET /faults HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    assert ok.startswith(b"HTTP/1.1 200 ") and ok.endswith(b'{"faults":[]}')


def test_nothing_listening_is_one_clear_error(free_port):
    with pytest.raises(ControlError, match=rf"nothing listens on 127.0.0.1:{free_port} \(connection "
                                           r"refused\): is `hil proxy` running\?") as exc:
        ControlClient("127.0.0.1", free_port, timeout_s=2).list()
    assert exc.value.exit_code == 1


def test_a_port_that_is_not_the_proxy_is_named():
    server = socket.create_server(("127.0.0.1", 0))
    try:
        with pytest.raises(ControlError, match=r"no answer from 127.0.0.1:\d+ within 0.3 s"):
            ControlClient(*server.getsockname(), timeout_s=0.3).list()
    finally:
        server.close()


# ----------------------------------------------------------------------------- who may call
@pytest.mark.parametrize("host", ["localhost", "LOCALHOST:8474", "localhost.", "127.0.0.1",
                                  "127.0.0.1:8474", "127.1.2.3:80", "[::1]", "[::1]:8474"])
def test_loopback_names_are_accepted(host):
    assert api_mod.is_loopback_name(host)


@pytest.mark.parametrize("host", ["evil.example", "127.0.0.1.evil.example", "localhost.evil.example",
                                  "10.0.0.1", "0.0.0.0", "128.0.0.1", "127.0.0.256", "127.0.0",
                                  "127.0.0.1:abc", "127.0.0.1:", "[::2]:8474", "::1", "[::1]x",
                                  "127.0.0.1@evil.example", "", "1.127.0.0.1"])
def test_other_names_are_refused(host):
    assert not api_mod.is_loopback_name(host)


def http(addr, method: str, path: str, headers: dict, body: bytes = b"") -> tuple[int, dict]:
    """One raw HTTP/1.1 request with exactly ``headers`` (plus Content-Length for a body)."""
    head = f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items())
    if body:
        head += f"Content-Length: {len(body)}\r\n"
    reply = raw_request(addr, head.encode() + b"\r\n" + body)
    status_line, _, rest = reply.partition(b"\r\n")
    return int(status_line.split()[1]), json.loads(rest.partition(b"\r\n\r\n")[2])


BLACKHOLE = json.dumps({"type": "blackhole", "stream": "downstream"}).encode()
JSON_HOST = {"Host": "127.0.0.1:8474", "Content-Type": "application/json"}


@pytest.mark.parametrize("headers, body, status, message", [
    # the finding: a web page's "simple" cross-site POST (no preflight) adds a blackhole
    ({"Host": "127.0.0.1:8474", "Origin": "http://evil.example",
      "Content-Type": "text/plain"}, BLACKHOLE, 403,
     "Origin 'http://evil.example' is not a loopback page"),
    ({**JSON_HOST, "Origin": "https://evil.example:8474"}, BLACKHOLE, 403,
     "refuses requests from web pages of other sites"),
    ({**JSON_HOST, "Origin": "null"}, BLACKHOLE, 403, "Origin 'null' is not a loopback page"),
    ({**JSON_HOST, "Origin": "http://127.0.0.1.evil.example"}, BLACKHOLE, 403, "not a loopback page"),
    ({**JSON_HOST, "Host": "evil.example:8474"}, BLACKHOLE, 403,
     "Host 'evil.example:8474' is not a loopback name"),            # DNS rebinding
    ({"Content-Type": "application/json"}, BLACKHOLE, 403, "no Host header: HTTP/1.1 requires one"),
    ({"Host": "127.0.0.1", "Content-Type": "text/plain"}, BLACKHOLE, 415,
     "Content-Type 'text/plain' is not accepted: a request body must be JSON, sent with "
     "Content-Type: application/json"),
    ({"Host": "127.0.0.1"}, BLACKHOLE, 415, "Content-Type none is not accepted"),
    ({"Host": "127.0.0.1", "Content-Type": "application/x-www-form-urlencoded"}, BLACKHOLE, 415,
     "is not accepted"),
    ({**JSON_HOST, "Transfer-Encoding": "chunked"}, b"", 411, "send the body with a Content-Length"),
])
async def test_foreign_callers_and_non_json_bodies_are_refused(proxy, headers, body, status, message):
    got, reply = await asyncio.to_thread(http, proxy.control_address, "POST", "/faults", headers, body)
    assert got == status and message in reply["error"], reply
    assert len(proxy.faults) == 0          # nothing was added


@pytest.mark.parametrize("headers", [
    JSON_HOST, {**JSON_HOST, "Origin": "http://localhost:3000"},
    {**JSON_HOST, "Host": "[::1]:8474", "Origin": "http://[::1]"},
    {**JSON_HOST, "Content-Type": "Application/JSON; charset=utf-8"},
])
async def test_loopback_callers_with_json_bodies_are_served(proxy, headers):
    got, reply = await asyncio.to_thread(http, proxy.control_address, "POST", "/faults", headers,
                                         BLACKHOLE)
    assert got == 201 and reply["fault"]["name"] == "blackhole_downstream"
    # a request without a body needs no Content-Type; a foreign page cannot even read
    got, _ = await asyncio.to_thread(http, proxy.control_address, "GET", "/faults",
                                     {"Host": "localhost"})
    assert got == 200
    got, reply = await asyncio.to_thread(http, proxy.control_address, "POST", "/reset",
                                         {"Host": "localhost", "Origin": "http://evil.example"})
    assert got == 403 and len(proxy.faults) == 1


# ----------------------------------------------------------------------------- JSON types
@pytest.mark.parametrize("obj, message", [
    ({"type": "latency", "attributes": {"ms": "20"}},
     'attributes.ms = "20" is a string: expected a number in [0, 60000] ms'),
    ({"type": "latency", "attributes": {"ms": True}},
     "attributes.ms = true is a boolean: expected a number in [0, 60000] ms"),
    ({"type": "slicer", "attributes": {"size": "4"}},
     'attributes.size = "4" is a string: expected an integer in [1, 65536] bytes'),
    ({"type": "stall", "attributes": {"close": 1}},
     "attributes.close = 1 is a number: expected true or false"),
    ({"type": "stall", "attributes": {"close": "true"}},
     'attributes.close = "true" is a string: expected true or false'),
    ({"type": "drop", "toxicity": False}, "toxicity = false is a boolean: expected a probability"),
    ({"type": "stall", "start_s": "2"}, 'start_s = "2" is a string: expected a number of seconds'),
    ({"type": "stall", "duration_s": [1]}, "duration_s = [1] is an array: expected a number of "
                                           "seconds or null"),
    ({"type": "drop", "name": 7}, "name = 7 is a number: expected a string"),
    ({"type": "drop", "stream": {"up": 1}}, 'stream = {"up": 1} is an object: expected a string'),
    ({"type": "latency", "attributes": "ms=20"},
     'attributes = "ms=20" is a string: expected an object {name: value}'),
    ({"type": "latency", "attributes": None}, "latency needs attribute ms"),   # null: default
    ({"type": ["latency"]}, 'type = ["latency"] is an array: expected a string'),
])
def test_json_values_must_have_their_json_types(api, obj, message):
    status, reply = call(api, "POST", "/faults", obj)
    assert status == 400 and message in reply["error"], reply
    assert call(api, "GET", "/faults") == (200, {"faults": []})


def test_updates_are_typed_by_the_fault_they_change(api):
    call(api, "POST", "/faults", {"type": "stall", "attributes": {"ms": 5}})
    status, reply = call(api, "POST", "/faults/stall_downstream", {"attributes": {"ms": "40"}})
    assert status == 400 and 'attributes.ms = "40" is a string: expected a number' in reply["error"]
    status, reply = call(api, "POST", "/faults/stall_downstream", {"attributes": {"close": 0}})
    assert status == 400 and "attributes.close = 0 is a number: expected true or false" in reply["error"]
    status, reply = call(api, "POST", "/faults/stall_downstream", {"toxicity": "1"})
    assert status == 400 and 'toxicity = "1" is a string' in reply["error"]
    assert call(api, "GET", "/faults/stall_downstream")[1]["fault"]["attributes"] == {
        "ms": 5.0, "close": False}
    status, reply = call(api, "POST", "/faults/stall_downstream",
                         {"attributes": {"ms": 40, "close": True}, "duration_s": None})
    assert status == 200 and reply["fault"]["attributes"] == {"ms": 40.0, "close": True}
    # null means the default, as before
    assert call(api, "POST", "/faults", {"type": "drop", "name": None, "toxicity": None})[0] == 201


# ----------------------------------------------------------------------------- the cap
def test_the_number_of_faults_is_capped():
    proxy = FaultProxy(ProxyConfig(control=None))
    api = ControlAPI(proxy)
    cap = ProxyConfig().max_faults
    assert cap == 32
    for i in range(cap):
        assert call(api, "POST", "/faults", {"type": "drop", "name": f"d{i}"})[0] == 201
    status, reply = call(api, "POST", "/faults", {"type": "drop", "name": "one_more"})
    assert status == 409
    assert reply["error"] == ("the proxy holds 32 faults, the most it accepts (max_faults = 32: "
                              "every chunk passes every fault of its stream); remove one (hil "
                              "fault remove NAME) or all (hil fault clear) before adding 'one_more'")
    assert "exists already" in call(api, "POST", "/faults", {"type": "drop", "name": "d0"})[1]["error"]
    assert call(api, "POST", "/faults/d3", {"toxicity": 0.5})[0] == 200   # updates still work
    call(api, "DELETE", "/faults/d0")
    assert call(api, "POST", "/faults", {"type": "drop", "name": "one_more"})[0] == 201
    assert len(proxy.faults) == cap


def test_the_cap_is_a_setting():
    api = ControlAPI(FaultProxy(ProxyConfig(control=None, max_faults=2)))
    assert [call(api, "POST", "/faults", {"type": t})[0] for t in ("drop", "blackhole")] == [201, 201]
    status, reply = call(api, "POST", "/faults", {"type": "duplicate"})
    assert status == 409 and "holds 2 faults, the most it accepts (max_faults = 2" in reply["error"]
    with pytest.raises(api_mod.FaultError, match=r"max_faults = 0: expected an integer >= 1"):
        ProxyConfig(max_faults=0)
