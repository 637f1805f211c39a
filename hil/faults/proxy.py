"""The network-fault proxy: the asyncio shell that moves bytes through the fault models.

``client -> proxy (listen) -> upstream server`` is the *upstream* stream (controller ->
plant), the way back is *downstream*. Each accepted client gets a connection to the
upstream server and a :class:`~hil.faults.models.Pipeline` per direction, built from the
faults current at that moment and following every later change live; everything the faults
decide (delays, cuts, closes, resets) is in the models, the shell only writes bytes, keeps a
timer per connection and closes sockets::

    async with FaultProxy(ProxyConfig(listen=("127.0.0.1", 0), upstream=("127.0.0.1", 50001),
                                      control=None)) as proxy:
        proxy.add_fault(FaultSpec("latency", "downstream", {"ms": 20}))
        host, port = proxy.listen_address

Data path: asyncio Protocols (no streams), TCP_NODELAY on both sockets; with no fault on a
stream the bytes skip the pipeline. Backpressure: a side whose write buffer is full pauses
reading on the other side, and so do faults holding more than ``max_held_bytes``.

Closing: when a close (FIN, or a reset from a peer or from ``reset_peer``) comes out of
either direction's faults, both sides are closed the same way: FIN after the pending writes,
or RST (SO_LINGER 0). The proxy never waits on a peer without a named timeout.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import struct
from collections import deque
from dataclasses import dataclass, field

from hil_timing.clock import RealClock

from hil.faults.api import ControlAPI, serve_control
from hil.faults.models import Close, Framing, Pipeline
from hil.faults.spec import (DOWNSTREAM, INF, UPSTREAM, FaultEntry, FaultError, FaultLimit, FaultSet,
                   FaultSpec, parse_fault_spec)

log = logging.getLogger("hil.proxy")

Address = tuple[str, int]
LINGER_RST = struct.pack("ii", 1, 0)


@dataclass(frozen=True)
class ProxyConfig:
    """Where the proxy listens and forwards to, and its named limits.

    ``control`` None: no HTTP control API (faults only through the Python API). ``n`` and
    ``wire`` give the frame sizes the frame-aware faults cut at (state frames downstream,
    command frames upstream). ``seed`` seeds every random choice of the faults.
    """

    listen: Address = ("127.0.0.1", 50011)
    upstream: Address = ("127.0.0.1", 50001)
    control: Address | None = ("127.0.0.1", 8474)
    n: int = 6
    wire: str = "raw"
    seed: int = 0
    connect_timeout_s: float = 2.0
    close_timeout_s: float = 5.0
    shutdown_timeout_s: float = 2.0
    max_held_bytes: int = 16 << 20
    max_faults: int = 32   # every chunk visits every fault of its stream: 2000 faults took
    #                        the round trip's p99 from 5.5 to 93 ms

    def __post_init__(self) -> None:
        if not isinstance(self.seed, int) or self.seed < 0:
            raise FaultError(f"seed = {self.seed!r}: expected an integer >= 0")
        if not isinstance(self.n, int) or self.n < 1:
            raise FaultError(f"n = {self.n!r}: expected the number of joints, an integer >= 1")
        if not isinstance(self.max_faults, int) or self.max_faults < 1:
            raise FaultError(f"max_faults = {self.max_faults!r}: expected an integer >= 1")
        for what in ("connect_timeout_s", "close_timeout_s", "shutdown_timeout_s"):
            if not getattr(self, what) > 0:
                raise FaultError(f"{what} = {getattr(self, what)!r}: expected seconds > 0")


@dataclass
class ProxyStats:
    connections: int = 0
    upstream_failures: int = 0
    closes: deque = field(default_factory=lambda: deque(maxlen=50))
    totals: dict = field(default_factory=lambda: {
        s: {"bytes_in": 0, "bytes_out": 0, "frames_in": 0, "frames_out": 0}
        for s in (UPSTREAM, DOWNSTREAM)})


def _why(exc: OSError) -> str:
    """``Address already in use`` rather than asyncio's long wrapper of it."""
    return os.strerror(exc.errno) if exc.errno else str(exc)


