"""The firmware's TCP link to the plant: a blocking client socket, like an MCU's TCP stack.

The executive owns it and calls it from one thread: ``recv_state(timeout)`` (lockstep: wait
for the next state frame), ``poll_state()`` (realtime: drain what arrived, keep the newest),
``send_command(...)``. Connecting retries with exponential backoff; the framed wire
exchanges hello frames first and fails on a mismatch with both values named.

Every way the link can fail ends in :class:`LinkLost` (with the protocol error ``code`` when
the peer sent bad bytes: ``byte_order``, ``non_finite``, ``crc``, ...) or, when connecting,
:class:`LinkError` / :class:`LinkRefused`; the caller turns those into safety events.
"""

from __future__ import annotations

import errno
import select
import socket
import time

import numpy as np

from protocol import (CLOSED, NEED_DATA, CommandFrame, Decoder, FrameKind, HelloFrame, Mode,
                      RefuseFrame, RemoteProtocolError, Role, StateFrame, Wire, check_hello,
                      encode)
from hil_timing.clock import RealClock, yield_cpu

from controller_target.driver import command_frame
from protocol.sequence import SequenceTracker


# lockstep: busy-poll this long for the plant's answer before blocking; 0: block at once
# (plant_server/loop.py, LOCKSTEP_SPIN_S, says why 1 ms)
SPIN_S = 0.001


class LinkError(ConnectionError):
    """Could not (re)connect to the plant; the message says where and why."""


class LinkRefused(LinkError):
    """The plant refused this controller (another one is connected, or a hello mismatch)."""


class LinkMismatch(LinkRefused):
    """The plant and this controller disagree (hello mismatch): fix the config, don't retry."""


class LinkLost(ConnectionError):
    """An established link failed: EOF, reset, or bytes that violate the protocol."""

    def __init__(self, message: str, code: str = "link_lost") -> None:
        super().__init__(message)
        self.code = code


