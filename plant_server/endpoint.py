"""The plant's side of the link without any transport: commands in, state frames out.

The TCP server and the in-process runner (sweeps, benchmarks, ``hil replay``) both go through
this class, so a lockstep run gives the same frames whether or not a socket is involved.

Rules for a command (times are the plant's simulated time, so lockstep stays deterministic):
* |duty| > 1 on any joint (or a NaN/Inf the decoder flagged): rejected; the drives are
  disabled for that period and stay disabled until a valid command arrives;
* framed wire, flag bit 0 clear: the controller asks for drives off (ESTOP, SAFE_STOP);
* standstill brake (any wire): every duty exactly zero for ``plant.zero_duty_brake_s``
  disables the drives, as a servo drive's standstill brake does; while they are disabled an
  all-zero command leaves them so, and the first command with a non-zero duty enables them.
  The raw wire has no drives-off flag: this is how a firmware that is not driving the arm
  (BOOT, INIT_CHECK, SAFE_STOP, after the ESTOP ramp) parks it on its brakes;
* otherwise the drives are enabled and the duty applied.
In lockstep the new duty lands ``switch_substeps`` physics substeps into the period: the
firmware's sensor + compute + actuation latency (``[controller.delays]``, seed 002 section
6.2: about 5 + 20 + 100 us), rounded to the substep. In realtime the last valid duty is held
and :meth:`PlantEndpoint.advance` applies the drive watchdog (``plant.cmd_timeout_s``) and
the standstill brake before every physics substep, catch-up substeps after a stall included.

The rules of the connection that are about commands live here too, on the same given time:
the realtime idle timeout (no valid command for ``plant.idle_timeout_s``: the controller slot
is freed), one command per state frame in lockstep (a controller that runs ahead is closed),
the lockstep step timeout's diagnosis, and drives off when the controller is gone. The
shells (``server.py``, the in-process runners) only move bytes and say when.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from protocol import CommandFrame, SequenceTracker, StateFrame, Wire
from hil_config.schema import Config
from protocol.frames import FLAG_DRIVES_ENABLED

from hil_timing.ticks import to_ticks

from plant_server.core import Plant, PlantState

DUTY_LIMIT = 1.0


class ControllerRanAhead(ValueError):
    """Lockstep: a second command arrived before the plant sent the next state frame."""


def switch_substeps(cfg: Config, physics_rate_hz: float) -> int:
    """Substeps of the period during which the previous duty still acts (lockstep)."""
    d = cfg.controller.delays
    period = cfg.controller.period_s
    latency_s = (d.sensor_us + d.compute_us + d.actuation_us) * 1e-6
    n_sub = max(1, int(math.ceil(period * physics_rate_hz - 1e-9)))
    return min(n_sub, to_ticks(latency_s, period / n_sub))   # halves up: hil_timing.ticks


class PlantEndpoint:
    def __init__(self, cfg: Config, plant: Plant) -> None:
        self.plant = plant
        self.n = plant.n
        self.wire = Wire.parse(cfg.link.wire)
        self.period_s = cfg.controller.period_s
        self.switch = switch_substeps(cfg, plant.p.physics_rate_hz)
        self.seq = 0
        self.ack = 0
        self.cmd_seq = SequenceTracker()   # framed wire: repeats ignored, gaps counted
        self.zero_duty_brake_s = cfg.plant.zero_duty_brake_s
        self.cmd_timeout_s = cfg.plant.cmd_timeout_s
        self.idle_timeout_s = cfg.plant.idle_timeout_s
        self.commands_applied = 0    # commands whose duty was taken (drives-off requests too)
        self.commands_rejected = 0   # |duty| > 1, or a NaN/Inf the decoder flagged
        self.reason = "no controller connected"   # why the drives are in their last state
        self.watchdog_trips = 0
        # realtime: the held command and when (simulated time) the last valid one arrived
        self.duty = np.zeros(self.n)
        self.cmd_t_s = -math.inf
        self._zero_since_s: float | None = None   # start of the current run of all-zero duty
        self._stream_t_s = -math.inf   # realtime: when the current stream started
        # realtime: called as on_drives(enabled, reason) whenever the drives change state
        self.on_drives: Callable[[bool, str], None] | None = None

    def validate(self, frame: CommandFrame) -> str | None:
        duty = frame.duty.tolist()
        if max(duty) <= DUTY_LIMIT and min(duty) >= -DUTY_LIMIT:
            return None   # (the common case, without numpy: a NaN either passes, as below, or
            #              makes max/min NaN and takes the numpy check)
        bad = np.flatnonzero(np.abs(frame.duty) > DUTY_LIMIT)
        if bad.size:
            j = int(bad[0])
            return (f"command rejected: duty[{j}] (joint {j + 1}) = {frame.duty[j]:.6g} is outside "
                    f"[-1, 1]; drives disabled until a valid command arrives")
        return None

    def decide(self, frame: CommandFrame | None, problem: str | None = None,
               t_s: float | None = None) -> tuple[np.ndarray | None, bool, str | None]:
        """(duty to apply or None, drives enabled, problem) for a command received at
        simulated time ``t_s`` (default: the plant's time). ``self.reason`` says why."""
        t_s = self.plant.t_s if t_s is None else t_s
        if frame is not None:
            self.ack = frame.seq
            problem = self.validate(frame)
        elif problem is not None and "drives disabled" not in problem:
            problem = f"{problem}; drives disabled until a valid command arrives"
        if problem is not None:
            self.reason = problem
            self.commands_rejected += 1
            return None, False, problem
        self.commands_applied += 1
        if self.wire is Wire.FRAMED and not frame.flags & FLAG_DRIVES_ENABLED:
            self.reason = "controller requested drives off"
            return frame.duty, False, None
        if any(frame.duty.tolist()):   # (a NaN counts as non-zero, as ndarray.any says)
            self._zero_since_s = None
            self.reason = "valid commands resumed"
            return frame.duty, True, None
        if self._zero_since_s is None:
            self._zero_since_s = t_s
        enable = self.plant.drives_enabled and not self._standstill(t_s)
        if not enable:
            self.reason = self._standstill_reason()
        return frame.duty, enable, None

    def _standstill(self, t_s: float) -> bool:
        """Has every duty been exactly zero for ``zero_duty_brake_s`` at ``t_s``?"""
        z = self._zero_since_s
        return z is not None and t_s - z >= self.zero_duty_brake_s - 1e-9

    def _standstill_reason(self) -> str:
        return (f"standstill brake: every duty exactly zero for "
                f"{self.zero_duty_brake_s * 1e3:g} ms (plant.zero_duty_brake_s); a non-zero "
                "duty releases the brakes")

    # ------------------------------------------------------------------ realtime
    def command(self, frame: CommandFrame | None, problem: str | None, t_s: float) -> str | None:
        """Realtime: a command arrived at simulated time ``t_s``; hold its duty, switch the
        drives as the rules say. Returns the problem (a rejected command) or None."""
        duty, enable, problem = self.decide(frame, problem, t_s)
        if duty is not None:
            self.duty = duty
            self.cmd_t_s = t_s
        self._set_drives(enable, self.reason)
        return problem

    def receive(self, frame: CommandFrame | None, problem: str | None, t_s: float) -> str | None:
        """Realtime: what the decoder gave at simulated time ``t_s`` (a command, or None and
        the problem of a frame it skipped): a framed repeat is ignored, anything else goes
        through :meth:`command`. Returns the problem (a rejected command) or None."""
        if self.duplicate(frame):
            return None
        return self.command(frame, problem, t_s)

    def enforce(self, t_s: float) -> None:
        """Realtime, before a physics substep at simulated time ``t_s``: the drive watchdog
        (no valid command for more than ``cmd_timeout_s``) and the standstill brake."""
        if not self.plant.drives_enabled:
            return
        age_s = t_s - self.cmd_t_s
        if age_s > self.cmd_timeout_s + 1e-12:
            self.watchdog_trips += 1
            self._set_drives(False, f"drive watchdog: no valid command for {age_s * 1e3:.0f} ms "
                                    f"(limit {self.cmd_timeout_s * 1e3:.0f} ms)")
        elif self._standstill(t_s):
            self._set_drives(False, self._standstill_reason())

    def advance(self, h_s: float, substeps: int = 1) -> PlantState:
        """Realtime: ``substeps`` physics substeps of ``h_s`` with the held duty, each after
        :meth:`enforce` at its own simulated time (a stall's catch-up trips the watchdog at
        the substep where the last command grows too old, not at the end)."""
        state = self.plant.state
        for _ in range(substeps):
            state = self.substep(h_s)
        return state

    def substep(self, h_s: float, t_s: float | None = None) -> PlantState:
        """Realtime: one physics substep of ``h_s`` with the held duty, after
        :meth:`enforce` at ``t_s`` (default: the plant's time)."""
        self.enforce(self.plant.t_s if t_s is None else t_s)
        return self.plant.step(self.duty, h_s)

    def stream_started(self, t_s: float) -> None:
        """Realtime: the controller's stream starts (after the hellos) at simulated ``t_s``:
        the idle timeout counts from here until its first valid command."""
        self._stream_t_s = t_s

    def idle(self, t_s: float, peer: str) -> str | None:
        """Realtime: the reason to close the stream of controller ``peer`` at ``t_s`` (no
        valid command for ``plant.idle_timeout_s``; 0 = never), or None."""
        limit = self.idle_timeout_s
        if limit > 0 and t_s - max(self.cmd_t_s, self._stream_t_s) > limit:
            return (f"no valid command from controller {peer} for {limit:g} s in realtime "
                    f"(plant.idle_timeout_s = {limit:g}; a controller that is not driving sends "
                    "zero duty); closing the connection to free the controller slot")
        return None

    def disconnect(self, reason: str) -> None:
        """The controller is gone: drives off, the held command forgotten."""
        self._set_drives(False, reason)
        self.duty = np.zeros(self.n)
        self.cmd_t_s = -math.inf
        self._zero_since_s = None

    def _set_drives(self, enabled: bool, reason: str) -> None:
        if enabled == self.plant.drives_enabled:
            return
        self.plant.set_drives(enabled)
        self.reason = reason
        if self.on_drives is not None:
            self.on_drives(enabled, reason)

    def state_frame(self, state: PlantState) -> StateFrame:
        flags = FLAG_DRIVES_ENABLED if state.drives_enabled else 0
        frame = StateFrame._trusted(state.q_meas_rad, state.tau_nm, self.seq & 0xFFFFFFFF,
                                    self.ack & 0xFFFFFFFF, state.t_s, flags)
        self.seq += 1
        return frame

    @property
    def commands_duplicated(self) -> int:
        """Framed wire: commands whose seq repeated the previous one (ignored)."""
        return self.cmd_seq.duplicated

    @property
    def commands_missing(self) -> int:
        """Framed wire: commands skipped by gaps in the seq."""
        return self.cmd_seq.missing

    @property
    def last_cmd_seq(self) -> int | None:
        return self.cmd_seq.last

    def new_connection(self) -> None:
        self.cmd_seq.reset()
        self._zero_since_s = None
        self.cmd_t_s = -math.inf
        self._stream_t_s = -math.inf

    def duplicate(self, frame: CommandFrame | None) -> bool:
        """Framed wire: is this command a repeat of the last one (a buggy sender or link)?
        Counts gaps in the sequence too. The raw wire carries no sequence numbers."""
        return frame is not None and self.wire is Wire.FRAMED and self.cmd_seq.duplicate(frame.seq)

    def one_command(self, items: list) -> tuple[CommandFrame | None, str | None] | None:
        """Lockstep takes one command per state frame. ``items``: the (frame, problem) pairs
        that arrived since the last state frame. Returns the one to step (None if there is
        none, e.g. only a duplicate); raises :class:`ControllerRanAhead` if there are more:
        then nothing is stepped (a flooding client cannot make the plant work through its
        backlog). Framed duplicates are dropped and counted first, as in :meth:`lockstep`."""
        fresh = [item for item in items if not self.duplicate(item[0])]
        if len(fresh) > 1:
            raise ControllerRanAhead(
                f"controller ran ahead in lockstep: at least {len(fresh)} commands arrived for "
                f"state frame {self.seq - 1}, expected exactly one (send command k only after receiving "
                "state k; for a free-running controller start both programs with --mode "
                "realtime); none of them was applied")
        return fresh[0] if fresh else None

    def early(self, items: list) -> int:
        """Lockstep, after a step and before its state frame is sent: how many commands of
        ``items`` are not framed duplicates. More than none: the controller ran ahead
        (:meth:`early_reason`), the state is not sent."""
        return sum(1 for item in items if not self.duplicate(item[0]))

    def early_reason(self) -> str:
        return (f"controller ran ahead in lockstep: a command arrived before state frame "
                f"{self.seq - 1} was sent, expected exactly one command per state frame "
                "(send command k only after receiving state k; for a free-running controller "
                "start both programs with --mode realtime)")

    def step_timeout_reason(self, timeout_s: float) -> str:
        """Lockstep: no command for ``plant.step_timeout_s`` after the last state frame."""
        return (f"no command for {timeout_s:g} s in lockstep (step timeout after state "
                f"{self.seq - 1})")

    def lockstep(self, frame: CommandFrame | None, problem: str | None = None, *,
                 deduplicated: bool = False) -> tuple[StateFrame | None, str | None]:
        """Apply one command, advance one control period, return the next state frame
        (None for a duplicated command on the framed wire: ignored, no step, no reply;
        ``deduplicated``: the caller has checked that already, see :meth:`one_command`)."""
        if not deduplicated and self.duplicate(frame):
            return None, None
        duty, enable, problem = self.decide(frame, problem, self.plant.t_s)
        if enable != self.plant.drives_enabled:
            self.plant.set_drives(enable)
        state = self.plant.step(duty if duty is not None else np.zeros(self.n), self.period_s,
                                switch_substeps=self.switch)
        return self.state_frame(state), problem
