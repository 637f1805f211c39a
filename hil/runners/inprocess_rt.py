"""In-process sessions on a simulated realtime clock, with the fault proxy's models on the
link: how ``hil sweep`` runs a configuration whose ``link.faults`` is set.

Lockstep cannot carry a network fault (a lost frame would stop the lockstep), so these
runs keep the realtime semantics of the two programs, on simulated time and therefore
deterministic (the same config and seed give the same bytes):

* the plant integrates substeps of ``1 / plant.physics_rate_hz`` with the last valid
  command it received, through the realtime server's own rules (``PlantEndpoint.receive``
  and ``PlantEndpoint.substep``): before every substep its drive watchdog disables the
  drives when no valid command arrived for ``plant.cmd_timeout_s``, and its standstill
  brake when every duty has been zero for ``plant.zero_duty_brake_s``;
* every ``1 / plant.state_rate_hz`` it publishes a state frame; the bytes go through the
  downstream fault models (``hil.faults.models``, the proxy's own code) and reach the
  controller at their release time plus ``link.delay_ms`` (whole ticks, as the executive);
* the firmware ticks at ``k T`` with the newest frame that has arrived, or none (its
  stale-data watchdog counts those), and sends its command ``sensor + compute +
  actuation`` later through the upstream faults, every tick as the realtime executive
  (all-zero duty when not driving, which the plant's standstill brake parks); the plant
  applies a command at the first substep at or after its arrival;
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

from controller_target.safety import State
from protocol import NEED_DATA, CommandFrame, Decoder, FrameKind, StateFrame, encode
from hil_config.schema import Config
from protocol.errors import RemoteProtocolError

from hil.errors import UserError
from hil.runners.inprocess import Session, make_session

CLOSING = ("reset_peer", "limit_data", "slow_close")
EPS_S = 1e-9   # simulated times closer than this are the same instant
IDLE_END_S = 2.0  # duration 0: a run stuck this long in SAFE_STOP or INIT_CHECK ends


def fault_set(cfg: Config, *, allow_closing: bool = False):
    """The FaultSet of ``cfg.link.faults`` (spec strings), or UserError naming the bad one
    (``allow_closing``: the TCP programs reconnect, in-process runs cannot)."""
    from hil.faults.spec import FaultError, FaultSet, parse_fault_spec

    faults = FaultSet()
    for i, text in enumerate(cfg.link.faults):
        try:
            spec = parse_fault_spec(text)
        except FaultError as exc:
            raise UserError(f"link.faults[{i + 1}] = {text!r}: {exc}") from None
        if not allow_closing and (spec.type in CLOSING or
                                  (spec.type == "stall" and spec.attributes.get("close"))):
            raise UserError(f"link.faults[{i + 1}] = {text!r}: a fault that closes the "
                            "connection is about TCP's close handshake, which in-process runs "
                            "do not have; use the TCP programs (hil up --via-proxy, hil fault "
                            "add)")
        try:
            faults.add(spec, 0.0)
        except FaultError as exc:
            raise UserError(f"link.faults[{i + 1}] = {text!r}: {exc}") from None
    return faults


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


class _Link:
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


def run_realtime_sim(cfg: Config, duration_s: float | None = None, *, on_step=None,
                     max_steps: int | None = None) -> Session:
    """Run a whole session on simulated realtime with ``cfg.link.faults`` on the link.

    ``on_step(k, frame, cmd)``: after tick ``k`` (``frame`` the state the firmware got or
    None, ``cmd`` the command it sent or None). Returns the Session with ``link_stats``
    and ``exit_detail`` added.
    """
    from controller_target.lockstep import command_frame, transport_delay_s

    faults = fault_set(cfg)
    s = make_session(cfg)
    plant, endpoint, fw = s.plant, s.endpoint, s.firmware
    n, wire = plant.n, cfg.link.wire
    T = cfg.controller.period_s
    rate = plant.p.physics_rate_hz
    n_sub = int(round(rate * T))
    per_frame = rate / cfg.plant.state_rate_hz
    if n_sub < 1 or abs(rate * T - n_sub) > 1e-6 or abs(per_frame - round(per_frame)) > 1e-6:
        raise UserError(f"link.faults needs the control period ({T:g} s) and the state-frame "
                        f"period (1/{cfg.plant.state_rate_hz:g} s) to be whole numbers of "
                        f"physics substeps (1/{rate:g} s)")
    per_frame = int(round(per_frame))
    h = 1.0 / rate
    d = cfg.controller.delays
    latency_s = (d.sensor_us + d.compute_us + d.actuation_us) * 1e-6
    delay_s = transport_delay_s(cfg)       # exact, as the executive (lockstep interpolates)
    stats = LinkStats()
    duration = cfg.scenario.duration_s if duration_s is None else duration_s
    idle_end_ticks = int(round(IDLE_END_S / T))
    seed = cfg.plant.seed
    connection = 0

    link: _Link | None = _Link(faults, n, wire, delay_s, seed, connection, 0.0)
    pending_loss: tuple[str, str] | None = None   # the plant closed: the firmware learns next tick
    fw.link_event("link_up", "in-process link (simulated realtime)")
    seq = 0
    exit_detail = ""
    k = 0

    def plant_closes(reason: str) -> None:
        nonlocal link, pending_loss
        link = None
        stats.link_losses += 1
        endpoint.disconnect(f"the plant closed the connection: {reason}")
        pending_loss = ("refused" if wire == "framed" else "link_lost",
                        f"the plant closed the connection: {reason}")

    def publish(ts: float) -> None:
        if link is not None:
            link.down.send(ts, encode(endpoint.state_frame(plant.state), wire))
            stats.state_frames_sent += 1

    while True:
        t = k * T
        # the link: a loss the plant caused is seen now; a lost link reconnects a tick later
        if pending_loss is not None:
            fw.link_event(*pending_loss)
            pending_loss = None
        elif link is None:
            connection += 1
            link = _Link(faults, n, wire, delay_s, seed, connection, t)
            endpoint.new_connection()
            stats.reconnects += 1
            fw.link_event("link_up", f"in-process link: reconnected (connection {connection + 1})")
        if (k * n_sub) % per_frame == 0:
            publish(t)
        # the controller ticks with the newest frame that has arrived
        frame = None
        if link is not None:
            try:
                frame = link.receive_state(t, stats)
            except RemoteProtocolError as exc:   # the controller drops the connection
                stats.undecodable += 1
                stats.link_losses += 1
                link, frame = None, None
                endpoint.disconnect(f"the controller dropped the connection: {exc}")
                fw.link_event(exc.code, f"bad data from the plant: {exc}")
        duty, enable = fw.tick(k, t, frame)
        cmd = None
        if link is not None:   # every tick, as the executive: all-zero duty parks the arm
            cmd = command_frame(seq, duty, ack=frame.seq if frame is not None else 0,
                                sim_time_s=t, enable=enable)
            seq += 1
            link.up.send(t + latency_s, encode(cmd, wire))   # + delay_s in the queue
            stats.commands_sent += 1
        if on_step is not None:
            on_step(k, frame, cmd)
        # the plant integrates one period, applying commands as they arrive
        for i in range(n_sub):
            ts = t + i * h
            if i and (k * n_sub + i) % per_frame == 0:
                publish(ts)
            if link is not None:
                for got, problem in link.receive_commands(ts, stats):
                    endpoint.receive(got, problem, ts)
                if link.lost is not None:
                    plant_closes(link.lost)
            endpoint.substep(h, ts)   # the drive rules at ts, then the physics
        k += 1
        if duration > 0 and k * T >= duration - 1e-12:
            exit_detail = "duration reached"
            break
        if duration <= 0 and fw.scenario_done():
            exit_detail = "scenario done"
            break
        if duration <= 0 and fw.state in (State.SAFE_STOP, State.INIT_CHECK) and \
                fw.sm.ticks_in_state(fw.tick_k) >= idle_end_ticks:
            exit_detail = (f"stuck in {fw.state.value} for {IDLE_END_S:g} s (no operator "
                           "in-process to reset it)")
            break
        if max_steps is not None and k >= max_steps:
            break
    stats.commands_duplicated = endpoint.commands_duplicated
    stats.commands_missing = endpoint.commands_missing
    stats.commands_applied = endpoint.commands_applied
    stats.commands_rejected = endpoint.commands_rejected
    stats.watchdog_trips = endpoint.watchdog_trips
    s.link_stats = stats  # type: ignore[attr-defined]
    s.exit_detail = exit_detail  # type: ignore[attr-defined]
    return s


def run_session(cfg: Config, duration_s: float | None = None, *, on_step=None,
                max_steps: int | None = None) -> Session:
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
