"""The TCP shell around the plant core: one controller at a time on 127.0.0.1:50001.

This file moves bytes: it accepts, refuses and closes connections on the asyncio loop and
gives the data path (``loop.py``: one body, the pacing a policy, the clock passed in) a
stream on its own socket; every command rule is the endpoint's (``endpoint.py``).

Pacing
* lockstep: on connect (after the hello exchange on the framed wire) the plant sends the
  current state; each command advances one control period and is answered by the next
  state. No command within ``plant.step_timeout_s`` ends the connection with a diagnosis;
  the plant keeps its state and resumes with the next controller.
* realtime: a physics thread integrates on the wall clock, on a grid of absolute substep
  deadlines, and publishes a state frame every ``1/state_rate_hz``: by default on demand
  (it sleeps until a command arrives or a frame is due, then integrates the substeps due;
  ``plant.physics_pacing``), else waking at every substep; the last valid command is held; state
  frames are latest-value (dropped and counted when the client reads too slowly). The drive
  watchdog disables the drives after ``plant.cmd_timeout_s`` without a valid command.

Robustness: a second controller is refused with a reason (framed: a refuse frame), unless
``takeover``; a command with |duty| > 1 is rejected (drives disabled, reason logged,
connection kept); undecodable bytes close the connection with the reason logged. The one
controller slot cannot be held: a lockstep controller that sends a second command before the
next state frame (runs ahead) is closed with nothing of it stepped; a framed controller
without its hello is closed after ``plant.hello_timeout_s``; a realtime controller that
sends no valid command for ``plant.idle_timeout_s`` is closed. Every write to the asyncio
transport happens on the loop thread; the data-path threads write only to their own
duplicate of the socket.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import os
import select
import signal
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from protocol import (CLOSED, NEED_DATA, CommandFrame, Decoder, FrameKind, HelloFrame, Mode,
                      RefuseFrame, RemoteProtocolError, Role, Wire, check_hello, encode)
from hil_timing.clock import RealClock, reduce_timer_slack, set_switch_interval, yield_cpu
from hil_config.schema import Config
from hil_timing.realtime import plan_for
from hil_timing.stats import BoundedLog, LatencyStats

from plant_server.core import Plant
from plant_server.endpoint import PlantEndpoint
from plant_server.loop import LOCKSTEP_SPIN_S, Lockstep, OnDemand, PlantLoop, Realtime

log = logging.getLogger("plant")

DISCONNECTS_KEPT = 50  # the last disconnects kept for the stats (older ones only counted)
RECV_CHUNK_BYTES = 65536
# per physics substep / lockstep wait: read no more while this much is still undecoded
# (a flooding client cannot stall the data path; the rest waits in the socket, whose full
# buffer then blocks the client); how many frames are decoded: loop.py
MAX_PENDING_BYTES = 4 * RECV_CHUNK_BYTES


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
    disconnects: deque = field(default_factory=lambda: deque(maxlen=DISCONNECTS_KEPT))
    disconnects_dropped: int = 0   # older than the last DISCONNECTS_KEPT: counted only
    physics_overruns: int = 0
    commands_duplicated: int = 0
    commands_missing: int = 0
    # fixed-size histograms: nothing on the data path grows with the length of the run
    physics_lateness: LatencyStats = field(default_factory=LatencyStats)
    send_lateness: LatencyStats = field(default_factory=LatencyStats)
    # realtime, when on the clock (RealClock: time.perf_counter, CLOCK_MONOTONIC, the
    # machine's one clock, so that hil bench soak pairs them with its probe of the CPU):
    # the deadlines released more than loop.LATE_EVENT_S late [deadline, late ms], and the
    # drive watchdog's trips [when]; the first 64 and the newest 1984 of each
    late_events: BoundedLog = field(default_factory=lambda: BoundedLog(64, 1984))
    watchdog_events: BoundedLog = field(default_factory=lambda: BoundedLog(64, 1984))

    def add_disconnect(self, entry: dict) -> None:
        if len(self.disconnects) == self.disconnects.maxlen:
            self.disconnects_dropped += 1
        self.disconnects.append(entry)

    def as_dict(self) -> dict:
        return {
            "steps": self.steps, "commands": self.commands,
            "rejected_commands": self.rejected_commands, "watchdog_trips": self.watchdog_trips,
            "state_frames_sent": self.state_frames_sent,
            "state_frames_dropped": self.state_frames_dropped,
            "connections": self.connections, "refused": self.refused,
            "disconnects": list(self.disconnects),
            "disconnects_dropped": self.disconnects_dropped,
            "physics_overruns": self.physics_overruns,
            "commands_duplicated": self.commands_duplicated,
            "commands_missing": self.commands_missing,
            "physics_lateness_us": self.physics_lateness.summary_us(),
            "send_lateness_us": self.send_lateness.summary_us(),
            "physics_late_events": [list(e) for e in self.late_events],
            "physics_late_events_total": self.late_events.total,
            "watchdog_events": [list(e) for e in self.watchdog_events],
            "watchdog_events_total": self.watchdog_events.total,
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
        self.close_code: str | None = None  # the protocol error code behind the close, if any
        self.realtime: _RealtimeStream | None = None
        self.hello_timer: asyncio.TimerHandle | None = None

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
                if dec.skip_bad_frame():  # NaN/Inf in a command before the hello: ignored
                    continue
                self.close_code = exc.code
                self.close(f"undecodable data from the controller: {exc}", refuse=True)
                return
            if frame.__class__ is CommandFrame:
                continue  # framed, before the hello: nothing moves before both hellos agree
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
        """Loop thread only (asyncio transports are not thread-safe)."""
        if not self.server.on_loop_thread():
            self.server.call_on_loop(self.send, data)
            return
        if not self.closed and self.transport is not None:
            self.transport.write(data)

    def close(self, reason: str, *, refuse: bool = False) -> None:
        """Close with ``reason`` (framed wire with ``refuse``: a refuse frame says it first).
        From another thread the close is handed to the loop thread."""
        if not self.server.on_loop_thread():
            self.server.call_on_loop(functools.partial(self.close, reason, refuse=refuse))
            return
        if self.closed:
            return
        self.close_reason = reason
        if self.hello_timer is not None:
            self.hello_timer.cancel()
            self.hello_timer = None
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
        self.lost_code: str | None = None  # the protocol error code behind ``lost``, if any
        self.closed = False
        self.closing = False      # a close has been handed to the loop thread
        self._buf = bytearray(RECV_CHUNK_BYTES)

    def receive(self, max_frames: int) -> list:
        """Commands that arrived: a list of (frame, None) or (None, problem). Bounded work:
        reads while less than MAX_PENDING_BYTES are undecoded, decodes ``max_frames``."""
        out: list = []
        if self.lost is not None:
            return out
        while self.decoder.pending_bytes < MAX_PENDING_BYTES:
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
        while len(out) < max_frames:
            try:
                frame = self.decoder.next_frame()
            except RemoteProtocolError as exc:
                if self.decoder.skip_bad_frame():
                    out.append((None, f"command rejected: {exc}"))
                    continue
                self.lost, self.lost_code = f"undecodable data from the controller: {exc}", exc.code
                return out
            if frame.__class__ is CommandFrame:
                out.append((frame, None))
            elif frame is NEED_DATA or frame is CLOSED:
                return out
        return out

    def wait(self, timeout_s: float, spin_s: float) -> bool:
        """Lockstep: wait for bytes, busy-polling ``spin_s`` first (an idle vCPU halts and
        takes tens of microseconds to wake at every step), then blocking (``spin_s`` 0: one
        blocking ``select``). True if readable."""
        end = time.perf_counter() + min(spin_s, timeout_s)
        fd = self.sock
        while spin_s > 0:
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


WARM_UP_SUBSTEPS = 25   # per phase: braked, zero duty, driven


def warm_up(cfg: Config, plant: Plant, wire: Wire) -> None:
    """Realtime, before the physics thread's loop: every code path of a session's start (the
    substeps braked, the first command, the drives enabled, a state frame encoded) run once
    on a throwaway plant of the same model and parameters. Their first calls cost 2-9 ms
    each here (lazy initialisation in the libraries, the kernels' dispatch): in the loop,
    at the controller's first command, that was a stale-data e-stop at every start."""
    twin = Plant(plant.model, plant.p)
    twin.reset(plant.q.copy())
    ep = PlantEndpoint(cfg, twin)
    ep.new_connection()
    ep.stream_started(twin.t_s)
    h = 1.0 / plant.p.physics_rate_hz
    hold = 0.01 * np.ones(plant.n)
    for seq, duty in enumerate((None, np.zeros(plant.n), hold)):
        if duty is not None:
            ep.receive(CommandFrame(duty, seq=seq), None, twin.t_s)
        for _ in range(WARM_UP_SUBSTEPS):
            state = ep.substep(h)
        encode(ep.state_frame(state), wire)
    ep.disconnect("warm-up done")


class PlantServer:
    """Serve ``plant`` to one controller at a time, paced by ``cfg.link.mode``."""

    def __init__(self, cfg: Config, plant: Plant, *, host: str, port: int,
                 recorder=None, clock=None) -> None:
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
        self._loop_thread: int | None = None
        self._stopping = asyncio.Event()
        self._hello = HelloFrame(self.n, self.period_s, self.mode, Role.PLANT)
        self.endpoint = PlantEndpoint(cfg, plant)
        self.endpoint.on_drives = self._drives_changed
        # the data path (physics thread or lockstep thread <-> loop thread): loop.py
        self.clock = clock if clock is not None else RealClock(spin_s=cfg.plant.wake_spin_s,
                                                               yield_until_s=50e-6)
        self._state_lock = threading.RLock()
        self.data = PlantLoop(self.endpoint, self.stats, self, clock=self.clock,
                              recorder=recorder, lock=self._state_lock,
                              send_timeout_s=cfg.plant.step_timeout_s)
        self._physics: threading.Thread | None = None
        self._physics_stop = threading.Event()
        # realtime: the physics thread's CPU, scheduling and collector (hil_timing/realtime.py;
        # a CPU this process may not use is an error here, ValueError)
        self.rt_plan = (plan_for("plant", cfg.plant, cfg.controller)
                        if self.mode is Mode.REALTIME and clock is None else None)
        self.failure: str | None = None
        self.bound_port = port
        # called on the loop thread when a controller's stream starts (after the hellos)
        self.on_streaming: Callable[[], None] | None = None

    @property
    def _rt(self) -> "_RealtimeStream | None":
        """The stream the data path serves (single assignments only, on either thread)."""
        return self.data.stream

    @_rt.setter
    def _rt(self, rt: "_RealtimeStream | None") -> None:
        self.data.stream = rt

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop_thread = threading.get_ident()
        self._server = await self._loop.create_server(lambda: _Connection(self), self.host, self.port,
                                                      reuse_address=True)
        self.bound_port = self._server.sockets[0].getsockname()[1]
        if self.mode is Mode.REALTIME:
            # The physics thread computes back to back when it runs behind; with the default
            # 5 ms GIL switch interval the loop thread (which sends the state frames) would
            # then wait up to 5 ms: the controller's stale-data limit. 100 us keeps it served.
            set_switch_interval()
            self._physics = threading.Thread(target=self._physics_thread, name="physics",
                                             daemon=True)
            self._physics.start()

    async def wait_closed(self) -> None:
        await self._stopping.wait()

    def stop_on_signals(self) -> None:
        """SIGINT and SIGTERM request an orderly stop; a second one forces the exit."""
        hits = 0

        def on_signal(signame: str) -> None:
            nonlocal hits
            hits += 1
            if hits > 1:
                log.error("second %s: forcing exit", signame)
                os._exit(130)
            self.request_stop(signame)

        for sig in (signal.SIGINT, signal.SIGTERM):
            self._loop.add_signal_handler(sig, on_signal, sig.name)  # type: ignore[union-attr]

    def on_loop_thread(self) -> bool:
        return self._loop_thread is None or threading.get_ident() == self._loop_thread

    def call_on_loop(self, fn, *args) -> None:
        """From a data-path thread: run ``fn(*args)`` on the loop thread (unless it stopped)."""
        try:
            self._loop.call_soon_threadsafe(fn, *args)  # type: ignore[union-attr]
        except RuntimeError:  # the loop is closed: the process is exiting
            pass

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
        with self._state_lock:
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
        with self._state_lock:
            self.endpoint.new_connection()
        self.stats.connections += 1
        log.info("controller connected from %s", conn.peer)
        self._event("connect", f"controller connected from {conn.peer}")
        if self.wire is Wire.FRAMED:
            conn.send(encode(self._hello, Wire.FRAMED))
            conn.hello_timer = self._loop.call_later(  # type: ignore[union-attr]
                self.cfg.plant.hello_timeout_s, self._hello_timeout, conn)
        else:
            self._start_streaming(conn)

    def _hello_timeout(self, conn: _Connection) -> None:
        conn.hello_timer = None
        if conn.closed or conn.hello_ok:
            return
        t = self.cfg.plant.hello_timeout_s
        reason = (f"no hello from controller {conn.peer} within {t:g} s of connecting "
                  f"(plant.hello_timeout_s = {t:g}): the framed wire starts with a hello from each "
                  "side; is the controller configured for link.wire = 'framed'? closing the "
                  "connection to free the controller slot")
        log.warning(reason)
        conn.close(reason, refuse=True)

    def on_hello(self, conn: _Connection, hello: HelloFrame) -> None:
        try:
            check_hello(self._hello, hello)
        except RemoteProtocolError as exc:
            log.error("refusing controller %s: %s", conn.peer, exc)
            conn.close(str(exc), refuse=True)
            return
        if not conn.hello_ok:
            conn.hello_ok = True
            if conn.hello_timer is not None:
                conn.hello_timer.cancel()
                conn.hello_timer = None
            self._start_streaming(conn)

    def _start_streaming(self, conn: _Connection) -> None:
        # A data-path thread takes the stream over (see _RealtimeStream): the physics thread
        # in realtime, a lockstep thread per connection in lockstep.
        conn.transport.pause_reading()
        conn.realtime = _RealtimeStream(conn)
        with self._state_lock:
            self.endpoint.stream_started(self.plant.t_s)  # the idle timeout counts from here
        self._rt = conn.realtime
        if self.on_streaming is not None:
            self.on_streaming()
        if self.mode is Mode.LOCKSTEP:
            threading.Thread(target=self._lockstep_thread, args=(conn.realtime,), name="lockstep",
                             daemon=True).start()

    def _lockstep_thread(self, rt: "_RealtimeStream") -> None:
        try:
            Lockstep(self.clock, self.cfg.plant.step_timeout_s, LOCKSTEP_SPIN_S).run(self.data, rt)
        except Exception as exc:  # noqa: BLE001 - a data-path bug must not wedge the slot
            if rt.closed:
                return  # the loop thread closed the stream under us (shutdown, takeover)
            log.exception("lockstep data path failed")
            self.data.close(rt, f"plant error in the lockstep data path: {exc!r}")

    def _physics_thread(self) -> None:
        reduce_timer_slack()
        h = 1.0 / self.plant.p.physics_rate_hz
        per_frame = max(1, int(round(self.plant.p.physics_rate_hz / self.cfg.plant.state_rate_hz)))
        spin_s, gc = self.cfg.plant.wake_spin_s, None
        if self.rt_plan is not None:
            warm_up(self.cfg, self.plant, self.wire)
            # this thread pinned (the loop thread moved off its CPU), SCHED_FIFO, the
            # collector out of the loop; under SCHED_FIFO the busy-wait is bounded
            plan = self.rt_plan.enter_critical()
            spin_s, gc = plan.spin_cap(spin_s, h), plan.gc
        pacing = OnDemand if self.cfg.plant.physics_pacing == "on_demand" else Realtime
        try:
            pacing(self.clock, h, per_frame, spin_s=spin_s, gc=gc).run(
                self.data, self._physics_stop.is_set)
        finally:
            if self.rt_plan is not None:
                self.rt_plan.leave_critical()

    # the data path's shell (loop.py), called from its thread --------------------------
    def close_stream(self, rt: "_RealtimeStream", reason: str) -> None:
        """Have the loop thread close the connection; the stream is no longer served."""
        self.call_on_loop(self._stream_close, rt, reason)

    def stream_lost(self, rt: "_RealtimeStream") -> None:
        self.call_on_loop(self._realtime_lost, rt)

    def diverged(self, why: str) -> None:
        self.failure = why
        self.call_on_loop(self.fail, why)

    def ended(self, why: str) -> None:
        log.info("%s", why)
        self.call_on_loop(self.request_stop, why)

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
            conn.close_code = rt.lost_code
            conn.close(rt.lost or "connection lost")

    def on_disconnect(self, conn: _Connection, reason: str) -> None:
        if conn is not self.active:
            return
        self.active = None
        with self._state_lock:
            self.endpoint.disconnect("no controller connected")
        self.stats.add_disconnect({"t_s": round(self.plant.t_s, 6), "peer": conn.peer,
                                   "reason": reason, "code": conn.close_code})
        log.info("controller %s disconnected: %s; drives disabled, waiting for a controller",
                 conn.peer, reason)
        self._event("disconnect", f"controller {conn.peer} disconnected: {reason}")

    def _event(self, kind: str, text: str) -> None:
        self.data.event(kind, text)

    # ------------------------------------------------------------------ realtime
    def _drives_changed(self, enabled: bool, reason: str) -> None:
        """The endpoint switched the drives (realtime; under the state lock)."""
        if self.endpoint.watchdog_trips != self.stats.watchdog_trips:
            self.stats.watchdog_trips = self.endpoint.watchdog_trips
            self.stats.watchdog_events.append((round(self.clock.now(), 6),))
            self._event("watchdog", reason)
        log.info("drives %s: %s", "enabled" if enabled else "disabled", reason)
        self._event("drives", f"drives {'enabled' if enabled else 'disabled'}: {reason}")

    def active_frame_bytes(self) -> int:
        from protocol import frame_size
        return frame_size(FrameKind.STATE, self.n, self.wire)
