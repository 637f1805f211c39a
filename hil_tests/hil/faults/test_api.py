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
     "toxicity = 'often' is not a number: expected a probability in [0, 1]"),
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
    ok = await asyncio.to_thread(raw_request, addr, b"GET /faults HTTP/1.1\r\n\r\n")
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
