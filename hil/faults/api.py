"""The proxy's control API: HTTP/1.1 + JSON on 127.0.0.1:8474, shaped like toxiproxy's.

Routes (one request per connection; every reply is a JSON object, errors are
``{"error": "..."}`` naming the value and what is expected)::

    GET    /faults          {"faults": [fault, ...]}
    POST   /faults          add {"type", "stream", "name"?, "toxicity"?, "attributes"?,
                            "start_s"?, "duration_s"?}              -> 201 {"fault": fault}
    GET    /faults/NAME     {"fault": fault}
    POST   /faults/NAME     update {"attributes"?, "toxicity"?, "duration_s"?} -> {"fault": fault}
    DELETE /faults/NAME     {"removed": fault}
    POST   /reset           remove every fault                      -> {"removed": [name, ...]}
    GET    /stats           bytes/frames per direction, connections, counters per fault
    GET    /types           the fault types and their attributes

Three pieces: :class:`ControlAPI` routes (method, path, body) to the proxy with no I/O;
:func:`serve_control` is the asyncio shell around it; :class:`ControlClient` is the
blocking client ``hil fault`` uses (and scripts, and the fault suite).

Who may call it (:meth:`ControlAPI.handle_http`, checked before routing): a web page the
user has open can send requests to 127.0.0.1 too, so a request whose ``Host`` or
``Origin`` is not a loopback name (``localhost``, ``127.0.0.0/8``, ``[::1]``, any port) is
refused with 403 (a missing ``Origin`` is a command-line client; a missing ``Host`` is
refused, HTTP/1.1 requires it), a body that is not ``application/json`` with 415 (a
browser sends ``text/plain`` without asking first), and JSON values must have their JSON
types: ``"ms": "20"`` is a 400 naming the field, the value and the type expected.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import logging
import socket
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any
from urllib.parse import quote, unquote, urlsplit

from hil.errors import UserError

from hil.faults.spec import (FAULT_TYPES, FaultError, FaultExists, FaultLimit, FaultNotFound,
                   FaultSpec, parse_fault_spec)

log = logging.getLogger("hil.proxy")

MAX_HEAD_BYTES = 16 * 1024
MAX_BODY_BYTES = 64 * 1024
REQUEST_TIMEOUT_S = 5.0
REPLY_TIMEOUT_S = 5.0
ROUTES = ("GET /faults", "POST /faults", "GET /faults/NAME", "POST /faults/NAME",
          "DELETE /faults/NAME", "POST /reset", "GET /stats", "GET /types")


LOOPBACK_NAMES = ("localhost", "127.0.0.0/8", "[::1]")
JSON_MEDIA_TYPE = "application/json"


class ApiError(Exception):
    """A request the API refuses: HTTP ``status`` and a message that says what to send."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class ApiRequest:
    method: str
    path: str
    headers: dict

    @property
    def content_length(self) -> int:
        raw = self.headers.get("content-length", "0")
        try:
            n = int(raw)
        except ValueError:
            raise ApiError(400, f"Content-Length {raw!r} is not a number of bytes") from None
        if n < 0:
            raise ApiError(400, f"Content-Length {n} is negative")
        if n > MAX_BODY_BYTES:
            raise ApiError(413, f"body of {n} bytes is too large (at most {MAX_BODY_BYTES})")
        return n


def parse_request_head(head: bytes) -> ApiRequest:
    """Request line and headers (up to the blank line) -> :class:`ApiRequest`, or ApiError(400)."""
    try:
        text = head.decode("latin-1")
    except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes every byte
        raise ApiError(400, "request head is not text") from None
    lines = text.split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
        raise ApiError(400, f"bad request line {lines[0][:80]!r}: expected 'METHOD /path HTTP/1.1'")
    headers = {}
    for line in lines[1:]:
        if not line:
            continue
        key, colon, value = line.partition(":")
        if not colon or not key.strip():
            raise ApiError(400, f"bad header line {line[:80]!r}: expected 'Name: value'")
        headers[key.strip().lower()] = value.strip()
    return ApiRequest(parts[0].upper(), urlsplit(parts[1]).path, headers)


def _json_body(body: bytes) -> Any:
    if not body.strip():
        return {}
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ApiError(400, f"body is not JSON ({exc}); send a JSON object such as "
                            '{"type": "latency", "stream": "downstream", '
                            '"attributes": {"ms": 20}}') from None


