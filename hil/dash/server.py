"""The tuning page's HTTP server (stdlib ``http.server`` on its own threads).

Routes::

    GET  /                      the page (a fresh CSRF token embedded in it)
    GET  /assets/NAME           the page's scripts and styles (shipped in hil/dash/assets)
    GET  /api/state?since=N&epoch=E   newest status + trace rows after N (see feed.AdminFeed.view)
    POST /api/set               {"kp": {"2": 120}, "kd": ..., "ki": ..., "friction_comp_kf": ...,
                                 "smith_delay_s": ...} -> the controller's reply
    POST /api/estop | /api/start | /api/stop | /api/reset   {} -> the controller's reply

Protection (docs/dash.md): the server binds 127.0.0.1 by default; every request whose
``Host`` is not a loopback name (or the address it was bound to) with its port is refused
(DNS rebinding), as is any ``Origin`` other than this server's and any
``Sec-Fetch-Site: cross-site``. Every ``/api`` request carries the page's CSRF token in the
``X-Dash-Token`` header, a random value embedded in the HTML of each page load (another
site's page cannot read it); POST bodies are JSON objects (``Content-Type:
application/json``, at most ``MAX_BODY_BYTES``). The admin session token is read here from
the token file for each change and never sent to the browser.
"""

from __future__ import annotations

import hmac
import json
import logging
import os
import secrets
import threading
from collections import OrderedDict
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from urllib.parse import parse_qs, urlsplit

from controller_target.admin_requests import RequestError, parse_set

from hil.admin_client import request
from hil.addresses import is_loopback
from hil.errors import UserError
from hil.dash.feed import AdminFeed

log = logging.getLogger("hil.dash")

DEFAULT_PORT = 50080
MAX_BODY_BYTES = 4096
MAX_PAGE_TOKENS = 64          # page loads remembered (the oldest token expires first)
REQUEST_TIMEOUT_S = 10.0      # a client that sends nothing for this long is dropped
COMMANDS = ("estop", "start", "stop", "reset")
SET_KEYS = ("kp", "kd", "ki", "friction_comp_kf", "smith_delay_s")
TOKEN_HEADER = "X-Dash-Token"
ASSET_TYPES = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
               ".html": "text/html; charset=utf-8"}


