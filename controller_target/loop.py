"""The controller's loop body: one iteration per control tick, whatever paces it.

Per iteration ``k``::

    release   the pacing policy releases it (hil_timing/pacing.py): Periodic (realtime:
              absolute deadlines on the wall clock), SimulatedRealtime (the same on a
              SimClock: in-process fault runs), Lockstep (the plant's state frame)
    receive   the newest state frame (realtime: what arrived; lockstep: the one released
              on), through the driver's delay line (controller_target/driver.py)
    admin     the admin endpoint's pending changes, at the tick boundary
    tick      out = Firmware.tick(k, t_s, frame): one TickOutput
    send      the driver's send rule: a command every tick while connected, sent when due
              (realtime: at exactly t + latency + transport delay; lockstep: at once)
    record    the recorder and the trace read ``out``
    next      finished? (duration, scenario done, stop requested); the pacing policy picks
              the next iteration (realtime: an overrun skips the missed deadlines)

The transport is anything with :class:`~controller_target.link.PlantLink`'s interface: the
TCP link (the controller program, ``controller_target/executive.py``) or an in-memory one
(``hil/runners``: the in-process lockstep and simulated-realtime runners). Link failures
become safety events (the firmware goes to SAFE_STOP) and the loop reconnects (lockstep:
at once with the connect timeout; realtime: at the next releases, with backoff); a
reconnect counts as the reset that SAFE_STOP needs.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from hil_config.schema import Config
from hil_timing.clock import RealClock
from hil_timing.stats import BoundedLog, LatencyStats

from controller_target.driver import latency_s, transport_delay_s
from controller_target.link import LinkError, LinkLost, LinkMismatch

log = logging.getLogger("controller")

RECONNECT_TIMEOUT_S = 0.2   # realtime: a reconnect attempt inside the loop stays this short
SYNC_FRAMES = 20            # realtime: state frames timed to put the releases in step with
SYNC_TIMEOUT_S = 0.1        # ... within this long


@dataclass
class TickStats:
    ticks: int = 0
    overruns: int = 0
    lateness: LatencyStats = field(default_factory=LatencyStats)
    compute: LatencyStats = field(default_factory=LatencyStats)
    rtt: LatencyStats = field(default_factory=LatencyStats)
    reconnects: int = 0
    link_losses: BoundedLog = field(default_factory=BoundedLog)
    # realtime: (t_s of the release whose iteration overran, cycles skipped), bounded
    overrun_events: BoundedLog = field(default_factory=lambda: BoundedLog(64, 1984))
    wall_s: float = 0.0           # wall-clock time of the run loop (steps per second = ticks / wall_s)

    def as_dict(self) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns,
                "lateness_us": self.lateness.summary_us(), "compute_us": self.compute.summary_us(),
                "rtt_us": self.rtt.summary_us(), "reconnects": self.reconnects,
                "link_losses": self.link_losses[-50:],
                "link_losses_total": self.link_losses.total}


class ControllerLoop:
    """The loop body over a transport, a pacing policy and a driver (module docstring).

    ``clock``: what ``now()`` the loop reads for its statistics and connect backoff
    (RealClock by default; the pacing policy has its own, the same one in practice).
    ``timing``: measure compute time and round trips (False in-process: the recorder gets
    NaN there, as before). ``max_ticks``: stop after that many ticks. ``until(out)``: an
    extra end condition, returning the exit reason or None. ``on_iteration(k, out, sent)``:
    called at the end of each iteration with the commands sent in it (a list).
    ``quiet``: link losses and reconnects are logged at debug level (in-process runs).
    """

    def __init__(self, cfg: Config, firmware, link, admin=None, recorder=None, trace=None, *,
                 clock=None, timing: bool = True, max_ticks: int | None = None,
                 until: Callable | None = None, on_iteration: Callable | None = None,
                 quiet: bool = False) -> None:
        self.cfg = cfg
        self.fw = firmware
        self.link = link
        self.admin = admin
        self.recorder = recorder  # hil_recording.writer.ControllerRecorder (or None)
        self.trace = trace        # controller_target.trace.TraceRing (or None)
        self.clock = clock if clock is not None else RealClock()
        self.timing_on = timing
        self.max_ticks = max_ticks
        self.until = until
        self.on_iteration = on_iteration
        self._log_link = log.debug if quiet else log.error   # link losses (quiet: in-process)
        self.period_s = cfg.controller.period_s
        self.stats = TickStats()
        self.latency_s = latency_s(cfg)
        self.stop_requested = False
        self.exit_reason = "running"
        self.measure_rtt = timing
        self._sent_at: dict[int, float] = {}
        self._t_start = 0.0
        self._state_owed = False  # lockstep: a command was sent, its state not yet received
        self.open_ended = False   # realtime with duration 0: runs until stopped
        # realtime on the wall clock with controller.release_sync = 'state_frames': the
        # releases this long after a state frame's arrival (None: free phase)
        self.release_offset_s: float | None = None
        self.last: object = None  # the last TickOutput

    # ------------------------------------------------------------------ helpers
    def request_stop(self, why: str = "stop requested") -> None:
        """Stop at the next tick boundary; ``why`` becomes the exit reason (first one wins)."""
        if not self.stop_requested:
            self.exit_reason = why
        self.stop_requested = True

    def _drain_admin(self) -> None:
        if self.admin is not None:
            self.admin.service(self._apply_admin, self._snapshot, self.fw.state)

    def _apply_admin(self, req) -> dict:
        """Control thread: a parsed, validated change (never status: the admin thread
        serves that from the snapshot)."""
        reply = self.fw.apply_admin(req)
        if self.recorder is not None:
            self.recorder.admin(req.as_dict(), reply)
        return reply

    def _snapshot(self) -> dict:
        """Control thread, when a status was asked for: copies of fixed-size state only."""
        s = self.stats
        timing = {"ticks": s.ticks, "overruns": s.overruns, "lateness": s.lateness.copy(),
                  "compute": s.compute.copy(), "rtt": s.rtt.copy(), "reconnects": s.reconnects,
                  "wall_s": self.clock.now() - self._t_start if self._t_start else 0.0,
                  "states_duplicated": self.link.states_duplicated,
                  "states_missing": self.link.states_missing,
                  "send_stalls": self.link.send_stalls}
        return {"firmware": self.fw.snapshot(), "timing": timing}

    def timing(self) -> dict:
        s = self.stats
        return {"ticks": s.ticks, "overruns": s.overruns, "lateness_us": s.lateness.summary_us(),
                "compute_us": s.compute.summary_us(), "rtt_us": s.rtt.summary_us(),
                "stale_ticks": self.fw.stale_ticks, "reconnects": s.reconnects,
                # late releases after which the velocity estimate was held (architecture.md)
                "velocity_holds": self.fw.velocity_holds,
                "wall_s": round(s.wall_s, 6),
                "states_duplicated": self.link.states_duplicated,
                "states_missing": self.link.states_missing,
                "send_stalls": self.link.send_stalls,
                # when the overruns were (release t_s, cycles skipped): first 64, newest 1984
                "overrun_events": [list(e) for e in s.overrun_events],
                "overrun_events_total": s.overrun_events.total}

    def _lost(self, exc: LinkLost) -> None:
        self.stats.link_losses.append({"tick": self.stats.ticks, "code": exc.code, "reason": str(exc)})
        self._log_link("%s", exc)
        if self.recorder is not None:
            self.recorder.link_event(exc.code, str(exc))
        self.fw.link_event(exc.code, str(exc))

    def _connect(self, timeout_s: float) -> bool:
        lc = self.cfg.link
        try:
            self.link.connect(timeout_s, lc.connect_backoff_s, lc.connect_backoff_max_s,
                              should_stop=lambda: self.stop_requested)
        except LinkMismatch:
            raise
        except LinkError as exc:
            if not self.stop_requested:
                log.error("%s", exc)
            return False
        self._state_owed = False
        if self.link.connects > 1:
            self.stats.reconnects += 1
            log.log(logging.DEBUG if self._log_link is log.debug else logging.INFO,
                    "reconnected to the plant at %s", self.link.address)
        cause = self.link.link_up_cause
        if self.recorder is not None:
            self.recorder.link_event("link_up", cause)
        self.fw.link_event("link_up", cause)
        return True

    def _finished(self, t_s: float, duration_s: float, out) -> bool:
        if duration_s > 0 and t_s >= duration_s - 1e-12:
            self.request_stop("duration reached")
            return True
        if duration_s <= 0 and out.done:
            if not self.open_ended:
                self.request_stop("scenario done")
                return True
            if self.cfg.scenario.when_done == "repeat":
                self.fw.restart_scenario("scenario repeats (scenario.when_done = repeat)")
        if self.until is not None and not self.stop_requested:
            why = self.until(out)
            if why is not None:
                self.request_stop(why)
                return True
        if self.max_ticks is not None and self.stats.ticks >= self.max_ticks:
            self.request_stop("max ticks")
            return True
        return self.stop_requested

    def shutdown(self) -> None:
        """Drives off first: one last command with zero duty and the enable flag clear."""
        if self.recorder is not None:
            self.recorder.link_event("shutdown", "controller shutting down")
        self.fw.link_event("shutdown", "controller shutting down")
        if self.link.connected:
            try:
                if self._state_owed:
                    # lockstep: one command per state frame; take the state our last command
                    # earned before sending the drives-off one (else we would run ahead)
                    self.link.recv_state(min(1.0, self.cfg.plant.step_timeout_s))
                    self._state_owed = False
                self.link.send_command(np.zeros(self.fw.n), enable=False)
            except LinkLost:
                pass
        self.link.close(graceful=True)

    def _send_due(self, driver, until: float, now: float) -> list:
        """Send every command the driver has due before ``until`` (the next release),
        each at its due time; returns the frames sent."""
        sent = []
        while driver.next_due() < until:
            due = driver.next_due()
            if due > now:
                now = self.clock.sleep_until(due)
            c = driver.pop_due(now)
            if c is None:   # pragma: no cover - the clock woke early
                now = self.clock.now()
                continue
            try:
                frame = self.link.send_command(c.duty, ack=c.ack, sim_time_s=c.sim_time_s,
                                               enable=c.enable)
            except LinkLost as exc:
                self._lost(exc)
                driver.reset()
                break
            sent.append(frame)
            if self.measure_rtt:
                self._sent_at[frame.seq] = now
                if len(self._sent_at) > 4096:
                    self._sent_at.pop(next(iter(self._sent_at)))
        return sent

    def _rtt_realtime(self, frame, now: float) -> float:
        """Framed wire: the state's ack is the last command the plant applied."""
        if self.link.wire.value == "framed" and frame.ack in self._sent_at:
            rtt = now - self._sent_at.pop(frame.ack)
            self.stats.rtt.add(rtt)
            # the firmware's loop delay: its latency and the emulated transport, plus the wire
            self.fw.observe_round_trip(rtt + self.latency_s + 2 * transport_delay_s(self.cfg))
            return rtt
        return math.nan

    def _record(self, out, late: float, compute: float, rtt: float) -> None:
        if self.recorder is not None:
            self.recorder.tick(out, late, compute, rtt)
        if self.trace is not None:
            self.trace.maybe_add(out.k, out.t_s, out.state, out.q_ref, out.q, out.duty)

    # ------------------------------------------------------------------ lockstep
    def run_lockstep_body(self, pacing, driver, duration_s: float) -> str:
        """The loop paced by the plant's state frames (``pacing.Lockstep`` over
        ``link.recv_state``); time is simulated, ``k T``."""
        T = self.period_s
        clock = self.clock
        timed = self.timing_on
        nan = math.nan
        k = 0
        sent_at = None
        step_timeout = pacing.timeout_s
        # per tick: bound methods and what stays fixed for the run, looked up once
        link, stats = self.link, self.stats
        release, receive, command, pop_due = (pacing.release, driver.receive, driver.command,
                                              driver.pop_due)
        tick = self.fw.tick
        send = link.send_command
        admin = self.admin is not None
        record = self.recorder is not None or self.trace is not None
        on_iteration = self.on_iteration
        while not self.stop_requested:
            if not link.connected:
                if k > 0 and not self.cfg.link.reconnect:
                    self.exit_reason = "link lost (reconnect disabled)"
                    break
                if not self._connect(self.cfg.link.connect_timeout_s):
                    if not self.stop_requested:
                        self.exit_reason = "plant unreachable"
                    break
                driver.reset()
                sent_at = None
            try:
                now, t_s, _, got = release(k)
                self._state_owed = False
                t_rx = clock.now() if timed else nan
                if got is None:
                    raise LinkLost(f"no state frame from the plant for {step_timeout:g} s in "
                                   "lockstep", "stale")
                rtt = t_rx - sent_at if sent_at is not None else nan
                if sent_at is not None:
                    stats.rtt.add(rtt)
                if admin:
                    self._drain_admin()
                frame = receive(now, got)
                self.last = out = tick(k, t_s, frame)
                command(now, t_s, out.duty, out.enable, frame)
                if timed:
                    compute = clock.now() - t_rx
                    stats.compute.add(compute)
                else:
                    compute = nan
                c = pop_due(now)
                sent = send(c.duty, ack=c.ack, sim_time_s=c.sim_time_s, enable=c.enable)
                self._state_owed = True
                if timed:
                    sent_at = clock.now()
                if record:
                    self._record(out, nan, compute, rtt)
                if on_iteration is not None:
                    on_iteration(k, out, [sent])
            except LinkLost as exc:
                self._lost(exc)
                continue
            stats.ticks += 1
            k += 1
            if self._finished(k * T, duration_s, out):
                break
        return self.exit_reason

    # ------------------------------------------------------------------ realtime
    def run_realtime_body(self, pacing, driver, duration_s: float) -> str:
        """The loop on a clock (``pacing.Periodic`` or ``pacing.SimulatedRealtime``): the
        first connection gets the whole connect timeout before the clock starts (in a
        container the plant's name may not resolve yet); reconnects stay short, in the
        loop, with backoff."""
        clock = self.clock
        lc = self.cfg.link
        next_connect = -math.inf
        backoff = lc.connect_backoff_s
        if not self._connect(lc.connect_timeout_s):
            if not self.stop_requested:
                self.exit_reason = "plant unreachable"
            return self.exit_reason
        at = None
        if self.release_offset_s is not None:   # in step with the state frames
            arrival = self.link.arrival_phase(1.0 / self.cfg.plant.state_rate_hz,
                                              SYNC_FRAMES, SYNC_TIMEOUT_S)
            if arrival is not None:
                T, now = self.period_s, clock.now()
                at = arrival + self.release_offset_s
                at += max(0, math.ceil((now - at) / T)) * T   # the first such moment ahead
            else:
                log.info("fewer than %d state frames within %g s of the connection: the "
                         "releases are not put in step with them (controller.release_sync)",
                         SYNC_FRAMES // 2, SYNC_TIMEOUT_S)
        pacing.start(at)
        k = 0
        connects, last_rx = self.link.connects, clock.now()
        # the stream's rate check (firmware.tick): frames received, and the framed wire's
        # seq gaps (frames sent but lost are not late)
        received = self.link.states_received + self.link.states_missing
        while not self.stop_requested:
            rel = pacing.release(k)
            now, t_s, late = rel.now, rel.t_s, rel.late
            self.stats.lateness.add(late)
            frame = None
            rtt = math.nan
            if not self.link.connected and now >= next_connect:
                if self.stop_requested:
                    break
                if self._connect(min(RECONNECT_TIMEOUT_S, lc.connect_timeout_s)):
                    backoff = lc.connect_backoff_s
                else:
                    if k == 0 or not lc.reconnect:
                        self.exit_reason = "plant unreachable" if k == 0 else "link lost (reconnect disabled)"
                        break
                    next_connect = clock.now() + backoff
                    backoff = min(2 * backoff, lc.connect_backoff_max_s)
            if self.link.connected:   # (a reconnect polls at once: what came with it counts)
                if self.link.connects != connects:   # a new connection: its silence starts now
                    connects, last_rx = self.link.connects, now
                try:
                    got = self.link.poll_state()
                    if got is not None:
                        last_rx = now
                    elif now - last_rx > lc.silence_timeout_s:
                        # connected but silent (half-open, a proxy that stopped forwarding):
                        # the stale-data check has e-stopped long ago; drop it and reconnect
                        self.link.close()
                        raise LinkLost(f"no state frame from the plant for "
                                       f"{now - last_rx:.1f} s (link.silence_timeout_s = "
                                       f"{lc.silence_timeout_s:g} s); reconnecting", "stale")
                except LinkLost as exc:
                    self._lost(exc)
                    got = None
                    driver.reset()
                if got is not None and self.measure_rtt:
                    rtt = self._rtt_realtime(got, now)
                frame = driver.receive(now, got)
            count = self.link.states_received + self.link.states_missing
            arrived, received = count - received, count
            self._drain_admin()
            self.last = out = self.fw.tick(k, t_s, frame, arrived)
            compute = clock.now() - now
            self.stats.compute.add(compute)
            sent = []
            if self.link.connected:
                # every tick, drives on or off (the driver's send rule); sent when due
                driver.command(now, t_s, out.duty, out.enable, frame)
                sent = self._send_due(driver, pacing.deadline(k + 1), clock.now())
            self._record(out, late, compute, rtt)
            if self.on_iteration is not None:
                self.on_iteration(k, out, sent)
            self.stats.ticks += 1
            k += 1
            if self._finished(pacing.elapsed(k, t_s), duration_s, out):
                break
            k = pacing.next(k, now)
            if pacing.overruns != self.stats.overruns:
                self.stats.overrun_events.append((round(t_s, 4),
                                                  pacing.overruns - self.stats.overruns))
                self.stats.overruns = pacing.overruns
        return self.exit_reason


__all__ = ["ControllerLoop", "TickStats"]