# ----------------------------------------------------------------------------- who may call
def is_loopback_name(host: str) -> bool:
    """``localhost``, an IPv4 address in 127.0.0.0/8 or ``[::1]``, with or without a port
    (the form of a Host header or of an Origin's authority)."""
    host = host.strip().lower()
    if host.startswith("["):
        name, bracket, rest = host[1:].partition("]")
        return bool(bracket) and name == "::1" and _is_port_suffix(rest)
    name, _, port = host.partition(":")
    if host.count(":") > 1 or (":" in host and not _is_port_suffix(":" + port)):
        return False
    if name in ("localhost", "localhost."):
        return True
    octets = name.split(".")
    return (len(octets) == 4 and octets[0] == "127"
            and all(o.isdigit() and len(o) <= 3 and int(o) <= 255 for o in octets))


def _is_port_suffix(rest: str) -> bool:
    return rest == "" or (rest.startswith(":") and rest[1:].isdigit() and len(rest) <= 6)


def check_caller(headers: dict, has_body: bool) -> None:
    """ApiError 403 unless Host (required) and Origin (if sent) name this machine's loopback;
    415 unless a body is ``application/json``. ``headers``: lower-case names."""
    host = headers.get("host")
    if host is None:
        raise ApiError(403, "no Host header: HTTP/1.1 requires one; send Host: 127.0.0.1:PORT "
                            "(the control API answers only loopback names: "
                            f"{', '.join(LOOPBACK_NAMES)})")
    if not is_loopback_name(host):
        raise ApiError(403, f"Host {host[:80]!r} is not a loopback name: the control API answers "
                            f"only requests for {', '.join(LOOPBACK_NAMES)} (any port), so that a "
                            "web page cannot reach it through DNS rebinding; connect to "
                            "127.0.0.1 (an ssh tunnel for a remote proxy)")
    origin = headers.get("origin")
    if origin is not None:
        scheme, sep, authority = origin.partition("://")
        if not (sep and scheme.lower() in ("http", "https") and "/" not in authority
                and is_loopback_name(authority)):
            raise ApiError(403, f"Origin {origin[:80]!r} is not a loopback page: the control API "
                                "refuses requests from web pages of other sites (a page could add "
                                "a blackhole); send no Origin header (command-line clients) or one "
                                f"on {', '.join(LOOPBACK_NAMES)}")
    if "transfer-encoding" in headers:
        raise ApiError(411, f"Transfer-Encoding {headers['transfer-encoding'][:40]!r} is not "
                            "supported: send the body with a Content-Length")
    if has_body:
        media = headers.get("content-type", "").partition(";")[0].strip().lower()
        if media != JSON_MEDIA_TYPE:
            got = repr(headers["content-type"][:80]) if "content-type" in headers else "none"
            raise ApiError(415, f"Content-Type {got} is not accepted: a request body must be "
                                f"JSON, sent with Content-Type: {JSON_MEDIA_TYPE}")


# ----------------------------------------------------------------------------- JSON types
def _json_kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    return "an object"


def _expect(field: str, value: Any, ok: bool, expected: str) -> None:
    if not ok:
        raise ApiError(400, f"{field} = {json.dumps(value)[:80]} is {_json_kind(value)}: "
                            f"expected {expected} (a JSON value of that type, not text)")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


SPEC_TYPES = {"name": (lambda v: isinstance(v, str), "a string"),
              "type": (lambda v: isinstance(v, str), "a string"),
              "stream": (lambda v: isinstance(v, str), "a string"),
              "toxicity": (_is_number, "a probability in [0, 1]"),
              "start_s": (_is_number, "a number of seconds"),
              "duration_s": (lambda v: v is None or _is_number(v), "a number of seconds or null"),
              "attributes": (lambda v: isinstance(v, dict), "an object {name: value}")}


def check_json_types(obj: Any, fault_type: str | None = None) -> None:
    """ApiError 400 when a field of a fault (or of an update of a fault of ``fault_type``)
    has the wrong JSON type: numbers are JSON numbers (not strings, not booleans),
    booleans are true/false. Values in range and names known are the spec's business."""
    if not isinstance(obj, dict):
        return  # FaultSpec says what a fault is
    for key, value in obj.items():
        if key in SPEC_TYPES and value is not None:  # null: the default (FaultSpec.from_json)
            ok, expected = SPEC_TYPES[key]
            _expect(key, value, ok(value), expected)
    ftype = FAULT_TYPES.get(fault_type if fault_type is not None else obj.get("type"))
    if ftype is None:
        return
    for key, value in (obj.get("attributes") or {}).items():
        attr = next((a for a in ftype.attrs if a.name == key), None)
        if attr is None:
            continue
        if attr.kind == "bool":
            _expect(f"attributes.{key}", value, isinstance(value, bool), "true or false")
        else:
            _expect(f"attributes.{key}", value, _is_number(value), attr.expected())


