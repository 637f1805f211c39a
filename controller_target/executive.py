"""The executive: the firmware's timer interrupt, around the pure firmware core; the
controller program's wiring of the loop body (``controller_target/loop.py``) over the TCP
link (``controller_target/link.py``).

realtime (:meth:`Executive.run_realtime`): ``hil_timing.pacing.Periodic`` on the wall clock
(``hil_timing.clock.RealClock``: absolute deadlines ``t0 + k T`` with a precise sleep, never
``asyncio.sleep``, whose timers round to 1 ms). An overrun (a tick released after the next
deadline) is handled as ros2_control does: the missed cycles are counted, the deadline skips
forward to the next one in the future, and a warning is printed at most once a second.

lockstep (:meth:`Executive.run_lockstep`): ``hil_timing.pacing.Lockstep``: the plant's state
frames pace the loop; time is simulated (``k T``), so the same firmware code sees the same
inputs whatever the machine's speed.

Both modes emulate the firmware's delays through the driver (``controller_target/driver.py``):
the sensor + compute + actuation latency (seed 002 section 6.2: about 5 + 20 + 100 us) delays
the command inside the period (realtime: on the wall clock; lockstep: the plant applies it
that many physics substeps into the period), and ``link.delay_ms`` adds a transport delay in
each direction (realtime: exact on the wall clock; lockstep: a fractional round trip).

Link failures become safety events (the firmware goes to SAFE_STOP) and the executive
reconnects with backoff; a reconnect counts as the reset that SAFE_STOP needs.
"""

from __future__ import annotations

import logging

import numpy as np

from hil_config.schema import Config
from protocol import StateFrame
from hil_timing.clock import RealClock, SimClock, reduce_timer_slack
from hil_timing.pacing import Lockstep, Periodic, SimulatedRealtime
from hil_timing.realtime import Plan
from hil_timing.ticks import to_ticks

from controller_target.driver import LockstepDriver, RealtimeDriver
from controller_target.link import PlantLink
from controller_target.loop import ControllerLoop, TickStats

__all__ = ["Executive", "TickStats", "warm_up"]

log = logging.getLogger("controller")


WARM_UP_TICKS = 40   # past INIT_CHECK and into RUNNING, and as many after the first move


def warm_up(cfg: Config, firmware) -> int:
    """Realtime, before the clock starts: a throwaway firmware of the same model and config
    ticked through a session's start (link up, INIT_CHECK on frames at the start pose,
    READY, RUNNING, the hold and the first move) on simulated time, its log silenced. Those
    first ticks cost 5-15 ms here (the trajectory planned at the start, first calls of the
    libraries); in the loop that was an overrun and a stale-data e-stop at every start.
    Returns the ticks run."""
    twin = type(firmware)(cfg, firmware.model)
    T = cfg.controller.period_s
    q0 = np.asarray(firmware.model.pose(cfg.scenario.q0), dtype=float)
    tau = np.zeros(firmware.n)
    ticks = WARM_UP_TICKS + to_ticks(cfg.scenario.start_delay_s, T) + WARM_UP_TICKS
    was = log.disabled
    log.disabled = True
    try:
        twin.link_event("link_up", "warm-up")
        for k in range(ticks):
            # the drives apply what was commanded (else the firmware e-stops: drives off)
            out = twin.tick(k, k * T, StateFrame(q0, tau, seq=k, ack=k, sim_time_s=k * T))
            tau = np.asarray(out.tau_cmd, dtype=float)
        twin.link_event("shutdown", "warm-up done")
    finally:
        log.disabled = was
    return ticks


class Executive(ControllerLoop):
    def __init__(self, cfg: Config, firmware, link: PlantLink, admin=None, recorder=None,
                 trace=None, *, rt_plan: Plan | None = None, **kw) -> None:
        super().__init__(cfg, firmware, link, admin, recorder, trace, **kw)
        # realtime on the wall clock: the tick thread's CPU, SCHED_FIFO and garbage
        # collection (hil_timing/realtime.py), applied when the loop starts
        self.rt_plan = rt_plan

    # ------------------------------------------------------------------ lockstep
    def run_lockstep(self, duration_s: float) -> str:
        """Run until ``duration_s`` of simulated time (0: until the scenario is done)."""
        t_start = self._t_start = self.clock.now()
        pacing = Lockstep(self.link.recv_state, self.period_s, self.cfg.plant.step_timeout_s + 1.0)
        try:
            return self.run_lockstep_body(pacing, LockstepDriver(self.cfg), duration_s)
        finally:
            self.stats.wall_s = self.clock.now() - t_start

    # ------------------------------------------------------------------ realtime
    def run_realtime(self, duration_s: float) -> str:
        """Run on the clock for ``duration_s`` (0: until the scenario is done): the wall
        clock, or a SimClock given to the constructor (simulated realtime)."""
        t_start = self._t_start = self.clock.now()
        self.open_ended = duration_s <= 0
        try:
            return self.run_realtime_body(self._pacing(), RealtimeDriver(self.cfg), duration_s)
        finally:
            self.stats.wall_s = self.clock.now() - t_start
            if self.rt_plan is not None:
                self.rt_plan.leave_critical()

    def _pacing(self):
        if isinstance(self.clock, SimClock):
            return SimulatedRealtime(self.clock, self.period_s)
        reduce_timer_slack()
        spin_s = self.cfg.controller.wake_spin_s
        gc = None
        if self.rt_plan is not None:
            warm_up(self.cfg, self.fw)
            # this (the tick) thread: pinned, SCHED_FIFO, the collector out of the loop;
            # under SCHED_FIFO the busy-wait is bounded (the thread sleeps every period)
            plan = self.rt_plan.enter_critical()
            spin_s, gc = plan.spin_cap(spin_s, self.period_s), plan.gc
        # On a VM an idle vCPU halts; waking it costs hundreds of microseconds of lateness
        # (sometimes ms) and makes the next tick 2-3x slower; controller.wake_spin_s >=
        # the period keeps the core awake (docs/benchmarks.md). The spin yields the core
        # to anything runnable until 50 us before the release.
        self.clock = RealClock(spin_s=spin_s, yield_until_s=50e-6)
        c = self.cfg.controller
        if c.release_sync == "state_frames":
            self.release_offset_s = c.release_offset_s
        # the tracking metrics' fold (0.5 ms every 1024 ticks) between deadlines, not in a tick
        self.fw.tracking.fold_between_deadlines()
        return Periodic(self.clock, self.period_s, gc=gc, between=(self.fw.tracking.maybe_fold,))
