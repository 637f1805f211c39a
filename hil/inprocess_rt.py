"""In-process sessions on a simulated realtime clock, with the fault proxy's models on the
link: how ``hil sweep`` runs a configuration whose ``link.faults`` is set.

Lockstep cannot carry a network fault (a lost frame would stop the lockstep), so these
runs keep the realtime semantics of the two programs, on simulated time and therefore
deterministic (the same config and seed give the same bytes):

* the plant integrates in substeps of ``1 / plant.physics_rate_hz`` with the last valid
  command it received (``PlantEndpoint.decide``, as the realtime server), and its drive
  watchdog disables the drives when no valid command arrived for ``plant.cmd_timeout_s``;
* at every control period ``k T`` it publishes a state frame; the bytes go through the
  downstream pipeline of fault models (``hil.faults.models``, the proxy's own code) and
  reach the controller at their release time (plus ``link.delay_ms``);
* the firmware ticks at ``k T`` with the newest frame that has arrived, or none (its
  stale-data watchdog counts those ticks), and sends its command ``sensor + compute +
  actuation`` later (plus ``link.delay_ms``) through the upstream pipeline; on the raw
  wire it falls silent while the drives are off, as the realtime executive does;
* the plant applies a command at the first substep at or after its release time.

Faults that close the connection (``reset_peer``, ``limit_data``, ``slow_close``,
``stall`` with ``close=true``) need a reconnect, which only the TCP programs do: they are
refused with a message saying so.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from protocol import NEED_DATA, CommandFrame, Decoder, FrameKind, StateFrame, encode
from protocol.config import Config
from protocol.errors import ProtocolError

from .errors import UserError
from .inprocess import Session, make_session

CLOSING = ("reset_peer", "limit_data", "slow_close")
EPS_S = 1e-9   # simulated times closer than this are the same instant


def fault_set(cfg: Config, *, allow_closing: bool = False):
    """The FaultSet of ``cfg.link.faults`` (spec strings), or UserError naming the bad one
    (``allow_closing``: the TCP programs reconnect, in-process runs cannot)."""
    from .faults.models import Close  # noqa: F401  (imported with the models)
    from .faults.spec import FaultError, FaultSet, parse_fault_spec

    faults = FaultSet()
    for i, text in enumerate(cfg.link.faults):
        try:
            spec = parse_fault_spec(text)
        except FaultError as exc:
            raise UserError(f"link.faults[{i + 1}] = {text!r}: {exc}") from None
        if not allow_closing and (spec.type in CLOSING or
                                  (spec.type == "stall" and spec.attributes.get("close"))):
            raise UserError(f"link.faults[{i + 1}] = {text!r}: a fault that closes the "
                            "connection needs a reconnect, which in-process runs do not do; "
                            "use the TCP programs (hil up --via-proxy, hil fault add)")
        try:
            faults.add(spec, 0.0)
        except FaultError as exc:
            raise UserError(f"link.faults[{i + 1}] = {text!r}: {exc}") from None
    return faults


@dataclass
class LinkStats:
    state_frames_sent: int = 0
    state_frames_received: int = 0
    commands_sent: int = 0
    commands_applied: int = 0
    commands_rejected: int = 0
    undecodable: int = 0
    watchdog_trips: int = 0


class _Direction:
    """One direction: the fault pipeline, then a queue ordered by release time."""

    def __init__(self, faults, stream: str, n: int, wire: str, delay_s: float, seed: int) -> None:
        from .faults.models import Framing, Pipeline
        self.pipe = Pipeline(faults, stream, Framing.for_stream(stream, n, wire), t0=0.0,
                             seed=seed)
        self.delay_s = delay_s
        self.q: list = []   # heap of (release_t, order, bytes)
        self.order = 0

    def _take(self, out) -> None:
        from .faults.models import Close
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


def run_realtime_sim(cfg: Config, duration_s: float | None = None, *, on_step=None,
                     max_steps: int | None = None) -> Session:
    """Run a whole session on simulated realtime with ``cfg.link.faults`` on the link.

    ``on_step(k, frame, cmd)``: after tick ``k`` (``frame`` the state the firmware got or
    None, ``cmd`` the command it sent or None). Returns the Session (``link_stats`` added).
    """
    faults = fault_set(cfg)
    s = make_session(cfg)
    plant, endpoint, fw = s.plant, s.endpoint, s.firmware
    from controller_target.lockstep import command_frame

    n, wire = plant.n, cfg.link.wire
    T = cfg.controller.period_s
    n_sub = max(1, int(round(plant.p.physics_rate_hz * T)))
    h = T / n_sub
    d = cfg.controller.delays
    latency_s = (d.sensor_us + d.compute_us + d.actuation_us) * 1e-6
    delay_s = cfg.link.delay_ms * 1e-3
    down = _Direction(faults, "downstream", n, wire, delay_s, cfg.plant.seed)
    up = _Direction(faults, "upstream", n, wire, delay_s, cfg.plant.seed + 1)
    dec_state = Decoder(FrameKind.STATE, n, wire)
    dec_cmd = Decoder(FrameKind.COMMAND, n, wire)
    stats = LinkStats()
    timeout = cfg.plant.cmd_timeout_s
    cmd_duty = np.zeros(n)
    cmd_time = 0.0
    silent_when_off = wire == "raw"
    duration = cfg.scenario.duration_s if duration_s is None else duration_s
    fw.link_event("link_up", "in-process link (simulated realtime)")
    seq = 0
    last_ack = 0
    k = 0
    while True:
        t = k * T
        # the plant publishes its state
        down.send(t, encode(endpoint.state_frame(plant.state), wire))
        stats.state_frames_sent += 1
        # the controller ticks with the newest frame that has arrived
        frame = None
        for chunk in down.due(t):
            dec_state.feed(chunk)
            while True:
                try:
                    got = dec_state.next_frame()
                except ProtocolError:
                    stats.undecodable += 1
                    dec_state = Decoder(FrameKind.STATE, n, wire)  # as a reconnect would
                    break
                if got is NEED_DATA or not isinstance(got, StateFrame):
                    break
                frame = got
                stats.state_frames_received += 1
        if frame is not None:
            last_ack = frame.seq
        duty, enable = fw.tick(k, t, frame)
        cmd = None
        if enable or not silent_when_off:
            cmd = command_frame(seq, duty, ack=last_ack, sim_time_s=t, enable=enable)
            seq += 1
            up.send(t + latency_s, encode(cmd, wire))
            stats.commands_sent += 1
        if on_step is not None:
            on_step(k, frame, cmd)
        # the plant integrates one period, applying commands as they arrive
        for i in range(n_sub):
            ts = t + i * h
            for chunk in up.due(ts):
                dec_cmd.feed(chunk)
                while True:
                    try:
                        got = dec_cmd.next_frame()
                        problem = None
                    except ProtocolError as exc:
                        got, problem = None, str(exc)
                        dec_cmd = Decoder(FrameKind.COMMAND, n, wire)
                    if got is NEED_DATA:
                        break
                    if got is not None and not isinstance(got, CommandFrame):
                        continue
                    if endpoint.duplicate(got):
                        continue
                    new_duty, en, problem = endpoint.decide(got, problem)
                    if new_duty is not None:
                        cmd_duty, cmd_time = new_duty, ts
                        stats.commands_applied += 1
                    else:
                        stats.commands_rejected += 1
                    if en != plant.drives_enabled:
                        plant.set_drives(en)
                    if got is None:
                        break
            if plant.drives_enabled and ts - cmd_time > timeout + 1e-12:
                plant.set_drives(False)
                stats.watchdog_trips += 1
            plant.step(cmd_duty, h)
        k += 1
        if duration > 0 and k * T >= duration - 1e-12:
            break
        if duration <= 0 and fw.scenario_done():
            break
        if max_steps is not None and k >= max_steps:
            break
    s.link_stats = stats  # type: ignore[attr-defined]
    return s


def run_session(cfg: Config, duration_s: float | None = None, *, on_step=None,
                max_steps: int | None = None) -> Session:
    """Lockstep when the link has no faults, simulated realtime when it has."""
    if cfg.link.faults:
        return run_realtime_sim(cfg, duration_s, on_step=on_step, max_steps=max_steps)
    from .inprocess import run_lockstep
    return run_lockstep(cfg, duration_s, on_step=on_step, max_steps=max_steps)


def check_faults(cfg: Config) -> None:
    """Validate ``cfg.link.faults`` now (UserError), e.g. before a sweep is submitted."""
    if cfg.link.faults:
        fault_set(cfg)


__all__ = ["run_realtime_sim", "run_session", "check_faults", "fault_set", "LinkStats"]