def _peer(transport: asyncio.BaseTransport) -> str:
    peer = transport.get_extra_info("peername")
    return f"{peer[0]}:{peer[1]}" if peer else "?"


class _Side(asyncio.Protocol):
    """One socket of a proxied connection: the client's or the upstream server's."""

    def __init__(self, link: "_ProxiedConnection", name: str) -> None:
        self.link = link
        self.name = name
        self.transport: asyncio.Transport | None = None
        self.lost = False
        self.eof = False
        self.paused_by_peer = False   # the other side's write buffer is full
        self.paused_by_faults = False  # the faults hold too much of what we sent
        self.reading = True

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        sock = transport.get_extra_info("socket")
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:  # pragma: no cover - not TCP
                pass
        self.link.side_made(self)

    def data_received(self, data: bytes) -> None:
        self.link.on_data(self, data)

    def eof_received(self) -> bool:
        self.eof = True
        self.link.on_eof(self)
        return True  # the link closes this transport when the close has gone through the faults

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost = True
        self.link.on_lost(self, exc)

    def pause_writing(self) -> None:
        self.link.on_write_pressure(self, True)

    def resume_writing(self) -> None:
        self.link.on_write_pressure(self, False)

    def write(self, data: bytes) -> None:
        if not self.lost and self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def update_reading(self) -> None:
        want = not (self.paused_by_peer or self.paused_by_faults)
        if want == self.reading or self.transport is None or self.lost:
            return
        self.reading = want
        if self.transport.is_closing():
            return
        if want:
            self.transport.resume_reading()
        else:
            self.transport.pause_reading()

    def close(self, rst: bool) -> None:
        if self.transport is None or self.lost:
            return
        if rst:
            sock = self.transport.get_extra_info("socket")
            try:
                if sock is not None:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, LINGER_RST)
            except OSError:  # pragma: no cover - already gone
                pass
            self.transport.abort()
        else:
            self.transport.close()


