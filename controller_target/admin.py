"""Admin endpoint for live tuning: JSON lines over TCP (default 127.0.0.1:50002).

One request per line, one reply per line::

    {"cmd": "status"}                                   # no token needed
    {"cmd": "trace", "since": 0}                        # decimated samples; no token needed
    {"cmd": "estop"}                                    # always accepted, like the red button
    {"cmd": "set", "token": "...", "kp": {"2": 120}, "kd": 15}
    {"cmd": "set", "token": "...", "smith_delay_s": 0.024, "friction_comp_kf": [0, 5, 2, 0, 0, 0]}
    {"cmd": "reset", "token": "..."} | {"cmd": "start", ...} | {"cmd": "stop", ...}

Replies are ``{"ok": true, "tick": k, ...}`` or ``{"ok": false, "error": "..."}``.

Nothing here runs on the control thread but :meth:`AdminServer.service`, called once per
tick boundary, whose work is bounded: it publishes a snapshot when one was asked for, the
state changed or a change was applied (at most one per tick, whatever the number of
requests; copies of fixed-size arrays) and applies the changes that were pending
at that boundary (already parsed and validated here, off the loop: a swap of a few small
vectors each). ``status`` and ``trace`` are answered from the latest snapshot and the trace
ring on the admin thread: a status is at most ``STATUS_MAX_AGE_S`` (20 ms) old, or shows
the state at the next tick boundary, and reflects any change or state transition at once;
one formatted reply serves every status on the same snapshot, so a flood of them costs the
loop at most one snapshot per 20 ms.

Access control (docs/architecture.md, "Admin access"): every request that changes the
controller (``set``, ``start``, ``stop``, ``reset``) must carry the session's token, a random
string the controller writes to a file only its user can read (mode 0600, see
``controller_target.token``). ``estop`` is always accepted, as a physical e-stop button is:
stopping the arm must never depend on finding a secret. Anything that looks like HTTP is
refused and the connection closed before its body is read (a browser page cannot post
JSON lines here); connections are capped (``MAX_CLIENTS``: a new one closes the one idle
longest, so an estop always gets through), idle ones closed after ``IDLE_TIMEOUT_S``, lines limited to
``MAX_LINE_BYTES`` and JSON nesting to ``MAX_DEPTH``, stored strings truncated.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import json
import logging
import queue
import re
import threading

from hil_timing.clock import RealClock

from controller_target.admin_requests import RequestError, parse_request

log = logging.getLogger("controller")

MAX_LINE_BYTES = 4096
MAX_DEPTH = 4                 # {"cmd": "set", "kp": {"2": 1}} is depth 2
MAX_CLIENTS = 8               # one more closes the connection idle longest
IDLE_TIMEOUT_S = 30.0
REPLY_TIMEOUT_S = 3.0
STATUS_MAX_AGE_S = 0.02       # a status is served from a snapshot at most this old (one
                              # is published at once after any change or state transition) ...
SNAPSHOT_WAIT_S = 0.25        # ... else it waits this long for the next tick boundary, then is
                              # served the newest snapshot with its age (the loop is blocked)
MUTATING = ("set", "start", "stop", "reset")
_HTTP = re.compile(rb"^(GET|POST|PUT|HEAD|OPTIONS|DELETE|PATCH|CONNECT|TRACE|PRI) \S+ HTTP/|^HTTP/")


def json_depth_ok(line: bytes, limit: int = MAX_DEPTH) -> bool:
    """True if the JSON text nests objects/arrays at most ``limit`` deep (strings skipped)."""
    depth = 0
    in_str = esc = False
    for b in line:
        if in_str:
            if esc:
                esc = False
            elif b == 0x5C:
                esc = True
            elif b == 0x22:
                in_str = False
        elif b == 0x22:
            in_str = True
        elif b in (0x5B, 0x7B):
            depth += 1
            if depth > limit:
                return False
        elif b in (0x5D, 0x7D):
            depth -= 1
    return True


class AdminServer:
    """Accepts admin clients on its own thread; the executive calls :meth:`service`."""

    def __init__(self, host: str, port: int, *, n: int, period_s: float, token: str | None = None,
                 trace=None, clock=None) -> None:
        self.host, self.port = host, port
        self.clock = clock if clock is not None else RealClock()   # snapshot ages, idle order
        self.n, self.period_s = n, period_s
        self.token = token
        self.trace = trace
        self.requests: queue.SimpleQueue = queue.SimpleQueue()  # (Request, Future)
        self.bound_port = port
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: asyncio.base_events.Server | None = None
        self.clients = 0            # open now
        self._open: dict = {}       # writer -> time of its last request (admin thread only)
        self.connections = 0        # ever accepted
        self.bad_requests = 0
        self.refused_clients = 0
        # snapshot hand-over: the admin thread asks, the control thread publishes
        self.snapshot_wanted = False
        self._snapshot: tuple[float, dict] | None = None   # (clock time, snapshot)
        self._waiters: list = []    # admin-loop futures waiting for the next snapshot
        self._formatted: tuple | None = None   # (snapshot, reply bytes): formatted once
        self._published_state = None
        self._refresh_next = False
        self._settling = False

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
            for writer in list(self._open):
                writer.close()
            tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
            for t in tasks:
                t.cancel()
            if tasks:
                async def _drain() -> None:
                    await asyncio.gather(*tasks, return_exceptions=True)
                loop.run_until_complete(_drain())
            loop.run_until_complete(self._server.wait_closed())
            loop.close()

    def stop(self) -> None:
        if self._loop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._loop.stop)
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    # ------------------------------------------------------------------ clients
    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        while len(self._open) >= MAX_CLIENTS:
            # at the cap the connection idle longest makes room: a new client (an estop
            # button, hil tune) is always served, idle holders cannot lock everyone out
            victim = min(self._open, key=self._open.get)
            self.refused_clients += 1
            del self._open[victim]
            victim.write(json.dumps({"ok": False, "error": f"closing: {MAX_CLIENTS} admin "
                                     "connections is the limit and this one was idle longest"}
                                    ).encode() + b"\n")
            victim.close()   # no await between the check and the insert below
        self._open[writer] = self.clock.now()
        self.clients = len(self._open)
        try:
            await self._serve(reader, writer)
        except (ConnectionError, OSError):
            return
        except asyncio.CancelledError:
            # the session is closing (_run cancels every handler). Ending the task normally
            # matters on Python 3.11: the stream's done-callback calls exception() on a
            # cancelled task, and the loop logged that with a traceback on stderr.
            return
        finally:
            self._open.pop(writer, None)
            self.clients = len(self._open)
            writer.close()

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        first = True
        while True:
            try:
                line = await asyncio.wait_for(reader.readuntil(b"\n"), IDLE_TIMEOUT_S)
            except asyncio.TimeoutError:
                await self._reply(writer, {"ok": False, "error": f"idle for {IDLE_TIMEOUT_S:g} s; "
                                           "closing (reconnect to send more)"})
                return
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
            if writer not in self._open:
                return  # evicted meanwhile
            self._open[writer] = self.clock.now()
            if first and _HTTP.match(line):
                self.bad_requests += 1
                log.warning("admin: refused an HTTP request (%r); the admin port speaks JSON lines",
                            line[:60])
                await self._reply(writer, {"ok": False, "error": "this is the controller's admin "
                                           "port: it speaks JSON lines, not HTTP; use hil tune "
                                           "(or hil dash for a web page)"})
                return
            first = False
            if not line.strip():
                continue
            reply = await self._handle(line)
            await self._reply(writer, reply)

    async def _reply(self, writer: asyncio.StreamWriter, reply: dict | bytes) -> None:
        writer.write(reply if isinstance(reply, bytes)
                     else json.dumps(reply, separators=(",", ":")).encode() + b"\n")
        try:
            await asyncio.wait_for(writer.drain(), timeout=REPLY_TIMEOUT_S)
        except (asyncio.TimeoutError, ConnectionError, OSError):
            writer.transport.abort()

    def _bad(self, error: str) -> dict:
        self.bad_requests += 1
        return {"ok": False, "error": error}

    async def _handle(self, line: bytes) -> dict:
        if not json_depth_ok(line):
            return self._bad(f"request nests JSON deeper than {MAX_DEPTH} levels; send a flat "
                             'object such as {"cmd": "set", "kp": {"2": 120}}')
        try:
            raw = json.loads(line)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            return self._bad(f"request is not valid JSON ({str(exc)[:120]}); send one JSON object "
                             'per line, e.g. {"cmd": "status"}')
        try:
            req = parse_request(raw, self.n, self.period_s)
        except RequestError as exc:
            return self._bad(str(exc))
        except (ValueError, OverflowError, TypeError) as exc:   # e.g. a number 10**400
            return self._bad(f"request has a value that cannot be used ({str(exc)[:80]}); "
                             "send numbers as plain decimals")
        if req.cmd in MUTATING:
            problem = self._check_token(raw.get("token"), req.cmd)
            if problem is not None:
                return self._bad(problem)
        if req.cmd == "status":
            return await self._status()
        if req.cmd == "trace":
            if self.trace is None:
                return {"ok": False, "error": "this controller keeps no trace"}
            return {"ok": True, **self.trace.since(req.since)}
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self.requests.put((req, fut))
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), timeout=REPLY_TIMEOUT_S)
        except asyncio.TimeoutError:
            return {"ok": False, "error": f"the controller did not reach a tick boundary within "
                                          f"{REPLY_TIMEOUT_S:g} s (is it waiting for the plant?)"}

    def _check_token(self, given, cmd: str) -> str | None:
        if self.token is None:
            return None
        if not isinstance(given, str) or not given:
            return (f"{cmd} needs the session token (\"token\" in the request); hil tune/start/"
                    "stop/reset read it from the token file the controller printed at start. "
                    "estop needs none")
        if not given.isascii() or not hmac.compare_digest(given.encode(), self.token.encode()):
            return f"{cmd} refused: wrong session token (is it from another session?)"
        return None

    async def _status(self) -> bytes | dict:
        """Serve the newest snapshot, asking the control thread for a fresh one if needed."""
        from controller_target.status import status_reply
        snap = self._snapshot
        if snap is None or self._settling or self.clock.now() - snap[0] > STATUS_MAX_AGE_S:
            # (settling: a change was applied at the last boundary; its consequences, e.g.
            # ESTOP -> SAFE_STOP, show in the next tick's snapshot)
            # the state at the next tick boundary; one snapshot serves every status waiting
            fut = asyncio.get_running_loop().create_future()
            self._waiters.append(fut)
            self.snapshot_wanted = True
            try:
                await asyncio.wait_for(fut, SNAPSHOT_WAIT_S)
            except asyncio.TimeoutError:
                pass
            finally:
                if fut in self._waiters:
                    self._waiters.remove(fut)
            snap = self._snapshot
        if snap is None:
            return {"ok": False, "error": "the controller has not published its state yet "
                                          "(still starting?); retry"}
        cached = self._formatted
        if cached is not None and cached[0] is snap:
            return cached[1]          # one formatting serves every status on this snapshot
        reply = status_reply(snap[1])
        age = self.clock.now() - snap[0]
        if age >= SNAPSHOT_WAIT_S:
            reply["snapshot_age_s"] = round(age, 3)  # the loop is not ticking (waiting for the plant)
        data = json.dumps({"ok": True, **reply}, separators=(",", ":")).encode() + b"\n"
        self._formatted = (snap, data)
        return data

    def _wake_waiters(self) -> None:
        waiters, self._waiters = self._waiters, []
        for fut in waiters:
            if not fut.done():
                fut.set_result(None)

    # ------------------------------------------------------------------ control-thread side
    def service(self, apply, snapshot, state=None) -> None:
        """Executive thread, at a tick boundary: publish a snapshot if one was asked for, the
        firmware's ``state`` changed, or a change was applied at the previous boundary (its
        consequences, e.g. ESTOP -> SAFE_STOP, settle within a tick); then apply every change
        that was pending at this boundary, in order."""
        q = self.requests
        if q.empty():
            if self.snapshot_wanted or state is not self._published_state or self._refresh_next:
                self._refresh_next = False
                self._settling = False
                self._publish(snapshot, state)
            return
        # only what was pending at this boundary: a request sent after seeing a reply from
        # this drain waits for the next tick, so that it sees that tick's effect
        done = []
        for _ in range(q.qsize()):
            try:
                req, fut = q.get_nowait()
            except queue.Empty:
                break
            if not fut.set_running_or_notify_cancel():  # the client gave up: not applied
                continue
            try:
                reply = apply(req)
            except Exception as exc:  # a bug must not kill the control loop
                log.exception("admin request %r failed", req)
                reply = {"ok": False, "error": f"internal error applying {req.cmd}: {exc}"}
            done.append((fut, reply))
        self._publish(snapshot, state)   # before the replies: a status after one sees the change
        self._refresh_next = True
        self._settling = True
        for fut, reply in done:
            try:
                fut.set_result(reply)
            except concurrent.futures.InvalidStateError:
                pass  # the client timed out meanwhile

    def _publish(self, snapshot, state=None) -> None:
        self.snapshot_wanted = False
        self._published_state = state
        self._snapshot = (self.clock.now(), snapshot())
        if self._waiters and self._loop is not None:
            self._loop.call_soon_threadsafe(self._wake_waiters)