class ControlAPI:
    """Routes requests to a proxy: anything with ``add_fault(spec)``, ``update_fault(name,
    changes)``, ``remove_fault(name)``, ``clear_faults()``, ``describe_fault(entry)``,
    ``describe_faults()`` and ``stats()`` (:class:`hil.faults.proxy.FaultProxy`)."""

    def __init__(self, proxy) -> None:
        self.proxy = proxy

    def handle_http(self, req: ApiRequest, body: bytes) -> tuple[int, dict]:
        """An HTTP request: who sent it and how (:func:`check_caller`), then :meth:`handle`."""
        try:
            check_caller(req.headers, bool(body))
        except ApiError as exc:
            return exc.status, {"error": str(exc)}
        return self.handle(req.method, req.path, body)

    def handle(self, method: str, path: str, body: bytes = b"") -> tuple[int, dict]:
        """Route one request (already admitted by :meth:`handle_http`, or in-process)."""
        try:
            return self._route(method.upper(), path, body)
        except ApiError as exc:
            return exc.status, {"error": str(exc)}
        except FaultNotFound as exc:
            return 404, {"error": str(exc)}
        except (FaultExists, FaultLimit) as exc:
            return 409, {"error": str(exc)}
        except FaultError as exc:
            return 400, {"error": str(exc)}

    def _route(self, method: str, path: str, body: bytes) -> tuple[int, dict]:
        parts = [unquote(p) for p in path.strip("/").split("/")] if path.strip("/") else []
        p = self.proxy
        if parts == ["faults"]:
            if method == "GET":
                return 200, {"faults": p.describe_faults()}
            if method == "POST":
                obj = _json_body(body)
                check_json_types(obj)
                entry = p.add_fault(FaultSpec.from_json(obj))
                return 201, {"fault": p.describe_fault(entry)}
            raise self._method(method, path, "GET, POST")
        if len(parts) == 2 and parts[0] == "faults":
            name = parts[1]
            if method == "GET":
                return 200, {"fault": p.describe_fault(p.faults.get(name))}
            if method == "POST":
                changes = _json_body(body)
                check_json_types(changes, p.faults.get(name).spec.type)
                return 200, {"fault": p.describe_fault(p.update_fault(name, changes))}
            if method == "DELETE":
                return 200, {"removed": p.describe_fault(p.remove_fault(name))}
            raise self._method(method, path, "GET, POST, DELETE")
        if parts == ["reset"]:
            if method != "POST":
                raise self._method(method, path, "POST")
            return 200, {"removed": [e.spec.name for e in p.clear_faults()]}
        if parts == ["stats"]:
            if method != "GET":
                raise self._method(method, path, "GET")
            return 200, p.stats()
        if parts == ["types"]:
            if method != "GET":
                raise self._method(method, path, "GET")
            return 200, {"types": {name: t.to_json() for name, t in FAULT_TYPES.items()}}
        raise ApiError(404, f"no route {method} {path}; the routes are: {', '.join(ROUTES)}")

    @staticmethod
    def _method(method: str, path: str, allowed: str) -> ApiError:
        return ApiError(405, f"{method} is not allowed on {path}; use {allowed}")


def encode_response(status: int, obj: dict) -> bytes:
    body = json.dumps(obj, separators=(",", ":")).encode()
    try:
        reason = HTTPStatus(status).phrase
    except ValueError:  # pragma: no cover
        reason = "Status"
    head = (f"HTTP/1.1 {status} {reason}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n")
    return head.encode("latin-1") + body


