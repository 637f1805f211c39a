"""The TCP shell around the plant core: one controller at a time on 127.0.0.1:50001.

Pacing
* lockstep: on connect (after the hello exchange on the framed wire) the plant sends the
  current state; each command advances one control period and is answered by the next
  state. No command within ``plant.step_timeout_s`` ends the connection with a diagnosis;
  the plant keeps its state and resumes with the next controller.
* realtime: a physics thread integrates on the wall clock with absolute deadlines and
  publishes a state frame every ``1/state_rate_hz``; the last valid command is held; state
  frames are latest-value (dropped and counted when the client reads too slowly). The drive
  watchdog disables the drives after ``plant.cmd_timeout_s`` without a valid command.

Robustness: a second controller is refused with a reason (framed: a refuse frame), unless
``takeover``; a command with |duty| > 1 is rejected (drives disabled, reason logged,
connection kept); undecodable bytes close the connection with the reason logged.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from protocol import (CLOSED, NEED_DATA, CommandFrame, Decoder, FrameKind, HelloFrame, Mode,
                      RefuseFrame, RemoteProtocolError, Role, StateFrame, Wire, check_hello,
                      encode)
from protocol.clock import RealClock, reduce_timer_slack, yield_cpu
from protocol.config import Config
from protocol.stats import LatencyStats

from .core import Plant, PlantDiverged
from .endpoint import PlantEndpoint

log = logging.getLogger("plant")

GIL_SWITCH_INTERVAL_S = 100e-6
IDLE_SPIN_S = 30e-6  # realtime, no controller connected: sleep to this before a substep
LOCKSTEP_SPIN_S = 1e-3  # lockstep: busy-poll this long for the next command before blocking


@dataclass
class PlantStats:
    """Counters reported at exit (and in ``--stats`` JSON)."""

    steps: int = 0
    commands: int = 0
    rejected_commands: int = 0
    watchdog_trips: int = 0
    state_frames_sent: int = 0
    state_frames_dropped: int = 0
    connections: int = 0
    refused: int = 0
    disconnects: list = field(default_factory=list)
    physics_overruns: int = 0
    commands_duplicated: int = 0
    commands_missing: int = 0
    physics_lateness: LatencyStats = field(default_factory=LatencyStats)
    send_lateness: LatencyStats = field(default_factory=LatencyStats)

    def as_dict(self) -> dict:
        return {
            "steps": self.steps, "commands": self.commands,
            "rejected_commands": self.rejected_commands, "watchdog_trips": self.watchdog_trips,
            "state_frames_sent": self.state_frames_sent,
            "state_frames_dropped": self.state_frames_dropped,
            "connections": self.connections, "refused": self.refused,
            "disconnects": self.disconnects[-50:],
            "physics_overruns": self.physics_overruns,
            "commands_duplicated": self.commands_duplicated,
            "commands_missing": self.commands_missing,
            "physics_lateness_us": self.physics_lateness.summary_us(),
            "send_lateness_us": self.send_lateness.summary_us(),
        }


class _Connection(asyncio.Protocol):
    """One controller connection: decodes commands, hands them to the server."""

    def __init__(self, server: "PlantServer") -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None
        self.peer = "?"
        self.decoder = Decoder(FrameKind.COMMAND, server.n, server.wire)
        self.hello_ok = server.wire is Wire.RAW
        self.closed = False
        self.close_reason = ""
        self.realtime: _RealtimeStream | None = None

    # asyncio callbacks ------------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        peer = transport.get_extra_info("peername")
        self.peer = f"{peer[0]}:{peer[1]}" if peer else "?"
        self.server.on_connect(self)

    def data_received(self, data: bytes) -> None:
        if self.closed:
            return
        dec = self.decoder
        dec.feed(data)
        while not self.closed:
            try:
                frame = dec.next_frame()
            except RemoteProtocolError as exc:
                if dec.skip_bad_frame():  # NaN/Inf in an aligned frame: reject it, keep going
                    self.server.on_command(self, None, problem=f"command rejected: {exc}")
                    continue
                self.close(f"undecodable data from the controller: {exc}", refuse=True)
                return
            if frame.__class__ is CommandFrame:
                self.server.on_command(self, frame)
            elif isinstance(frame, HelloFrame):
                self.server.on_hello(self, frame)
                if self.realtime is not None:
                    return  # the physics thread owns the stream (and this decoder) now
            else:  # NEED_DATA (CLOSED cannot happen before eof_received)
                return

    def eof_received(self) -> bool:
        try:
            self.decoder.feed(b"")
            self.decoder.next_frame()
        except RemoteProtocolError as exc:
            self.close_reason = self.close_reason or f"controller closed mid-frame: {exc}"
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        reason = self.close_reason or (f"connection lost: {exc}" if exc else "controller closed the connection")
        self.server.on_disconnect(self, reason)

    # actions ----------------------------------------------------------------------
    def send(self, data: bytes) -> None:
        if not self.closed and self.transport is not None:
            self.transport.write(data)

    def close(self, reason: str, *, refuse: bool = False) -> None:
        if self.closed:
            return
        self.close_reason = reason
        rt, self.realtime = self.realtime, None
        if rt is not None:
            self.server.detach_realtime(rt)
        if refuse and self.server.wire is Wire.FRAMED and self.transport is not None:
            self.transport.write(encode(RefuseFrame(reason), Wire.FRAMED))
        self.closed = True
        if self.transport is not None:
            self.transport.close()


class _RealtimeStream:
    """A realtime connection's data path, owned by the physics thread.

    The physics thread reads the commands and writes the state frames itself, on a
    duplicate of the connection's socket, without waking the event loop: handing every
    frame across threads cost ~0.1-1 ms of GIL ping-pong per frame on a 2-core VM. The loop
    keeps the connection (paused) for accepting, refusing and closing.
    """

    def __init__(self, conn: _Connection) -> None:
        raw = conn.transport.get_extra_info("socket")
        self.conn = conn
        self.sock = socket.socket(fileno=os.dup(raw.fileno()))
        self.sock.setblocking(False)
        self.decoder = conn.decoder
        self.out = bytearray()
        self.lost: str | None = None
        self.closed = False
        self._buf = bytearray(65536)

    def receive(self) -> list:
        """Commands that arrived: a list of (frame, None) or (None, problem)."""
        out: list = []
        if self.lost is not None:
            return out
        while True:
            try:
                nbytes = self.sock.recv_into(self._buf)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                self.lost = f"connection lost: {exc.strerror or exc}"
                return out
            if nbytes == 0:
                self.lost = "controller closed the connection"
                break
            self.decoder.feed(self._buf[:nbytes])
        while True:
            try:
                frame = self.decoder.next_frame()
            except RemoteProtocolError as exc:
                if self.decoder.skip_bad_frame():
                    out.append((None, f"command rejected: {exc}"))
                    continue
                self.lost = f"undecodable data from the controller: {exc}"
                return out
            if frame.__class__ is CommandFrame:
                out.append((frame, None))
            elif frame is NEED_DATA or frame is CLOSED:
                return out

    def wait(self, timeout_s: float, spin_s: float) -> bool:
        """Lockstep: wait for bytes, busy-polling ``spin_s`` first (an idle vCPU halts and
        takes tens of microseconds to wake at every step), then blocking. True if readable."""
        end = time.perf_counter() + min(spin_s, timeout_s)
        fd = self.sock
        while True:
            r, _, _ = select.select([fd], [], [], 0)
            if r:
                return True
            if time.perf_counter() >= end:
                break
            yield_cpu()  # give the core to anything runnable (other sessions, our writer)
        r, _, _ = select.select([fd], [], [], max(0.0, timeout_s - spin_s))
        return bool(r)

    def send_all(self, data: bytes, timeout_s: float) -> None:
        """Lockstep: every state frame must arrive; wait (bounded) for buffer space."""
        view = memoryview(data)
        end = time.perf_counter() + timeout_s
        while view and self.lost is None:
            try:
                sent = self.sock.send(view)
                view = view[sent:]
            except (BlockingIOError, InterruptedError):
                if time.perf_counter() > end:
                    self.lost = f"the controller has not read its state frames for {timeout_s:g} s"
                    return
                select.select([], [self.sock], [], 0.01)
            except OSError as exc:
                self.lost = f"connection lost: {exc.strerror or exc}"

    def send(self, data: bytes) -> bool:
        """Send a whole state frame, or drop it (latest value) if the client is behind."""
        if self.out:  # a partial frame is still queued: finish it first
            self._flush()
            if self.out:
                return False
        try:
            sent = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            self.lost = f"connection lost: {exc.strerror or exc}"
            return False
        if sent < len(data):
            self.out += data[sent:]
        return True

    def _flush(self) -> None:
        try:
            sent = self.sock.send(self.out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self.lost = f"connection lost: {exc.strerror or exc}"
            return
        del self.out[:sent]

    def close(self) -> None:
        self.closed = True
        try:
            self.sock.close()
        except OSError:
            pass


class PlantServer:
    """Serve ``plant`` to one controller at a time, paced by ``cfg.link.mode``."""

    def __init__(self, cfg: Config, plant: Plant, *, host: str, port: int,
                 recorder=None) -> None:
        self.cfg = cfg
        self.plant = plant
        self.n = plant.n
        self.host, self.port = host, port
        self.wire = Wire.parse(cfg.link.wire)
        self.mode = Mode.parse(cfg.link.mode)
        self.period_s = cfg.controller.period_s
        self.stats = PlantStats()
        self.recorder = recorder
        self.active: _Connection | None = None
        self._server: asyncio.base_events.Server | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping = asyncio.Event()
        self._hello = HelloFrame(self.n, self.period_s, self.mode, Role.PLANT)
        self.endpoint = PlantEndpoint(cfg, plant)
        # realtime shared state (physics thread <-> loop thread); single assignments only
        self._cmd_duty = np.zeros(self.n)
        self._cmd_time = -math.inf
        self._drive_reason = "no controller connected"
        self._physics: threading.Thread | None = None
        self._physics_stop = threading.Event()
        self._state_lock = threading.RLock()
        self._rt: _RealtimeStream | None = None
        self.failure: str | None = None
        self.bound_port = port

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._server = await self._loop.create_server(lambda: _Connection(self), self.host, self.port,
                                                      reuse_address=True)
        self.bound_port = self._server.sockets[0].getsockname()[1]
        if self.mode is Mode.REALTIME:
            # The physics thread computes back to back when it runs behind; with the default
            # 5 ms GIL switch interval the loop thread (which sends the state frames) would
            # then wait up to 5 ms: the controller's stale-data limit. 100 us keeps it served.
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            self._physics = threading.Thread(target=self._physics_loop, name="physics", daemon=True)
            self._physics.start()

    async def wait_closed(self) -> None:
        await self._stopping.wait()

    def fail(self, why: str) -> None:
        """The simulation cannot go on (it diverged): say why, drives off, stop (exit 1)."""
        log.error("%s", why)
        self.failure = why
        self._event("failure", why)
        self.request_stop("simulation failed")

    def request_stop(self, why: str) -> None:
        """Orderly shutdown: stop accepting, drives off, close the controller, stop physics."""
        if self._stopping.is_set():
            return
        log.info("shutting down (%s): drives disabled", why)
        if self._server is not None:
            self._server.close()
        self.plant.set_drives(False)
        if self.active is not None:
            self.active.close(f"plant shutting down ({why})", refuse=True)
        self._physics_stop.set()
        if self._physics is not None:
            self._physics.join(timeout=2.0)
        self._stopping.set()

    # ------------------------------------------------------------------ connections
    def on_connect(self, conn: _Connection) -> None:
        if self.active is not None and not self.active.closed:
            if not self.cfg.plant.takeover:
                self.stats.refused += 1
                reason = (f"refused controller {conn.peer}: controller {self.active.peer} is already "
                          "connected (one controller at a time; start the plant with --takeover to "
                          "let a new connection replace it)")
                log.warning(reason)
                conn.close(reason, refuse=True)
                return
            log.warning("controller %s takes over from %s (--takeover)", conn.peer, self.active.peer)
            self.active.close(f"replaced by controller {conn.peer} (--takeover)", refuse=True)
        self.active = conn
        self.endpoint.new_connection()
        self.stats.connections += 1
        log.info("controller connected from %s", conn.peer)
        self._event("connect", f"controller connected from {conn.peer}")
        if self.wire is Wire.FRAMED:
            conn.send(encode(self._hello, Wire.FRAMED))
        else:
            self._start_streaming(conn)

    def on_hello(self, conn: _Connection, hello: HelloFrame) -> None:
        try:
            check_hello(self._hello, hello)
        except RemoteProtocolError as exc:
            log.error("refusing controller %s: %s", conn.peer, exc)
            conn.close(str(exc), refuse=True)
            return
        if not conn.hello_ok:
            conn.hello_ok = True
            self._start_streaming(conn)

    def _start_streaming(self, conn: _Connection) -> None:
        # A data-path thread takes the stream over (see _RealtimeStream): the physics thread
        # in realtime, a lockstep thread per connection in lockstep.
        conn.transport.pause_reading()
        conn.realtime = _RealtimeStream(conn)
        self._rt = conn.realtime
        if self.mode is Mode.LOCKSTEP:
            threading.Thread(target=self._lockstep_loop, args=(conn.realtime,), name="lockstep",
                             daemon=True).start()

    def _lockstep_loop(self, rt: "_RealtimeStream") -> None:
        """Lockstep data path: state k out, wait for command k, step, state k + 1 out."""
        timeout = self.cfg.plant.step_timeout_s
        with self._state_lock:
            if self._rt is not rt or rt.closed:
                return
            self._send(rt.conn, self.endpoint.state_frame(self.plant.state), self.plant.state)
        while self._rt is rt and rt.lost is None:
            if not rt.wait(timeout, LOCKSTEP_SPIN_S):
                if self._rt is rt:
                    reason = (f"no command for {timeout:g} s in lockstep (step timeout after "
                              f"state {self.endpoint.seq - 1}); closing the connection, the plant "
                              "keeps its state")
                    log.warning(reason)
                    self._loop.call_soon_threadsafe(self._stream_close, rt, reason)  # type: ignore[union-attr]
                return
            with self._state_lock:
                if self._rt is not rt or rt.closed:
                    return
                for frame, problem in rt.receive():
                    self.on_command(rt.conn, frame, problem)
                if self.failure is not None:
                    return
        if rt.lost is not None and self._rt is rt:
            self._rt = None
            self._loop.call_soon_threadsafe(self._realtime_lost, rt)  # type: ignore[union-attr]

    def _stream_close(self, rt: "_RealtimeStream", reason: str) -> None:
        if rt.conn.realtime is rt and not rt.conn.closed:
            rt.conn.close(reason, refuse=True)

    def detach_realtime(self, rt: "_RealtimeStream") -> None:
        """Loop thread: the physics thread must stop using ``rt``; then close its socket."""
        if self._rt is rt:
            self._rt = None
        with self._state_lock:  # the physics thread uses the stream under this lock
            rt.close()

    def _realtime_lost(self, rt: "_RealtimeStream") -> None:
        """Loop thread, from the physics thread: the stream ended; close the connection."""
        conn = rt.conn
        if conn.realtime is rt and not conn.closed:
            conn.close(rt.lost or "connection lost")

    def on_disconnect(self, conn: _Connection, reason: str) -> None:
        if conn is not self.active:
            return
        self.active = None
        self.plant.set_drives(False)
        self._drive_reason = "no controller connected"
        self._cmd_time = -math.inf
        self.stats.disconnects.append({"t_s": round(self.plant.t_s, 6), "peer": conn.peer,
                                       "reason": reason})
        log.info("controller %s disconnected: %s; drives disabled, waiting for a controller",
                 conn.peer, reason)
        self._event("disconnect", f"controller {conn.peer} disconnected: {reason}")

    # ------------------------------------------------------------------ commands
    def on_command(self, conn: _Connection, frame: CommandFrame | None, problem: str | None = None) -> None:
        """A command arrived (``frame``), or one that could not be used (``problem``)."""
        if conn is not self.active or not conn.hello_ok:
            return
        self.stats.commands += 1
        if frame is not None and self.recorder is not None:
            self.recorder.wire_frame("upstream", frame, self.plant.t_s, tick=self.endpoint.seq - 1)
        if self.mode is Mode.LOCKSTEP:
            try:
                state_frame, problem = self.endpoint.lockstep(frame, problem)
            except PlantDiverged as exc:
                self.failure = str(exc)
                self._loop.call_soon_threadsafe(self.fail, str(exc))  # type: ignore[union-attr]
                return
            self._seq_stats()
            if state_frame is None:
                return  # a duplicated command (framed wire): ignored, counted
            self.stats.steps += 1
            self._send(conn, state_frame, self.plant.state)
        else:
            duplicate = self.endpoint.duplicate(frame)
            self._seq_stats()
            if duplicate:
                return
            duty, enable, problem = self.endpoint.decide(frame, problem)
            if duty is not None:
                self._cmd_duty = duty
                self._cmd_time = time.perf_counter()
            if enable != self.plant.drives_enabled:
                self._set_drives_rt(enable, problem or ("valid commands resumed" if enable
                                                        else "controller requested drives off"))
        if problem is not None:
            self.stats.rejected_commands += 1
            if self.stats.rejected_commands <= 3 or self.stats.rejected_commands % 1000 == 0:
                log.warning("%s (%d rejected so far)", problem, self.stats.rejected_commands)
            self._event("command_rejected", problem)

    def _seq_stats(self) -> None:
        self.stats.commands_duplicated = self.endpoint.commands_duplicated
        self.stats.commands_missing = self.endpoint.commands_missing

    def _send_state(self, conn: _Connection, state) -> None:
        # realtime: the physics thread records every state sample itself
        self._send(conn, self.endpoint.state_frame(state),
                   state if self.mode is Mode.LOCKSTEP else None)

    def _send(self, conn: _Connection, frame: StateFrame, state=None) -> None:
        data = encode(frame, self.wire)
        if conn.realtime is not None:
            conn.realtime.send_all(data, self.cfg.plant.step_timeout_s)
        else:
            conn.send(data)
        self.stats.state_frames_sent += 1
        if self.recorder is not None:
            self.recorder.wire_frame("downstream", frame, frame.sim_time_s, data, frame.seq)
            if state is not None:
                self.recorder.plant_state(frame.seq, state)

    def _event(self, kind: str, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, text, self.plant.t_s)

    # ------------------------------------------------------------------ realtime
    def _set_drives_rt(self, enabled: bool, reason: str) -> None:
        with self._state_lock:
            if enabled == self.plant.drives_enabled:
                return
            self.plant.set_drives(enabled)
            self._drive_reason = reason
        log.info("drives %s: %s", "enabled" if enabled else "disabled", reason)
        self._event("drives", f"drives {'enabled' if enabled else 'disabled'}: {reason}")

    def _physics_loop(self) -> None:
        reduce_timer_slack()
        spin = self.cfg.plant.wake_spin_s
        clock = RealClock(spin_s=spin, yield_until_s=50e-6)
        h = 1.0 / self.plant.p.physics_rate_hz
        per_frame = max(1, int(round(self.plant.p.physics_rate_hz / self.cfg.plant.state_rate_hz)))
        timeout = self.cfg.plant.cmd_timeout_s
        t0 = clock.now()
        k = 0
        lat = self.stats.physics_lateness
        while not self._physics_stop.is_set():
            deadline = t0 + k * h
            # busy-wait only while a controller is connected: an idle plant sleeps
            clock.spin_s = spin if self._rt is not None else min(spin, IDLE_SPIN_S)
            now = clock.sleep_until(deadline)
            lat.add(now - deadline)
            rt = self._rt
            with self._state_lock:
                if rt is not None and not rt.closed:
                    for frame, problem in rt.receive():
                        self.on_command(rt.conn, frame, problem)
                    if rt.lost is not None:
                        # a new controller's stream may already be installed (the loop
                        # thread sets _rt without this lock): clear only our own
                        if self._rt is rt:
                            self._rt = None
                        self._loop.call_soon_threadsafe(self._realtime_lost, rt)  # type: ignore[union-attr]
                        rt = None
                if (self.plant.drives_enabled and self.active is not None
                        and now - self._cmd_time > timeout):
                    self.stats.watchdog_trips += 1
                    why = (f"drive watchdog: no valid command for "
                           f"{(now - self._cmd_time) * 1e3:.0f} ms (limit {timeout * 1e3:.0f} ms)")
                    self._event("watchdog", why)
                    self._set_drives_rt(False, why)
                try:
                    state = self.plant.step(self._cmd_duty, h)
                except PlantDiverged as exc:
                    self._loop.call_soon_threadsafe(self.fail, str(exc))  # type: ignore[union-attr]
                    return
                if k % per_frame == 0 and rt is not None and self._rt is rt:
                    self._send_rt(rt, state, deadline)
            self.stats.steps += 1
            if k % per_frame == 0 and self.recorder is not None:
                self.recorder.plant_state(k // per_frame, state)
            k += 1
            behind = clock.now() - (t0 + k * h)
            if behind > 10 * h:  # fell far behind (VM stall): skip deadlines, keep sim time honest
                # whole frame periods, so that state frames stay on the 1/state_rate grid
                skipped = -(-int(behind / h) // per_frame) * per_frame
                self.stats.physics_overruns += skipped
                for _ in range(min(skipped, 200 * per_frame)):
                    with self._state_lock:
                        self.plant.step(self._cmd_duty, h)
                k += skipped

    def _send_rt(self, rt: "_RealtimeStream", state, deadline: float) -> None:
        """Physics thread: one state frame, straight onto the socket (dropped if behind)."""
        frame = self.endpoint.state_frame(state)
        data = encode(frame, self.wire)
        if not rt.send(data):
            self.stats.state_frames_dropped += 1
            return
        self.stats.send_lateness.add(time.perf_counter() - deadline)
        self.stats.state_frames_sent += 1
        if self.recorder is not None:
            self.recorder.wire_frame("downstream", frame, frame.sim_time_s, data, frame.seq)

    def active_frame_bytes(self) -> int:
        from protocol import frame_size
        return frame_size(FrameKind.STATE, self.n, self.wire)