def split_host(value: str) -> tuple[str, int | None] | None:
    """``"localhost:8080"`` -> ("localhost", 8080), ``"[::1]:80"`` -> ("::1", 80); None if
    malformed."""
    value = value.strip().lower()
    if value.startswith("["):
        host, sep, rest = value[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            return None
        port = rest[1:]
    else:
        host, _, port = value.partition(":")
    if not host:
        return None
    if not port:
        return host, None
    return (host, int(port)) if port.isdigit() else None


def host_allowed(value: str | None, port: int, bound_host: str) -> bool:
    """A ``Host`` header names this server: a loopback name (or the bound address) and its port."""
    parsed = split_host(value or "")
    if parsed is None or parsed[1] != port:
        return False
    return is_loopback(parsed[0]) or parsed[0] == bound_host.lower()


def origin_allowed(value: str | None, port: int, bound_host: str) -> bool:
    """An ``Origin`` header is absent (not a browser) or this server's own ``http://`` origin."""
    if value is None:
        return True
    scheme, sep, rest = value.partition("://")
    return scheme.lower() == "http" and bool(sep) and host_allowed(rest, port, bound_host)


class PageTokens:
    """The CSRF tokens of the last ``MAX_PAGE_TOKENS`` page loads."""

    def __init__(self, keep: int = MAX_PAGE_TOKENS) -> None:
        self.keep = keep
        self._tokens: OrderedDict[str, None] = OrderedDict()
        self._lock = threading.Lock()

    def issue(self) -> str:
        token = secrets.token_urlsafe(24)
        with self._lock:
            self._tokens[token] = None
            while len(self._tokens) > self.keep:
                self._tokens.popitem(last=False)
        return token

    def valid(self, given: str | None) -> bool:
        if not given:
            return False
        with self._lock:
            known = list(self._tokens)
        # compare against each (constant time per comparison)
        return any(hmac.compare_digest(given.encode(), t.encode()) for t in known)


def _assets() -> dict[str, bytes]:
    root = resources.files("hil.dash") / "assets"
    return {p.name: p.read_bytes() for p in root.iterdir()
            if p.is_file() and os.path.splitext(p.name)[1] in ASSET_TYPES}


class DashServer:
    """The page server for the controller at ``admin``; ``start()`` serves on a thread."""

    def __init__(self, admin: tuple[str, int], *, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, token_file: str | os.PathLike | None = None,
                 feed: AdminFeed | None = None) -> None:
        self.admin = admin
        self.token_file = token_file
        self.feed = feed if feed is not None else AdminFeed(admin)
        self.tokens = PageTokens()
        self.assets = _assets()
        try:
            self.httpd = ThreadingHTTPServer((host, port), _handler(self))
        except OSError as exc:
            raise UserError(f"cannot serve the dash page on {host}:{port}: {exc.strerror}; "
                            "choose another port (--dash PORT / hil dash --port, 0 = any free "
                            "port)", exit_code=1) from None
        self.httpd.daemon_threads = True
        self.host = host
        self.port = self.httpd.server_address[1]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> "DashServer":
        self.feed.start()
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="dash-http",
                                        kwargs={"poll_interval": 0.2}, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.feed.stop()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    # ------------------------------------------------------------------ requests
    def page(self) -> bytes:
        html = self.assets["index.html"].decode()
        return html.replace("{{csrf}}", self.tokens.issue()).encode()

    def controller(self, req: dict) -> tuple[int, dict]:
        """Forward a change to the controller (with the session token); (HTTP status, reply)."""
        try:
            reply = request(self.admin, req, timeout_s=5.0, token_file=self.token_file)
        except UserError as exc:
            return HTTPStatus.BAD_GATEWAY, {"ok": False, "error": str(exc)}
        self.feed.refresh()
        return (HTTPStatus.OK if reply.get("ok") else HTTPStatus.CONFLICT), reply

    def set_request(self, body: dict) -> dict:
        """The page's ``set`` body as an admin request; :class:`RequestError` if unusable."""
        unknown = [k for k in body if k not in SET_KEYS]
        if unknown:
            raise RequestError(f"unknown field(s) {', '.join(repr(str(k)[:40]) for k in unknown)}"
                               f"; expected {', '.join(SET_KEYS)}")
        req = {"cmd": "set", **body}
        n = self.feed.joints()
        if n is not None:
            parse_set(req, n)   # the controller checks again; this names the field at once
        return req


def _handler(dash: DashServer):
    class Handler(BaseHTTPRequestHandler):
        server_version = "hil-dash"
        timeout = REQUEST_TIMEOUT_S
        protocol_version = "HTTP/1.1"

        def log_message(self, fmt, *args) -> None:
            log.debug("%s " + fmt, self.address_string(), *args)

        def _send(self, code: int, body: bytes, ctype: str, cache: bool = False) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.send_header("X-Frame-Options", "DENY")
            self.send_header("Content-Security-Policy", "default-src 'self'; "
                             "style-src 'self' 'unsafe-inline'; "
                             "frame-ancestors 'none'; base-uri 'none'; form-action 'none'")
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _json(self, code: int, obj: dict) -> None:
            self._send(code, json.dumps(obj, separators=(",", ":"), allow_nan=False).encode(),
                       "application/json")

        def _error(self, code: int, text: str) -> None:
            self._json(code, {"ok": False, "error": text})

        def _guard(self, api: bool) -> bool:
            """Host, Origin, fetch site and (for /api) the page token; False if refused."""
            h = self.headers
            if not host_allowed(h.get("Host"), dash.port, dash.host):
                self._error(HTTPStatus.MISDIRECTED_REQUEST,
                            f"Host {str(h.get('Host'))[:80]!r} is not this server; open "
                            f"{dash.url} (the page answers loopback names only)")
                return False
            if not origin_allowed(h.get("Origin"), dash.port, dash.host) \
                    or h.get("Sec-Fetch-Site") == "cross-site":
                self._error(HTTPStatus.FORBIDDEN, f"requests from {str(h.get('Origin'))[:80]!r} "
                            "are refused: only the page served here may use this server")
                return False
            if api and not dash.tokens.valid(h.get(TOKEN_HEADER)):
                self._error(HTTPStatus.FORBIDDEN, f"missing or unknown {TOKEN_HEADER}: reload "
                            "the page (each page load gets its own token)")
                return False
            return True

        def do_HEAD(self) -> None:
            self.do_GET()

        def do_GET(self) -> None:
            url = urlsplit(self.path)
            api = url.path.startswith("/api/")
            if not self._guard(api):
                return
            if url.path in ("/", "/index.html"):
                self._send(HTTPStatus.OK, dash.page(), ASSET_TYPES[".html"])
            elif url.path.startswith("/assets/") and url.path[8:] in dash.assets \
                    and url.path[8:] != "index.html":
                name = url.path[8:]
                self._send(HTTPStatus.OK, dash.assets[name],
                           ASSET_TYPES[os.path.splitext(name)[1]], cache=True)
            elif url.path == "/favicon.ico":
                self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon", cache=True)
            elif url.path == "/api/state":
                q = parse_qs(url.query)
                try:
                    since = int(q.get("since", ["0"])[0])
                    epoch = int(q["epoch"][0]) if "epoch" in q else None
                except ValueError:
                    self._error(HTTPStatus.BAD_REQUEST, "since and epoch are sample indices "
                                "(integers), e.g. /api/state?since=0")
                    return
                self._json(HTTPStatus.OK, dash.feed.view(max(0, since), epoch))
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such page {url.path[:80]!r}; the page is /")

        def do_POST(self) -> None:
            url = urlsplit(self.path)
            if not self._guard(api=True):
                return
            body = self._body()
            if body is None:
                return
            name = url.path[len("/api/"):] if url.path.startswith("/api/") else ""
            if name in COMMANDS:
                if body:
                    self._error(HTTPStatus.BAD_REQUEST, f"{name} takes no fields; send {{}}")
                    return
                self._json(*dash.controller({"cmd": name}))
            elif name == "set":
                try:
                    req = dash.set_request(body)
                except RequestError as exc:
                    self._error(HTTPStatus.BAD_REQUEST, str(exc))
                    return
                self._json(*dash.controller(req))
            else:
                self._error(HTTPStatus.NOT_FOUND, f"no such action {url.path[:80]!r}; expected "
                            f"/api/set or /api/{{{','.join(COMMANDS)}}}")

        def _body(self) -> dict | None:
            ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
            try:
                length = int(self.headers.get("Content-Length") or "-1")
            except ValueError:
                length = -1
            if ctype != "application/json":
                self.close_connection = True
                self._error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, f"Content-Type {ctype!r}: "
                            "expected application/json")
                return None
            if not 0 <= length <= MAX_BODY_BYTES:
                self.close_connection = True
                self._error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE if length > MAX_BODY_BYTES
                            else HTTPStatus.LENGTH_REQUIRED,
                            f"body of {length} bytes: expected a JSON object of at most "
                            f"{MAX_BODY_BYTES} bytes with Content-Length")
                return None
            raw = self.rfile.read(length)
            try:
                body = json.loads(raw or b"{}")
            except (ValueError, UnicodeDecodeError, RecursionError):
                self._error(HTTPStatus.BAD_REQUEST, f"body is not JSON ({raw[:60]!r}); send an "
                            'object such as {"kp": {"2": 120}}')
                return None
            if not isinstance(body, dict):
                self._error(HTTPStatus.BAD_REQUEST, "body must be a JSON object, e.g. "
                            '{"kp": {"2": 120}}')
                return None
            return body

    return Handler
