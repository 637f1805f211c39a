"""The executive: the firmware's timer interrupt, around the pure firmware core.

realtime: absolute deadlines ``t0 + k T`` with a precise sleep (``hil_timing.clock.RealClock``;
never ``asyncio.sleep``, whose timers round to 1 ms). An overrun (a tick released after the
next deadline) is handled as ros2_control does: the missed cycles are counted, the deadline
skips forward to the next one in the future, and a warning is printed at most once a second.

lockstep: the plant's state frames pace the loop; time is simulated (``k T``), so the same
firmware code sees the same inputs whatever the machine's speed.

Both modes emulate the firmware's delays: the sensor + compute + actuation latency (seed
002 section 6.2: about 5 + 20 + 100 us) delays the command inside the period (realtime:
on the wall clock; lockstep: the plant applies it that many physics substeps into the
period), and ``link.delay_ms`` adds a transport delay in each direction (whole ticks).

Link failures become safety events (the firmware goes to SAFE_STOP) and the executive
reconnects with backoff; a reconnect counts as the reset that SAFE_STOP needs.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hil_timing.clock import RealClock, reduce_timer_slack
from hil_config.schema import Config
from hil_timing.stats import BoundedLog, LatencyStats

from controller_target.link import LinkError, LinkLost, LinkMismatch, PlantLink
from controller_target.lockstep import LockstepController, transport_delay_s, transport_ticks

log = logging.getLogger("controller")


@dataclass
class TickStats:
    ticks: int = 0
    overruns: int = 0
    lateness: LatencyStats = field(default_factory=LatencyStats)
    compute: LatencyStats = field(default_factory=LatencyStats)
    rtt: LatencyStats = field(default_factory=LatencyStats)
    reconnects: int = 0
    link_losses: BoundedLog = field(default_factory=BoundedLog)
    wall_s: float = 0.0           # wall-clock time of the run loop (steps per second = ticks / wall_s)

    def as_dict(self) -> dict:
        return {"ticks": self.ticks, "overruns": self.overruns,
                "lateness_us": self.lateness.summary_us(), "compute_us": self.compute.summary_us(),
                "rtt_us": self.rtt.summary_us(), "reconnects": self.reconnects,
                "link_losses": self.link_losses[-50:],
                "link_losses_total": self.link_losses.total}


class FirmwareTap:
    """Stands in for the firmware in LockstepController and keeps what each tick was given
    (``t_s``, ``frame``: after the transport delay line) and returned, for the recorder."""

    __slots__ = ("fw", "n", "t_s", "frame", "out")

    def __init__(self, fw) -> None:
        self.fw, self.n = fw, fw.n
        self.t_s, self.frame, self.out = 0.0, None, None

    def tick(self, k: int, t_s: float, frame):
        self.t_s, self.frame = t_s, frame
        self.out = self.fw.tick(k, t_s, frame)
        return self.out


class Executive:
    def __init__(self, cfg: Config, firmware, link: PlantLink, admin=None, recorder=None,
                 trace=None) -> None:
        self.cfg = cfg
        self.fw = firmware
        self.link = link
        self.admin = admin
        self.recorder = recorder  # hil_recording.writer.ControllerRecorder (or None)
        self.trace = trace        # controller_target.trace.TraceRing (or None)
        self.period_s = cfg.controller.period_s
        self.stats = TickStats()
        d = cfg.controller.delays
        self.latency_s = (d.sensor_us + d.compute_us + d.actuation_us) * 1e-6
        self.transport_ticks = transport_ticks(cfg)
        self.stop_requested = False
        self.exit_reason = "running"
        self._sent_at: dict[int, float] = {}
        self._t_start = 0.0
        self._state_owed = False  # lockstep: a command was sent, its state not yet received
        self.open_ended = False   # realtime with duration 0: runs until stopped
        self._last_warn = -math.inf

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
                  "wall_s": time.perf_counter() - self._t_start if self._t_start else 0.0,
                  "states_duplicated": self.link.states_duplicated,
                  "states_missing": self.link.states_missing,
                  "send_stalls": self.link.send_stalls}
        return {"firmware": self.fw.snapshot(), "timing": timing}

    def timing(self) -> dict:
        s = self.stats
        return {"ticks": s.ticks, "overruns": s.overruns, "lateness_us": s.lateness.summary_us(),
                "compute_us": s.compute.summary_us(), "rtt_us": s.rtt.summary_us(),
                "stale_ticks": self.fw.stale_ticks, "reconnects": s.reconnects,
                "wall_s": round(s.wall_s, 6),
                "states_duplicated": self.link.states_duplicated,
                "states_missing": self.link.states_missing,
                "send_stalls": self.link.send_stalls}

    def _lost(self, exc: LinkLost) -> None:
        self.stats.link_losses.append({"tick": self.stats.ticks, "code": exc.code, "reason": str(exc)})
        log.error("%s", exc)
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
            log.info("reconnected to the plant at %s", self.link.address)
        cause = f"connected to the plant at {self.link.address}"
        if self.recorder is not None:
            self.recorder.link_event("link_up", cause)
        self.fw.link_event("link_up", cause)
        return True

    def _finished(self, t_s: float, duration_s: float) -> bool:
        if duration_s > 0 and t_s >= duration_s - 1e-12:
            self.request_stop("duration reached")
            return True
        if duration_s <= 0 and self.fw.scenario_done():
            if not self.open_ended:
                self.request_stop("scenario done")
                return True
            if self.cfg.scenario.when_done == "repeat":
                self.fw.restart_scenario("scenario repeats (scenario.when_done = repeat)")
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

    # ------------------------------------------------------------------ lockstep
    def run_lockstep(self, duration_s: float) -> str:
        """Run until ``duration_s`` of simulated time (0: until the scenario is done)."""
        t_start = self._t_start = time.perf_counter()
        try:
            return self._run_lockstep(duration_s)
        finally:
            self.stats.wall_s = time.perf_counter() - t_start

    def _run_lockstep(self, duration_s: float) -> str:
        T = self.period_s
        rec = self.recorder
        fw_in = FirmwareTap(self.fw) if rec is not None else self.fw
        core = LockstepController(self.cfg, fw_in)
        step_timeout = self.cfg.plant.step_timeout_s + 1.0
        k = 0
        sent_at = None
        while not self.stop_requested:
            if not self.link.connected:
                if k > 0 and not self.cfg.link.reconnect:
                    self.exit_reason = "link lost (reconnect disabled)"
                    break
                if not self._connect(self.cfg.link.connect_timeout_s):
                    if not self.stop_requested:
                        self.exit_reason = "plant unreachable"
                    break
                core.link_reset()
                sent_at = None
            try:
                frame = self.link.recv_state(step_timeout)
                self._state_owed = False
                t_rx = time.perf_counter()
                if frame is None:
                    raise LinkLost(f"no state frame from the plant for {step_timeout:g} s in "
                                   "lockstep", "stale")
                rtt = t_rx - sent_at if sent_at is not None else math.nan
                if sent_at is not None:
                    self.stats.rtt.add(rtt)
                self._drain_admin()
                cmd = core.step(k, frame)
                compute = time.perf_counter() - t_rx
                self.stats.compute.add(compute)
                self.link.send_frame(cmd)
                self._state_owed = True
                sent_at = time.perf_counter()
                if rec is not None:
                    rec.tick(k, fw_in.t_s, fw_in.frame, fw_in.out, self.fw, math.nan, compute, rtt)
                if self.trace is not None:
                    self.trace.maybe_add(k, self.fw.t_s, self.fw.state, self.fw.q_ref, self.fw.q,
                                         self.fw.duty)
            except LinkLost as exc:
                self._lost(exc)
                continue
            self.stats.ticks += 1
            k += 1
            if self._finished(k * T, duration_s):
                break
        return self.exit_reason

    # ------------------------------------------------------------------ realtime
    def run_realtime(self, duration_s: float) -> str:
        """Run on the wall clock for ``duration_s`` (0: until the scenario is done)."""
        t_start = self._t_start = time.perf_counter()
        self.open_ended = duration_s <= 0
        try:
            return self._run_realtime(duration_s)
        finally:
            self.stats.wall_s = time.perf_counter() - t_start

    def _run_realtime(self, duration_s: float) -> str:
        reduce_timer_slack()
        sys.setswitchinterval(100e-6)  # the admin thread gets the GIL within 0.1 ms
        # On a VM an idle vCPU halts; waking it costs hundreds of microseconds of lateness
        # (sometimes ms) and makes the next tick 2-3x slower; controller.wake_spin_s >=
        # the period keeps the core awake (docs/benchmarks.md). The spin yields the core
        # to anything runnable until 50 us before the release.
        clock = RealClock(spin_s=self.cfg.controller.wake_spin_s, yield_until_s=50e-6)
        T = self.period_s
        delay_s = transport_delay_s(self.cfg)   # exact: the wall clock keeps fractions
        inbox: deque = deque()   # (release_time, frame) when a transport delay is set
        outbox: deque = deque()  # (send_time, duty, enable, ack, t)
        next_connect = -math.inf
        backoff = self.cfg.link.connect_backoff_s
        # the first connection gets the whole connect timeout before the clock starts (in a
        # container the plant's name may not resolve yet); reconnects stay short, in the loop
        if not self._connect(self.cfg.link.connect_timeout_s):
            if not self.stop_requested:
                self.exit_reason = "plant unreachable"
            return self.exit_reason
        t0 = clock.now()
        k = 0
        while not self.stop_requested:
            deadline = t0 + k * T
            now = clock.sleep_until(deadline)
            late = now - deadline
            self.stats.lateness.add(late)
            t_s = now - t0
            frame = None
            rtt = math.nan
            if self.link.connected:
                try:
                    got = self.link.poll_state()
                except LinkLost as exc:
                    self._lost(exc)
                    got = None
                    inbox.clear()
                    outbox.clear()
                if got is not None:
                    rtt = self._rtt_realtime(got, now)
                    if delay_s > 0:
                        inbox.append((now + delay_s, got))
                    else:
                        frame = got
                while inbox and inbox[0][0] <= now:
                    frame = inbox.popleft()[1]
            elif now >= next_connect:
                if self.stop_requested:
                    break
                if self._connect(min(0.2, self.cfg.link.connect_timeout_s)):
                    backoff = self.cfg.link.connect_backoff_s
                else:
                    if k == 0 or not self.cfg.link.reconnect:
                        self.exit_reason = "plant unreachable" if k == 0 else "link lost (reconnect disabled)"
                        break
                    next_connect = clock.now() + backoff
                    backoff = min(2 * backoff, self.cfg.link.connect_backoff_max_s)
            self._drain_admin()
            duty, enable = self.fw.tick(k, t_s, frame)
            compute = clock.now() - now
            self.stats.compute.add(compute)
            if self.link.connected:
                # every tick, drives on or off: outside READY/RUNNING/HOLD and the e-stop
                # ramp the duty is exactly zero, which the plant answers with its brakes
                # (docs/protocol.md, "Safe states"); silence would read as a dead controller
                # sensor + compute + actuation latency inside the period, on the wall clock
                send_at = now + self.latency_s + delay_s
                ack = frame.seq if frame is not None else 0
                outbox.append((send_at, duty, enable, ack, t_s))
                if delay_s == 0:
                    clock.sleep_until(send_at)
                self._send_due(outbox, clock.now())
            if self.recorder is not None:
                self.recorder.tick(k, t_s, frame, (duty, enable), self.fw, late, compute, rtt)
            if self.trace is not None:
                self.trace.maybe_add(k, t_s, self.fw.state, self.fw.q_ref, self.fw.q, duty)
            self.stats.ticks += 1
            k += 1
            if self._finished(t_s, duration_s):
                break
            late = clock.now() - (t0 + k * T)
            if late > 0:  # overrun: the next release is already past
                missed = int(late // T) + 1
                self.stats.overruns += missed
                k += missed
                if now - self._last_warn > 1.0:
                    self._last_warn = now
                    log.warning("overrun: tick %d ended %.0f us after the next deadline; %d "
                                "cycle(s) skipped (%d so far)", k - missed, late * 1e6, missed,
                                self.stats.overruns)
        return self.exit_reason

    def _send_due(self, outbox: deque, now: float) -> None:
        while outbox and outbox[0][0] <= now + 1e-6:
            _, duty, enable, ack, t_s = outbox.popleft()
            try:
                frame = self.link.send_command(duty, ack=ack, sim_time_s=t_s, enable=enable)
                self._sent_at[frame.seq] = now
                if len(self._sent_at) > 4096:
                    self._sent_at.pop(next(iter(self._sent_at)))
            except LinkLost as exc:
                self._lost(exc)
                outbox.clear()
                return

    def _rtt_realtime(self, frame, now: float) -> float:
        """Framed wire: the state's ack is the last command the plant applied."""
        if self.link.wire.value == "framed" and frame.ack in self._sent_at:
            rtt = now - self._sent_at.pop(frame.ack)
            self.stats.rtt.add(rtt)
            # the firmware's loop delay: its latency and the emulated transport, plus the wire
            self.fw.observe_round_trip(rtt + self.latency_s + 2 * transport_delay_s(self.cfg))
            return rtt
        return math.nan
