"""The plant's side of the link without any transport: commands in, state frames out.

The TCP server and the in-process runner (sweeps, benchmarks, ``hil replay``) both go through
this class, so a lockstep run gives the same frames whether or not a socket is involved.

Rules for a command:
* |duty| > 1 on any joint (or a NaN/Inf the decoder flagged): rejected; the drives are
  disabled for that period and stay disabled until a valid command arrives;
* framed wire, flag bit 0 clear: the controller asks for drives off (ESTOP, SAFE_STOP);
* otherwise the drives are enabled and the duty applied.
In lockstep the new duty lands ``switch_substeps`` physics substeps into the period: the
firmware's sensor + compute + actuation latency (``[controller.delays]``, seed 002 section
6.2: about 5 + 20 + 100 us), rounded to the substep.
"""

from __future__ import annotations

import math

import numpy as np

from protocol import CommandFrame, StateFrame, Wire
from protocol.config import Config
from protocol.frames import FLAG_DRIVES_ENABLED

from .core import Plant, PlantState

DUTY_LIMIT = 1.0


def switch_substeps(cfg: Config, physics_rate_hz: float) -> int:
    """Substeps of the period during which the previous duty still acts (lockstep)."""
    d = cfg.controller.delays
    period = cfg.controller.period_s
    latency_s = (d.sensor_us + d.compute_us + d.actuation_us) * 1e-6
    n_sub = max(1, int(math.ceil(period * physics_rate_hz - 1e-9)))
    return min(n_sub, int(round(latency_s / (period / n_sub))))


class PlantEndpoint:
    def __init__(self, cfg: Config, plant: Plant) -> None:
        self.plant = plant
        self.n = plant.n
        self.wire = Wire.parse(cfg.link.wire)
        self.period_s = cfg.controller.period_s
        self.switch = switch_substeps(cfg, plant.p.physics_rate_hz)
        self.seq = 0
        self.ack = 0
        self.last_cmd_seq: int | None = None
        self.commands_duplicated = 0   # framed wire: a command seq seen twice (ignored)
        self.commands_missing = 0      # framed wire: gaps in the command seq

    def validate(self, frame: CommandFrame) -> str | None:
        bad = np.flatnonzero(np.abs(frame.duty) > DUTY_LIMIT)
        if bad.size:
            j = int(bad[0])
            return (f"command rejected: duty[{j}] (joint {j + 1}) = {frame.duty[j]:.6g} is outside "
                    f"[-1, 1]; drives disabled until a valid command arrives")
        return None

    def decide(self, frame: CommandFrame | None, problem: str | None = None
               ) -> tuple[np.ndarray | None, bool, str | None]:
        """(duty to apply or None, drives enabled, problem) for a received command."""
        if frame is not None:
            self.ack = frame.seq
            problem = self.validate(frame)
        elif problem is not None and "drives disabled" not in problem:
            problem = f"{problem}; drives disabled until a valid command arrives"
        if problem is not None:
            return None, False, problem
        enable = self.wire is Wire.RAW or bool(frame.flags & FLAG_DRIVES_ENABLED)
        return frame.duty, enable, None

    def state_frame(self, state: PlantState) -> StateFrame:
        flags = FLAG_DRIVES_ENABLED if state.drives_enabled else 0
        frame = StateFrame._trusted(state.q_meas_rad, state.tau_nm, self.seq & 0xFFFFFFFF,
                                    self.ack & 0xFFFFFFFF, state.t_s, flags)
        self.seq += 1
        return frame

    def new_connection(self) -> None:
        self.last_cmd_seq = None

    def duplicate(self, frame: CommandFrame | None) -> bool:
        """Framed wire: is this command a repeat of the last one (a buggy sender or link)?
        Counts gaps in the sequence too. The raw wire carries no sequence numbers."""
        if frame is None or self.wire is Wire.RAW:
            return False
        last, self.last_cmd_seq = self.last_cmd_seq, frame.seq
        if last is None:
            return False
        gap = (frame.seq - last) & 0xFFFFFFFF
        if gap == 0:
            self.commands_duplicated += 1
            return True
        if gap < 0x80000000:
            self.commands_missing += gap - 1
        return False

    def lockstep(self, frame: CommandFrame | None, problem: str | None = None
                 ) -> tuple[StateFrame | None, str | None]:
        """Apply one command, advance one control period, return the next state frame
        (None for a duplicated command on the framed wire: ignored, no step, no reply)."""
        if self.duplicate(frame):
            return None, None
        duty, enable, problem = self.decide(frame, problem)
        if enable != self.plant.drives_enabled:
            self.plant.set_drives(enable)
        state = self.plant.step(duty if duty is not None else np.zeros(self.n), self.period_s,
                                switch_substeps=self.switch)
        return self.state_frame(state), problem
