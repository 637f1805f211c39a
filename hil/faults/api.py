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

from .spec import FAULT_TYPES, FaultError, FaultExists, FaultNotFound, FaultSpec, parse_fault_spec

log = logging.getLogger("hil.proxy")

MAX_HEAD_BYTES = 16 * 1024
MAX_BODY_BYTES = 64 * 1024
REQUEST_TIMEOUT_S = 5.0
REPLY_TIMEOUT_S = 5.0
ROUTES = ("GET /faults", "POST /faults", "GET /faults/NAME", "POST /faults/NAME",
          "DELETE /faults/NAME", "POST /reset", "GET /stats", "GET /types")


class ApiError(Exception):
    """A request the API refuses: HTTP ``status`` and a message that says what to send."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Request:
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


def parse_request_head(head: bytes) -> Request:
    """Request line and headers (up to the blank line) -> :class:`Request`, or ApiError(400)."""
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
    return Request(parts[0].upper(), urlsplit(parts[1]).path, headers)


def _json_body(body: bytes) -> Any:
    if not body.strip():
        return {}
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ApiError(400, f"body is not JSON ({exc}); send a JSON object such as "
                            '{"type": "latency", "stream": "downstream", '
                            '"attributes": {"ms": 20}}') from None


class ControlAPI:
    """Routes requests to a proxy: anything with ``add_fault(spec)``, ``update_fault(name,
    changes)``, ``remove_fault(name)``, ``clear_faults()``, ``describe_fault(entry)``,
    ``describe_faults()`` and ``stats()`` (:class:`hil.faults.proxy.FaultProxy`)."""

    def __init__(self, proxy) -> None:
        self.proxy = proxy

    def handle(self, method: str, path: str, body: bytes = b"") -> tuple[int, dict]:
        try:
            return self._route(method.upper(), path, body)
        except ApiError as exc:
            return exc.status, {"error": str(exc)}
        except FaultNotFound as exc:
            return 404, {"error": str(exc)}
        except FaultExists as exc:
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
                entry = p.add_fault(FaultSpec.from_json(_json_body(body)))
                return 201, {"fault": p.describe_fault(entry)}
            raise self._method(method, path, "GET, POST")
        if len(parts) == 2 and parts[0] == "faults":
            name = parts[1]
            if method == "GET":
                return 200, {"fault": p.describe_fault(p.faults.get(name))}
            if method == "POST":
                return 200, {"fault": p.describe_fault(p.update_fault(name, _json_body(body)))}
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
            status, obj = api.handle(req.method, req.path, body)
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