async def _serve_one(api: ControlAPI, reader: asyncio.StreamReader,
                     writer: asyncio.StreamWriter) -> None:
    try:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), REQUEST_TIMEOUT_S)
            req = parse_request_head(head)
            body = await asyncio.wait_for(reader.readexactly(req.content_length), REQUEST_TIMEOUT_S)
            status, obj = api.handle_http(req, body)
        except asyncio.LimitOverrunError:
            status, obj = 431, {"error": f"request head longer than {MAX_HEAD_BYTES} bytes"}
        except asyncio.TimeoutError:
            status, obj = 408, {"error": f"no complete request within {REQUEST_TIMEOUT_S:g} s"}
        except ApiError as exc:
            status, obj = exc.status, {"error": str(exc)}
        except asyncio.IncompleteReadError:
            return  # the client left mid-request: nobody to answer
        except Exception as exc:  # a bug must not take the proxy down
            log.exception("control request failed")
            status, obj = 500, {"error": f"internal error: {exc}"}
        writer.write(encode_response(status, obj))
        await asyncio.wait_for(writer.drain(), REPLY_TIMEOUT_S)
    except asyncio.TimeoutError:
        writer.transport.abort()  # a client that does not read its reply
    except (ConnectionError, OSError):
        pass
    finally:
        writer.close()


async def serve_control(api: ControlAPI, host: str, port: int) -> asyncio.Server:
    """Listen for control requests on ``host:port`` (0 = any free port)."""
    return await asyncio.start_server(lambda r, w: _serve_one(api, r, w), host, port,
                                      limit=MAX_HEAD_BYTES, reuse_address=True)


# ----------------------------------------------------------------------------- client
class ControlError(UserError):
    """The control API could not be reached or refused the request (``status``; 0 if no
    answer)."""

    def __init__(self, message: str, status: int = 0) -> None:
        super().__init__(message, exit_code=1 if status == 0 else 2)
        self.status = status


class ControlClient:
    """Blocking client of the control API::

        c = ControlClient("127.0.0.1", 8474)
        c.add(FaultSpec("latency", "downstream", {"ms": 20}))   # or a dict, or a spec string
        c.update("latency_downstream", attributes={"ms": 40})
        c.remove("latency_downstream"); c.clear(); c.list(); c.stats()
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8474, timeout_s: float = 5.0) -> None:
        self.host, self.port, self.timeout_s = host, port, timeout_s

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    def request(self, method: str, path: str, obj: Any = None) -> dict:
        body = None if obj is None else json.dumps(obj).encode()
        conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
        try:
            conn.request(method, path, body=body,
                         headers={"Content-Type": "application/json"} if body else {})
            resp = conn.getresponse()
            raw = resp.read()
        except ConnectionRefusedError:
            raise ControlError(f"nothing listens on {self.address} (connection refused): is "
                               "`hil proxy` running? start it, or pass --control HOST:PORT") from None
        except (socket.timeout, TimeoutError):
            raise ControlError(f"no answer from {self.address} within {self.timeout_s:g} s: is it "
                               "a `hil proxy` control port?") from None
        except (OSError, http.client.HTTPException) as exc:
            raise ControlError(f"cannot talk to the proxy at {self.address}: {exc}; is it a "
                               "`hil proxy` control port?") from None
        finally:
            conn.close()
        try:
            reply = json.loads(raw) if raw else {}
        except ValueError:
            raise ControlError(f"{self.address} answered {resp.status} with something that is not "
                               "JSON: is it a `hil proxy` control port?", resp.status) from None
        if resp.status >= 400:
            raise ControlError(f"the proxy refused {method} {path} ({resp.status}): "
                               f"{reply.get('error', raw[:200])}", resp.status)
        return reply

    def add(self, spec: "FaultSpec | dict | str") -> dict:
        if isinstance(spec, str):
            spec = parse_fault_spec(spec)
        obj = spec.to_json() if isinstance(spec, FaultSpec) else spec
        return self.request("POST", "/faults", obj)["fault"]

    def update(self, name: str, *, attributes: dict | None = None, toxicity: float | None = None,
               duration_s: float | None = None) -> dict:
        changes: dict = {}
        if attributes:
            changes["attributes"] = attributes
        if toxicity is not None:
            changes["toxicity"] = toxicity
        if duration_s is not None:
            changes["duration_s"] = duration_s
        return self.request("POST", f"/faults/{quote(name, safe='')}", changes)["fault"]

    def get(self, name: str) -> dict:
        return self.request("GET", f"/faults/{quote(name, safe='')}")["fault"]

    def remove(self, name: str) -> dict:
        return self.request("DELETE", f"/faults/{quote(name, safe='')}")["removed"]

    def clear(self) -> list:
        return self.request("POST", "/reset")["removed"]

    def list(self) -> list:
        return self.request("GET", "/faults")["faults"]

    def stats(self) -> dict:
        return self.request("GET", "/stats")

    def types(self) -> dict:
        return self.request("GET", "/types")["types"]
