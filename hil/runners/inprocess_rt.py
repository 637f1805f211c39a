"""In-process sessions on a simulated realtime clock, with the fault proxy's models on the
link: how ``hil sweep`` runs a configuration whose ``link.faults`` is set.

Lockstep cannot carry a network fault (a lost frame would stop the lockstep), so these
runs keep the realtime semantics of the two programs, on simulated time and therefore
deterministic (the same config and seed give the same bytes):

* the plant integrates substeps of ``1 / plant.physics_rate_hz`` with the last valid
  command it received (``PlantEndpoint.decide``, as the realtime server); its drive
  watchdog disables the drives when no valid command arrived for ``plant.cmd_timeout_s``;
* every ``1 / plant.state_rate_hz`` it publishes a state frame; the bytes go through the
  downstream fault models (``hil.faults.models``, the proxy's own code) to the controller;
* the controller is the program's own loop body (``controller_target/loop.py``, as
  ``Executive.run_realtime``) on a SimClock: the firmware ticks at ``k T`` with the newest
  frame that has arrived (held ``link.delay_ms`` by its driver, as the executive does), or
  none (its stale-data watchdog counts those), and the driver's send rule sends a command
  every tick at exactly ``sensor + compute + actuation + link.delay_ms`` after the tick
  through the upstream faults (all-zero duty when not driving, which the plant's
  standstill brake parks); the plant applies a command at the first substep at or after
  its arrival;
* bytes that do not decode end the connection as they do over TCP: the controller drops
  it on bad state data (the firmware gets the decoder's code, e.g. ``byte_order``), the
  plant closes it on bad command data (a NaN/Inf command is only rejected); the plant's
  drives go off, what was in flight is lost, and the controller reconnects at the next
  tick on a fresh stream (its own backoff and the TCP handshake take no time here);
* fault windows (``start_s``) count from the session's t = 0 (under ``hil up --via-proxy``
  they count from the proxy's start).

Faults that close the connection (``reset_peer``, ``limit_data``, ``slow_close``,
``stall`` with ``close=true``) are refused: they are about the TCP close handshake, which
the in-process link does not have. With ``scenario.duration_s = 0`` a run also ends when
the firmware has been in SAFE_STOP or INIT_CHECK for 2 s (nobody can reset it in-process).
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass


from controller_target.link import LinkLost
from controller_target.driver import command_frame
from controller_target.safety import State
from protocol import NEED_DATA, CommandFrame, Decoder, FrameKind, StateFrame, Wire, encode
from hil_config.schema import Config
from hil_timing.clock import SimClock
from hil_timing.ticks import nearest_ticks, to_ticks
from protocol.errors import RemoteProtocolError

from hil.errors import UserError
from hil.faults.config import fault_set
from hil.runners.inprocess import Cores, make_cores

EPS_S = 1e-9   # simulated times closer than this are the same instant
IDLE_END_S = 2.0  # duration 0: a run stuck this long in SAFE_STOP or INIT_CHECK ends


@dataclass
class LinkStats:
    state_frames_sent: int = 0
    state_frames_received: int = 0
    states_duplicated: int = 0
    commands_sent: int = 0
    commands_applied: int = 0
    commands_rejected: int = 0
    commands_duplicated: int = 0
    commands_missing: int = 0
    undecodable: int = 0          # decode errors, both directions (each ends the connection,
    #                               except a NaN/Inf command the plant skips)
    link_losses: int = 0
    reconnects: int = 0
    watchdog_trips: int = 0


class _Direction:
    """One direction of one connection: the fault pipeline, then a queue ordered by
    release time."""

    def __init__(self, faults, stream: str, n: int, wire: str, delay_s: float, seed: int,
                 connection: int, t0: float) -> None:
        from hil.faults.models import Framing, Pipeline
        self.pipe = Pipeline(faults, stream, Framing.for_stream(stream, n, wire), t0=t0,
                             seed=seed, connection=connection)
        self.delay_s = delay_s
        self.q: list = []   # heap of (release_t, order, bytes)
        self.order = 0

    def _take(self, out) -> None:
        from hil.faults.models import Close
        for t, item in out:
            if isinstance(item, Close):  # pragma: no cover - closing faults are refused
                continue
            heapq.heappush(self.q, (t + self.delay_s, self.order, item))
            self.order += 1

    def send(self, t: float, data: bytes) -> None:
        self._take(self.pipe.feed(t, data))

    def due(self, t: float) -> list[bytes]:
        """Bytes that have arrived by ``t``, in order (``t`` is ``k T + i h``: a release
        time computed in another order, ``k T + ms``, may exceed it by an ulp)."""
        self._take(self.pipe.advance(t + EPS_S))
        out = []
        while self.q and self.q[0][0] <= t + EPS_S:
            out.append(heapq.heappop(self.q)[2])
        return out


class _SimConnection:
    """One TCP connection between the two programs, in process: both directions' faults
    and queues, and each end's decoder. A new one per (re)connection: what was in flight is
    lost, and the new stream starts on a frame boundary."""

    def __init__(self, faults, n: int, wire: str, delay_s: float, seed: int, connection: int,
                 t0: float) -> None:
        self.down = _Direction(faults, "downstream", n, wire, delay_s, seed, connection, t0)
        self.up = _Direction(faults, "upstream", n, wire, delay_s, seed, connection, t0)
        self.framed = wire == "framed"
        self.dec_state = Decoder(FrameKind.STATE, n, wire)
        self.dec_cmd = Decoder(FrameKind.COMMAND, n, wire)
        self.last_state_seq: int | None = None
        self.lost: str | None = None      # the plant closed it (bad command data)

    def receive_state(self, t: float, stats: "LinkStats") -> StateFrame | None:
        """Controller side at ``t``: the newest state frame that has arrived (framed-wire
        repeats dropped, as ``PlantLink``), or None; RemoteProtocolError on bad bytes."""
        frame = None
        for chunk in self.down.due(t):
            self.dec_state.feed(chunk)
            while (got := self.dec_state.next_frame()) is not NEED_DATA:
                if not isinstance(got, StateFrame):
                    continue
                if self.framed and self.last_state_seq == got.seq:
                    stats.states_duplicated += 1
                    continue
                self.last_state_seq = got.seq
                frame = got
                stats.state_frames_received += 1
        return frame

    def receive_commands(self, ts: float, stats: "LinkStats") -> list:
        """Plant side at ``ts``: ``[(CommandFrame | None, problem | None)]`` as the server's
        ``_RealtimeStream.receive``: a NaN/Inf command is rejected and skipped, any other
        bad byte sets ``lost`` (the plant closes the connection)."""
        out: list = []
        for chunk in self.up.due(ts):
            self.dec_cmd.feed(chunk)
            while True:
                try:
                    got = self.dec_cmd.next_frame()
                except RemoteProtocolError as exc:
                    stats.undecodable += 1
                    if self.dec_cmd.skip_bad_frame():
                        out.append((None, f"command rejected: {exc}"))
                        continue
                    self.lost = f"undecodable data from the controller: {exc}"
                    return out
                if got is NEED_DATA:
                    break
                if isinstance(got, CommandFrame):
                    out.append((got, None))
        return out


class SimRealtimeLink:
    """The controller's transport in process on simulated realtime: the plant endpoint at
    the other end of one faulty in-memory connection at a time (:class:`_SimConnection`), on the
    loop's SimClock. The controller half (``poll_state``, ``send_command``, ``connect``) is
    what the TCP link does, at ``clock.now()``; :meth:`plant_period` is the plant: one
    control period of physics substeps, applying the commands as they arrive."""

    address = "in-process"
    states_missing = send_stalls = 0

    def __init__(self, cfg: Config, s: Cores, faults, clock, stats: LinkStats) -> None:
        self.cfg, self.s, self.faults, self.clock, self.stats = cfg, s, faults, clock, stats
        self.plant, self.endpoint = s.plant, s.endpoint
        self.n, self.wire_name = s.plant.n, cfg.link.wire
        self.wire = Wire.parse(cfg.link.wire)
        T = cfg.controller.period_s
        rate = self.plant.p.physics_rate_hz
        self.T = T
        self.n_sub = n_sub = to_ticks(T, 1.0 / rate)
        per_frame = rate / cfg.plant.state_rate_hz
        if n_sub < 1 or abs(rate * T - n_sub) > 1e-6 or abs(per_frame - round(per_frame)) > 1e-6:
            raise UserError(f"link.faults needs the control period ({T:g} s) and the state-frame "
                            f"period (1/{cfg.plant.state_rate_hz:g} s) to be whole numbers of "
                            f"physics substeps (1/{rate:g} s)")
        self.per_frame = nearest_ticks(per_frame)
        self.h = 1.0 / rate
        self.seed = cfg.plant.seed
        self.connection = -1
        self.connects = 0
        self.link: _SimConnection | None = None
        self.pending_loss: tuple[str, str] | None = None  # the plant closed: seen next tick
        self._seq = 0
        self._published = -1          # the last tick whose boundary frame was published

    # ------------------------------------------------------------------ controller half
    @property
    def connected(self) -> bool:
        return self.link is not None or self.pending_loss is not None

    @property
    def states_duplicated(self) -> int:
        return self.stats.states_duplicated

    @property
    def states_received(self) -> int:
        return self.stats.state_frames_received

    @property
    def link_up_cause(self) -> str:
        return ("in-process link (simulated realtime)" if self.connection == 0 else
                f"in-process link: reconnected (connection {self.connection + 1})")

    def connect(self, timeout_s: float, backoff_s: float = 0.0, backoff_max_s: float = 0.0,
                should_stop=None) -> None:
        """A new connection at once (its own backoff and the TCP handshake take no time
        here): what was in flight on the old one is lost."""
        self.connection += 1
        self.link = _SimConnection(self.faults, self.n, self.wire_name, 0.0, self.seed, self.connection,
                          self.clock.now())
        if self.connection > 0:
            self.endpoint.new_connection()
            self.stats.reconnects += 1
        self.connects += 1

    def close(self, graceful: bool = False) -> None:
        self.link = None

    def poll_state(self) -> StateFrame | None:
        """The newest state frame that has arrived by now (LinkLost when the connection
        ended: the plant closed it, or its bytes do not decode: the controller drops it)."""
        t = self.clock.now()
        if self.pending_loss is not None:
            code, text = self.pending_loss
            self.pending_loss = None
            raise LinkLost(text, code)
        k = nearest_ticks(t / self.T)
        if k != self._published:      # the frame of the tick boundary, before the controller
            self._published = k
            if (k * self.n_sub) % self.per_frame == 0:
                self.publish(t)
        try:
            return self.link.receive_state(t, self.stats)
        except RemoteProtocolError as exc:   # the controller drops the connection
            self.stats.undecodable += 1
            self.stats.link_losses += 1
            self.link = None
            self.endpoint.disconnect(f"the controller dropped the connection: {exc}")
            raise LinkLost(f"bad data from the plant: {exc}", exc.code) from None

    def send_command(self, duty, *, ack: int = 0, sim_time_s: float = 0.0,
                     enable: bool = True) -> CommandFrame:
        """Sent now (the driver's due time: + latency + transport delay)."""
        cmd = command_frame(self._seq, duty, ack=ack, sim_time_s=sim_time_s, enable=enable)
        self._seq += 1
        self.link.up.send(self.clock.now(), encode(cmd, self.wire_name))
        self.stats.commands_sent += 1
        return cmd

    # ------------------------------------------------------------------ plant half
    def plant_closes(self, reason: str) -> None:
        self.link = None
        self.stats.link_losses += 1
        self.endpoint.disconnect(f"the plant closed the connection: {reason}")
        self.pending_loss = ("refused" if self.wire_name == "framed" else "link_lost",
                             f"the plant closed the connection: {reason}")

    def publish(self, ts: float) -> None:
        if self.link is not None:
            self.link.down.send(ts, encode(self.endpoint.state_frame(self.plant.state),
                                           self.wire_name))
            self.stats.state_frames_sent += 1

    def plant_period(self, k: int) -> None:
        """The plant integrates period ``k``, applying commands as they arrive."""
        endpoint, stats = self.endpoint, self.stats
        n_sub, per_frame, h = self.n_sub, self.per_frame, self.h
        t = k * self.T
        for i in range(n_sub):
            ts = t + i * h
            if i and (k * n_sub + i) % per_frame == 0:
                self.publish(ts)
            link = self.link
            if link is not None:
                for got, problem in link.receive_commands(ts, stats):
                    endpoint.receive(got, problem, ts)
                if link.lost is not None:
                    self.plant_closes(link.lost)
            endpoint.substep(h, ts)   # the drive rules at ts, then the physics


def run_realtime_sim(cfg: Config, duration_s: float | None = None, *, on_step=None,
                     max_steps: int | None = None) -> Cores:
    """Run a whole session on simulated realtime with ``cfg.link.faults`` on the link: the
    controller's loop body (``Executive.run_realtime`` on a SimClock: simulated-realtime
    pacing, the realtime driver's delays and send rule) over :class:`SimRealtimeLink`.

    ``on_step(k, frame, cmd)``: after tick ``k`` (``frame`` the state the firmware got or
    None, ``cmd`` the command it sent in that tick or None). Returns the Cores with
    ``link_stats`` and ``exit_detail`` added.
    """
    from controller_target.executive import Executive

    faults = fault_set(cfg)
    s = make_cores(cfg)
    stats = LinkStats()
    clock = SimClock()
    link = SimRealtimeLink(cfg, s, faults, clock, stats)
    duration = cfg.scenario.duration_s if duration_s is None else duration_s
    idle_end_ticks = to_ticks(IDLE_END_S, cfg.controller.period_s)

    def until(out):
        if duration <= 0 and out.state in (State.SAFE_STOP, State.INIT_CHECK) and \
                out.ticks_in_state >= idle_end_ticks:
            return (f"stuck in {out.state.value} for {IDLE_END_S:g} s (no operator "
                    "in-process to reset it)")
        return None

    def on_iteration(k, out, sent):
        if on_step is not None:
            on_step(k, out.frame, sent[-1] if sent else None)
        link.plant_period(k)

    loop = Executive(cfg, s.firmware, link, clock=clock, timing=False, max_ticks=max_steps,
                     until=until, on_iteration=on_iteration, quiet=True)
    loop.run_realtime(duration)
    stats.commands_duplicated = s.endpoint.commands_duplicated
    stats.commands_missing = s.endpoint.commands_missing
    stats.commands_applied = s.endpoint.commands_applied
    stats.commands_rejected = s.endpoint.commands_rejected
    stats.watchdog_trips = s.endpoint.watchdog_trips
    s.link_stats = stats  # type: ignore[attr-defined]
    s.exit_detail = "" if loop.exit_reason == "max ticks" else loop.exit_reason  # type: ignore[attr-defined]
    return s


def run_session(cfg: Config, duration_s: float | None = None, *, on_step=None,
                max_steps: int | None = None) -> Cores:
    """Lockstep when the link has no faults, simulated realtime when it has."""
    if cfg.link.faults:
        return run_realtime_sim(cfg, duration_s, on_step=on_step, max_steps=max_steps)
    from hil.runners.inprocess import run_lockstep
    return run_lockstep(cfg, duration_s, on_step=on_step, max_steps=max_steps)


def check_faults(cfg: Config) -> None:
    """Validate ``cfg.link.faults`` now (UserError), e.g. before a sweep is submitted."""
    if cfg.link.faults:
        fault_set(cfg)


__all__ = ["run_realtime_sim", "run_session", "check_faults", "fault_set", "LinkStats"]