class PlantLink:
    def __init__(self, host: str, port: int, n: int, *, wire: str = "raw", mode: str = "lockstep",
                 period_s: float = 0.001, clock=None) -> None:
        self.host, self.port, self.n = host, port, n
        # connect deadlines, backoff and receive timeouts read this clock (tests pass a
        # SimClock); the lockstep busy-poll spins on the wall clock (it paces the CPU)
        self.clock = clock if clock is not None else RealClock()
        self.wire = Wire.parse(wire)
        self.mode = Mode.parse(mode)
        self.period_s = period_s
        self.sock: socket.socket | None = None
        self.decoder: Decoder | None = None
        self._seq = 0
        self._buf = bytearray(65536)
        self.connects = 0
        self.states_received = 0   # state frames decoded (realtime polls), superseded ones too
        self._last_read = 0        # bytes the last read took
        self.bytes_in = 0
        self.bytes_out = 0
        self.on_wire = None  # optional callback(direction, frame[, bytes sent]) for the recorder
        self._out = bytearray()
        self.send_stalls = 0
        self.spin_s = SPIN_S if self.mode is Mode.LOCKSTEP else 0.0
        self.state_seq = SequenceTracker()   # framed wire: repeats dropped, gaps counted

    MAX_UNSENT = 1 << 16

    @property
    def address(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def link_up_cause(self) -> str:
        """What the firmware is told when a connection comes up."""
        return f"connected to the plant at {self.address}"

    @property
    def connected(self) -> bool:
        return self.sock is not None

    # ------------------------------------------------------------------ connect
    def connect(self, timeout_s: float, backoff_s: float = 0.05, backoff_max_s: float = 1.0,
                should_stop=lambda: False) -> None:
        """Connect, retrying with exponential backoff for up to ``timeout_s``."""
        clock = self.clock
        deadline = clock.now() + timeout_s
        delay = backoff_s
        last = "no attempt"
        while True:
            try:
                sock = socket.create_connection((self.host, self.port),
                                                timeout=max(0.05, min(1.0, deadline - clock.now())))
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                self.adopt(sock)
                if self.wire is Wire.FRAMED:
                    self._handshake(deadline)
                break
            except LinkMismatch:
                raise  # the two configs disagree: retrying cannot help
            except LinkError as exc:  # refused while busy (maybe our own old connection still
                last = str(exc)       # closing), or the hello exchange failed on the way
            except socket.gaierror as exc:  # the name does not resolve (yet): retried too
                last = f"{exc.strerror or exc} (looking up {self.host!r})"
            except OSError as exc:
                last = exc.strerror or str(exc)
            if should_stop():
                raise LinkError(f"stopped while connecting to the plant at {self.address}")
            if clock.now() + delay > deadline:
                raise LinkError(f"cannot reach the plant at {self.address}: {last} (tried for "
                                f"{timeout_s:g} s); is plant_server running on that port?")
            clock.sleep_until(clock.now() + delay)
            delay = min(delay * 2, backoff_max_s)
        self.connects += 1

    def adopt(self, sock: socket.socket) -> None:
        """Use ``sock``, connected to the plant, from now on (a fresh stream: nothing
        buffered, no state seq seen). ``connect`` calls it; tests pass one end of a
        socketpair (the framed hello exchange is ``connect``'s, not done here)."""
        sock.settimeout(None)
        self.sock = sock
        self._out.clear()
        self.state_seq.reset()
        self.decoder = Decoder(FrameKind.STATE, self.n, self.wire)

    def _handshake(self, deadline: float) -> None:
        mine = HelloFrame(self.n, self.period_s, self.mode, Role.CONTROLLER)
        try:
            frame = self._read_frame(max(0.5, deadline - self.clock.now()))
        except LinkLost as exc:
            self.close()
            if exc.code == "refused":  # the plant sent a reason before closing
                raise LinkRefused(f"plant at {self.address} refused this controller: {exc}") from None
            raise LinkError(f"plant at {self.address} closed during the hello exchange: {exc}") from None
        if frame is None:
            self.close()
            raise LinkError(f"no hello from the plant at {self.address}")
        if isinstance(frame, RefuseFrame):
            self.close()
            raise LinkRefused(f"plant at {self.address} refused this controller: {frame.reason}")
        if not isinstance(frame, HelloFrame):
            self.close()
            raise LinkError(f"plant at {self.address} sent {type(frame).__name__} before its hello")
        try:
            check_hello(mine, frame)
        except RemoteProtocolError as exc:
            self.close()
            raise LinkMismatch(str(exc)) from None
        self._send(encode(mine, Wire.FRAMED))

    def close(self, graceful: bool = False) -> None:
        """Close the socket; ``graceful``: send FIN and drain what the plant still sends, so
        that the plant sees an orderly close instead of a reset."""
        sock, self.sock = self.sock, None
        if sock is None:
            return
        try:
            if graceful:
                sock.shutdown(socket.SHUT_WR)
                sock.settimeout(0.2)
                while sock.recv(65536):
                    pass
        except OSError:
            pass
        finally:
            sock.close()

    # ------------------------------------------------------------------ receive
    def _fill(self, timeout_s: float | None) -> bool:
        """Read what is available (waiting up to ``timeout_s``; None = don't wait); False
        if nothing was (the peer's close counts as something: the decoder reads it)."""
        sock = self.sock
        if sock is None:
            raise LinkLost("not connected")
        try:
            if timeout_s is not None:
                nbytes = self._spin_recv(sock, timeout_s)
                if nbytes is None:
                    return False
            else:
                nbytes = sock.recv_into(self._buf, len(self._buf), socket.MSG_DONTWAIT)
        except BlockingIOError:
            return False
        except OSError as exc:
            self.close()
            reason = "reset by peer" if exc.errno == errno.ECONNRESET else (exc.strerror or str(exc))
            raise LinkLost(f"link to the plant lost: {reason}", "link_lost") from None
        self.bytes_in += nbytes
        self._last_read = nbytes
        self.decoder.feed(memoryview(self._buf)[:nbytes] if nbytes else b"")  # type: ignore[union-attr]
        return True

    def _spin_recv(self, sock: socket.socket, timeout_s: float) -> int | None:
        """Wait for data: poll without sleeping for up to ``spin_s`` (lockstep), then block
        (``spin_s`` 0, the default: block at once, one ``select`` and one ``recv``).

        On a virtual machine an idle vCPU halts, and waking it costs tens of microseconds at
        every lockstep step; a busy poll keeps the core awake, but it also keeps it from the
        plant when the cores are shared (``SPIN_S``). Returns bytes read or None."""
        buf = self._buf
        end = time.perf_counter() + min(self.spin_s, timeout_s)
        while self.spin_s > 0:
            try:
                return sock.recv_into(buf, len(buf), socket.MSG_DONTWAIT)
            except BlockingIOError:
                if time.perf_counter() >= end:
                    break
                yield_cpu()  # give the core to anything runnable (other sessions, our writer)
        r, _, _ = select.select([sock], [], [], max(0.0, timeout_s - self.spin_s))
        if not r:
            return None
        return sock.recv_into(buf, len(buf), socket.MSG_DONTWAIT)

    def _next(self):
        try:
            frame = self.decoder.next_frame()  # type: ignore[union-attr]
        except RemoteProtocolError as exc:
            self.close()
            raise LinkLost(f"bad data from the plant: {exc}", exc.code) from None
        if frame is CLOSED:
            self.close()
            raise LinkLost("the plant closed the connection", "link_lost")
        if isinstance(frame, RefuseFrame):
            self.close()
            raise LinkLost(f"the plant closed the connection: {frame.reason}", "refused")
        return frame

    def _read_frame(self, timeout_s: float):
        deadline = self.clock.now() + timeout_s
        while True:
            frame = self._next()
            if frame is not NEED_DATA:
                return frame
            remaining = deadline - self.clock.now()
            if remaining <= 0:
                return None
            self._fill(remaining)

    @property
    def states_duplicated(self) -> int:
        """Framed wire: state frames whose seq repeated the previous one (dropped here)."""
        return self.state_seq.duplicated

    @property
    def states_missing(self) -> int:
        """Framed wire: state frames skipped by gaps in the seq."""
        return self.state_seq.missing

    def _duplicate(self, frame: StateFrame) -> bool:
        """Framed wire: count gaps and drop repeats of a state seq (raw frames have none)."""
        return self.wire is Wire.FRAMED and self.state_seq.duplicate(frame.seq)

    def recv_state(self, timeout_s: float) -> StateFrame | None:
        """Lockstep: the next state frame, or None after ``timeout_s`` without one."""
        frame = self._read_frame(timeout_s)
        if frame is not None and (frame.__class__ is not StateFrame or self._duplicate(frame)):
            return self.recv_state(timeout_s)  # a stray hello, or a duplicated state: skip
        if frame is not None and self.on_wire is not None:
            self.on_wire("downstream", frame)
        return frame

    def arrival_phase(self, period_s: float, frames: int = 20,
                      timeout_s: float = 0.1) -> float | None:
        """Realtime, once at a connection: the moment state frames arrive, as a clock time
        ``t`` with frames arriving at ``t + k period_s``: the median phase of ``frames``
        arrivals on the period's circle (a frame held up by anything, or two in a burst,
        moves only its own phase), each timed as the thread wakes from a blocking select,
        then read. None if fewer than half of them came within ``timeout_s``.

        It blocks, it does not spin: under SCHED_FIFO on the CPU it shares with the plant's
        physics thread (the default), a spin at the same priority kept the plant from
        running at all, so no frame came within the timeout, the releases were never put in
        step, and the plant's physics was held up 0.1 s at every start. Waking from a sleep
        is how each tick meets its frame too, so the wake-up's latency is in the phase
        found as it is in every release."""
        self.poll_state()   # what came before the call: its arrival was not seen
        sock, clock = self.sock, self.clock
        deadline = clock.now() + timeout_s
        times: list[float] = []
        while len(times) < frames:
            left = deadline - clock.now()
            if left <= 0:
                break
            r, _, _ = select.select([sock], [], [], left)
            if r:
                times.append(clock.now())
                self.poll_state()
        if len(times) < max(1, frames // 2):
            return None
        ref = times[-1]
        for _ in range(2):   # around the last arrival, then around the median found
            # each arrival's offset from ref on the period's circle, in [-T/2, T/2)
            phases = sorted(((t - ref + period_s / 2) % period_s) - period_s / 2 for t in times)
            ref += phases[len(phases) // 2]
        return ref

    def poll_state(self) -> StateFrame | None:
        """Realtime: drain everything received; return the newest state frame (or None).
        A read that finds nothing, or fewer bytes than it could take (the kernel had no
        more), ends it: one system call a tick when the frame of the tick is all there is
        (it was a select, a read and a select)."""
        newest = None
        short = False
        while True:
            frame = self._next()
            if frame is NEED_DATA:
                if short or not self._fill(None):
                    return newest
                short = self._last_read < len(self._buf)
                continue
            if frame.__class__ is StateFrame and not self._duplicate(frame):
                self.states_received += 1
                if self.on_wire is not None:
                    self.on_wire("downstream", frame)
                newest = frame

    # ------------------------------------------------------------------ send
    def send_command(self, duty: np.ndarray, *, ack: int = 0, sim_time_s: float = 0.0,
                     enable: bool = True) -> CommandFrame:
        frame = command_frame(self._seq, duty, ack=ack, sim_time_s=sim_time_s, enable=enable)
        self._seq += 1
        return self.send_frame(frame)

    def send_frame(self, frame: CommandFrame) -> CommandFrame:
        data = encode(frame, self.wire)
        self._send(data)
        if self.on_wire is not None:
            self.on_wire("upstream", frame, data)
        return frame

    def _send(self, data: bytes) -> None:
        """Send without ever blocking the control loop.

        What the kernel does not take stays in an outgoing buffer that is flushed first on
        the next send; if the plant stops reading long enough for ``MAX_UNSENT`` bytes to pile
        up, the link is declared lost (the plant's drive watchdog has tripped long before).
        """
        sock = self.sock
        if sock is None:
            raise LinkLost("not connected")
        out = self._out
        out += data
        try:
            sent = sock.send(out, socket.MSG_DONTWAIT)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            self.close()
            raise LinkLost(f"link to the plant lost while sending: {exc.strerror or exc}") from None
        self.bytes_out += sent
        del out[:sent]
        if out:
            self.send_stalls += 1
            if len(out) > self.MAX_UNSENT:
                self.close()
                raise LinkLost(f"the plant has not read {len(out)} bytes of commands: link stalled",
                               "stalled")
