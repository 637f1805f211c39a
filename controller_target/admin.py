"""Admin endpoint for live tuning: JSON lines over TCP (default 127.0.0.1:50002).

One request per line, one reply per line::

    {"cmd": "status"}
    {"cmd": "set", "kp": {"2": 120}, "kd": 15}        # joint keys are 1-based; a bare number = all
    {"cmd": "set", "smith_delay_s": 0.024, "friction_comp_kf": [0, 5, 2, 0, 0, 0]}
    {"cmd": "estop"} | {"cmd": "reset"} | {"cmd": "start"} | {"cmd": "stop"}

Replies are ``{"ok": true, "tick": k, ...}`` with what was applied (old -> new), or
``{"ok": false, "error": "..."}``. Requests are validated here (shape, JSON types) and by the
firmware (bounds, known joints); changes are applied by the executive at the next tick
boundary, atomically, never half a gain vector. The server runs its own asyncio loop in a
background thread so that nothing it does can stall the control loop; malformed, oversized
or slow clients only ever get an error reply or a closed connection.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
import logging
import queue
import threading

log = logging.getLogger("controller")

MAX_LINE_BYTES = 16 * 1024
REPLY_TIMEOUT_S = 3.0
COMMANDS = ("status", "set", "estop", "reset", "start", "stop")


class AdminServer:
    """Accepts admin clients; hands validated requests to the executive through ``requests``."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.requests: queue.SimpleQueue = queue.SimpleQueue()  # (dict, Future)
        self.bound_port = port
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: asyncio.base_events.Server | None = None
        self.clients = 0
        self.bad_requests = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="admin", daemon=True)
        self._thread.start()
        self._ready.wait(5.0)
        if self._error is not None:
            raise self._error

    def _run(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            self._server = loop.run_until_complete(
                asyncio.start_server(self._client, self.host, self.port, limit=MAX_LINE_BYTES,
                                     reuse_address=True))
            self.bound_port = self._server.sockets[0].getsockname()[1]
        except OSError as exc:
            self._error = OSError(exc.errno, f"cannot listen for admin clients on {self.host}:"
                                  f"{self.port}: {exc.strerror}; choose another --admin-port")
            self._ready.set()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            loop.run_until_complete(self._server.wait_closed())
            loop.close()

    def stop(self) -> None:
        if self._loop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------ clients
    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.clients += 1
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.IncompleteReadError as exc:
                    if exc.partial.strip():
                        await self._reply(writer, {"ok": False, "error": "request not terminated by "
                                                   "a newline before the connection closed"})
                    return
                except asyncio.LimitOverrunError:
                    self.bad_requests += 1
                    await self._reply(writer, {"ok": False, "error": f"request longer than "
                                               f"{MAX_LINE_BYTES} bytes; closing"})
                    return
                if not line.strip():
                    continue
                reply = await self._handle(line)
                await self._reply(writer, reply)
        except (ConnectionError, OSError):
            return
        finally:
            writer.close()

    async def _reply(self, writer: asyncio.StreamWriter, reply: dict) -> None:
        writer.write(json.dumps(reply, separators=(",", ":")).encode() + b"\n")
        try:
            await asyncio.wait_for(writer.drain(), timeout=REPLY_TIMEOUT_S)
        except asyncio.TimeoutError:
            writer.transport.abort()

    async def _handle(self, line: bytes) -> dict:
        try:
            req = json.loads(line)
        except (ValueError, UnicodeDecodeError) as exc:
            self.bad_requests += 1
            return {"ok": False, "error": f"request is not valid JSON ({exc}); send one JSON object "
                                          'per line, e.g. {"cmd": "status"}'}
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            self.bad_requests += 1
            return {"ok": False, "error": 'request must be a JSON object with a "cmd" string, one of '
                                          + ", ".join(COMMANDS)}
        if req["cmd"] not in COMMANDS:
            self.bad_requests += 1
            return {"ok": False, "error": f"unknown cmd {req['cmd']!r}; expected one of "
                                          + ", ".join(COMMANDS)}
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self.requests.put((req, fut))
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), timeout=REPLY_TIMEOUT_S)
        except asyncio.TimeoutError:
            return {"ok": False, "error": f"the controller did not reach a tick boundary within "
                                          f"{REPLY_TIMEOUT_S:g} s (is it waiting for the plant?)"}

    # ------------------------------------------------------------------ executive side
    def drain(self, apply) -> None:
        """Executive thread, at a tick boundary: apply every pending request in order."""
        q = self.requests
        # only what was pending at this boundary: a request sent after seeing a reply from
        # this drain waits for the next tick, so that it sees that tick's effect
        for _ in range(q.qsize()):
            try:
                req, fut = q.get_nowait()
            except queue.Empty:
                return
            if fut.done():  # the client gave up
                continue
            try:
                reply = apply(req)
            except Exception as exc:  # a bug must not kill the control loop
                log.exception("admin request %r failed", req)
                reply = {"ok": False, "error": f"internal error applying {req.get('cmd')}: {exc}"}
            try:
                fut.set_result(reply)
            except concurrent.futures.InvalidStateError:
                pass  # the client timed out meanwhile