class _ProxiedConnection:
    """A client connection, its upstream connection and a pipeline per direction."""

    def __init__(self, proxy: "FaultProxy", index: int) -> None:
        self.proxy = proxy
        self.index = index
        self.clock = proxy.clock
        t = self.clock()
        cfg = proxy.cfg
        self.up = Pipeline(proxy.faults, UPSTREAM, proxy.framing[UPSTREAM], t0=t,
                           seed=cfg.seed, connection=index)
        self.down = Pipeline(proxy.faults, DOWNSTREAM, proxy.framing[DOWNSTREAM], t0=t,
                             seed=cfg.seed, connection=index)
        self.client = _Side(self, "client")
        self.server = _Side(self, "upstream server")
        self.closed: Close | None = None
        self.peer = "?"
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at = INF
        self._connect_task: asyncio.Task | None = None
        self._abort_timer: asyncio.TimerHandle | None = None

    # -- lifecycle ----------------------------------------------------------------------
    def side_made(self, side: _Side) -> None:
        if side is self.client:
            self.peer = _peer(side.transport)
            if self.closed is not None:
                # Closed between the accept and now (asyncio hands the socket over one loop
                # turn after creating the link): a reset_peer that fired when a fault change
                # poked every link, or the proxy stopping. Close the socket the same way now;
                # left open, the client would keep a connection that nothing serves.
                side.close(self.closed.rst)
                return
            side.transport.pause_reading()  # until the upstream connection is there
            side.reading = False
            self._connect_task = asyncio.get_running_loop().create_task(self._connect())

    async def _connect(self) -> None:
        host, port = self.proxy.cfg.upstream
        loop = asyncio.get_running_loop()
        timeout = self.proxy.cfg.connect_timeout_s
        try:
            await asyncio.wait_for(loop.create_connection(lambda: self.server, host, port), timeout)
        except (OSError, asyncio.TimeoutError) as exc:
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else (
                f"no answer within {timeout:g} s" if isinstance(exc, asyncio.TimeoutError) else str(exc))
            self.proxy._stats.upstream_failures += 1
            self.close(Close(False, f"cannot connect to upstream {host}:{port} ({why}); closed "
                                    "the client. Is the plant running there? (hil proxy --upstream)"),
                       level=logging.WARNING)
            return
        if self.closed is not None:
            self.server.close(self.closed.rst)
            return
        self.client.reading = False
        self.client.update_reading()
        self.poke()

    def close(self, close: Close, level: int = logging.INFO) -> None:
        """Close both sides (FIN after pending writes, or RST) and stop the faults' timers."""
        if self.closed is not None:
            return
        self.closed = close
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._connect_task is not None and not self._connect_task.done():
            self._connect_task.cancel()
        self.client.close(close.rst)
        self.server.close(close.rst)
        if not close.rst:  # a peer that never reads must not keep the connection forever
            self._abort_timer = asyncio.get_running_loop().call_later(
                self.proxy.cfg.close_timeout_s, self.abort)
        log.log(level, "connection %d from %s closed%s: %s", self.index, self.peer,
                " with RST" if close.rst else "", close.reason)
        self.proxy._closed(self)
        self._maybe_gone()

    def _maybe_gone(self) -> None:
        if self.closed is None:
            return
        server_done = self.server.lost or self.server.transport is None
        if (self.client.lost or self.client.transport is None) and server_done:
            if self._abort_timer is not None:
                self._abort_timer.cancel()
                self._abort_timer = None
            self.proxy._gone(self)

    def abort(self) -> None:
        for side in (self.client, self.server):
            if side.transport is not None and not side.lost:
                side.transport.abort()

    # -- data ---------------------------------------------------------------------------
    def _route(self, side: _Side) -> tuple[Pipeline, _Side]:
        return (self.up, self.server) if side is self.client else (self.down, self.client)

    def on_data(self, side: _Side, data: bytes) -> None:
        if self.closed is not None:
            return
        pipe, dest = self._route(side)
        if pipe.passthrough:
            pipe.count_passthrough(len(data))
            dest.write(data)
            return
        self._deliver(pipe.feed(self.clock(), data), dest)
        self._after()

    def on_eof(self, side: _Side) -> None:
        if self.closed is not None:
            return
        pipe, dest = self._route(side)
        self._deliver(pipe.close(self.clock(), Close(False, f"the {side.name} closed the connection")),
                      dest)
        self._after()

    def on_lost(self, side: _Side, exc: Exception | None) -> None:
        if self.closed is None and not side.eof:
            pipe, dest = self._route(side)
            what = (f"the {side.name} reset the connection ({exc})" if exc
                    else f"the {side.name} connection was lost")
            self._deliver(pipe.close(self.clock(), Close(exc is not None, what)), dest)
            self._after()
        self._maybe_gone()

    def on_write_pressure(self, side: _Side, full: bool) -> None:
        source = self.server if side is self.client else self.client
        source.paused_by_peer = full
        source.update_reading()

    def _deliver(self, items: list, dest: _Side) -> None:
        for _, item in items:
            if item.__class__ is Close:
                self.close(item)
                return
            dest.write(item)

    def _after(self) -> None:
        if self.closed is not None:
            return
        cap = self.proxy.cfg.max_held_bytes
        for pipe, source in ((self.up, self.client), (self.down, self.server)):
            held = pipe.held_bytes
            if held > cap or (source.paused_by_faults and held > cap // 2):
                source.paused_by_faults = True
            else:
                source.paused_by_faults = False
            if source is not self.client or self.server.transport is not None:
                source.update_reading()
        self._schedule()

    # -- timers -------------------------------------------------------------------------
    def _schedule(self) -> None:
        when = min(self.up.next_deadline(), self.down.next_deadline())
        if when == self._timer_at:
            return
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._timer_at = when
        if when < INF:
            loop = asyncio.get_running_loop()
            self._timer = loop.call_later(max(0.0, when - self.clock()), self._on_timer)

    def _on_timer(self) -> None:
        self._timer = None
        self._timer_at = INF
        self.poke()

    def poke(self) -> None:
        """Let the faults act at the current time (timers due, faults added or removed)."""
        if self.closed is not None:
            return
        now = self.clock()
        self._deliver(self.up.advance(now), self.server)
        if self.closed is None:
            self._deliver(self.down.advance(now), self.client)
        self._after()


class FaultProxy:
    """Forward ``cfg.listen`` to ``cfg.upstream`` through the faults of :attr:`faults`.

    Fault control (the HTTP API calls the same methods): :meth:`add_fault`,
    :meth:`update_fault`, :meth:`remove_fault`, :meth:`clear_faults`; every change reaches
    the open connections at once. ``start_s`` of a fault counts from when it is added.
    """

    def __init__(self, cfg: ProxyConfig = ProxyConfig(), faults: FaultSet | None = None,
                 clock=None) -> None:
        self.cfg = cfg
        self.faults = faults if faults is not None else FaultSet()
        self.clock = clock or RealClock().now
        self.t0 = self.clock()
        self.framing = {s: Framing.for_stream(s, cfg.n, cfg.wire) for s in (UPSTREAM, DOWNSTREAM)}
        self._stats = ProxyStats()
        self.listen_address: Address | None = None
        self.control_address: Address | None = None
        self._links: set[_ProxiedConnection] = set()
        self._idle = asyncio.Event()
        self._idle.set()
        self._stopped = asyncio.Event()
        self._server: asyncio.Server | None = None
        self._control: asyncio.Server | None = None
        self._next_index = 0

    # -- lifecycle ----------------------------------------------------------------------
    async def start(self) -> "FaultProxy":
        """Listen (data, then control); OSError if an address is taken."""
        loop = asyncio.get_running_loop()
        host, port = self.cfg.listen
        try:
            self._server = await loop.create_server(self._accept, host, port, reuse_address=True)
        except OSError as exc:
            raise OSError(exc.errno, f"cannot listen for controllers on {host}:{port} "
                                     f"({_why(exc)})") from None
        self.listen_address = self._server.sockets[0].getsockname()[:2]
        if self.cfg.control is not None:
            try:
                self._control = await serve_control(ControlAPI(self), *self.cfg.control)
            except OSError as exc:
                self._server.close()
                raise OSError(exc.errno, "cannot listen for control requests on %s:%d (%s)"
                              % (*self.cfg.control, _why(exc))) from None
            self.control_address = self._control.sockets[0].getsockname()[:2]
        return self

    async def stop(self, why: str = "stopping") -> None:
        """Stop listening, close every connection (FIN), wait ``shutdown_timeout_s`` for them
        to go, then abort the rest."""
        if self._stopped.is_set():
            return
        for server in (self._server, self._control):
            if server is not None:
                server.close()
        for link in list(self._links):
            link.close(Close(False, f"proxy {why}"))
        try:
            await asyncio.wait_for(self._idle.wait(), self.cfg.shutdown_timeout_s)
        except asyncio.TimeoutError:
            log.warning("%d connection(s) did not close within %g s: aborted", len(self._links),
                        self.cfg.shutdown_timeout_s)
            for link in list(self._links):
                link.abort()
            await asyncio.sleep(0)
        self._stopped.set()

    async def wait_stopped(self) -> None:
        await self._stopped.wait()

    async def __aenter__(self) -> "FaultProxy":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    def _accept(self) -> _Side:
        link = _ProxiedConnection(self, self._next_index)
        self._next_index += 1
        self._stats.connections += 1
        self._links.add(link)
        self._idle.clear()
        return link.client

    def _closed(self, link: _ProxiedConnection) -> None:
        self._stats.closes.append({"connection": link.index, "peer": link.peer,
                                   "t_s": round(self.now_s(), 6), "rst": link.closed.rst,
                                   "reason": link.closed.reason})

    def _gone(self, link: _ProxiedConnection) -> None:
        if link not in self._links:
            return
        self._links.discard(link)
        for stream, pipe in ((UPSTREAM, link.up), (DOWNSTREAM, link.down)):
            tot = self._stats.totals[stream]
            for key, value in pipe.as_dict().items():
                if key in tot:
                    tot[key] += value
        if not self._links:
            self._idle.set()

    # -- faults -------------------------------------------------------------------------
    def now_s(self) -> float:
        """Seconds since the proxy was created."""
        return self.clock() - self.t0

    def add_fault(self, spec: "FaultSpec | dict | str") -> FaultEntry:
        """Add a fault (a spec, its JSON dict, or a spec string such as
        ``"stall:downstream,start_s=2,duration_s=0.1"``); it acts on open connections at once."""
        if isinstance(spec, str):
            spec = parse_fault_spec(spec)
        elif isinstance(spec, dict):
            spec = FaultSpec.from_json(spec)
        cap = self.cfg.max_faults
        if len(self.faults) >= cap and spec.name not in {e.spec.name for e in self.faults}:
            raise FaultLimit(f"the proxy holds {len(self.faults)} faults, the most it accepts "
                             f"(max_faults = {cap}: every chunk passes every fault of its "
                             "stream); remove one (hil fault remove NAME) or all (hil fault "
                             f"clear) before adding {spec.name!r}")
        entry = self.faults.add(spec, self.clock())
        log.info("fault added: %s: %s", spec.name, spec.describe())
        self._poke_all()
        return entry

    def update_fault(self, name: str, changes: dict) -> FaultEntry:
        entry = self.faults.update(name, changes)
        log.info("fault updated: %s: %s", name, entry.spec.describe())
        self._poke_all()
        return entry

    def remove_fault(self, name: str) -> FaultEntry:
        entry = self.faults.remove(name)
        log.info("fault removed: %s", name)
        self._poke_all()
        return entry

    def clear_faults(self) -> list[FaultEntry]:
        gone = self.faults.clear()
        if gone:
            log.info("faults cleared: %s", ", ".join(e.spec.name for e in gone))
        self._poke_all()
        return gone

    def _poke_all(self) -> None:
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            return  # not serving yet: connections will see the faults when they come
        for link in list(self._links):
            link.poke()

    def describe_fault(self, entry: FaultEntry) -> dict:
        return entry.to_json(self.clock(), self.t0)

    def describe_faults(self) -> list[dict]:
        return [self.describe_fault(e) for e in self.faults]

    def stats(self) -> dict:
        streams = {}
        for stream in (UPSTREAM, DOWNSTREAM):
            tot = dict(self._stats.totals[stream])
            held = 0
            for link in self._links:
                d = (link.up if stream == UPSTREAM else link.down).as_dict()
                held += d.pop("held_bytes")
                for key, value in d.items():
                    tot[key] += value
            streams[stream] = {**tot, "held_bytes": held}
        return {
            "uptime_s": round(self.now_s(), 6),
            "listen": "%s:%d" % self.listen_address if self.listen_address else None,
            "upstream": "%s:%d" % self.cfg.upstream,
            "wire": self.cfg.wire, "n": self.cfg.n, "seed": self.cfg.seed,
            "frame_bytes": {s: self.framing[s].frame_bytes for s in (UPSTREAM, DOWNSTREAM)},
            "connections": {"total": self._stats.connections, "open": len(self._links),
                            "upstream_failures": self._stats.upstream_failures},
            "streams": streams,
            "faults": {e.spec.name: dict(e.counters) for e in self.faults},
            "closes": list(self._stats.closes),
        }
