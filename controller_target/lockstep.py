"""One lockstep tick of the firmware with its transport delay lines, transport-free.

The executive (over TCP), the in-process runner and ``hil replay --check`` all drive the
firmware through this class: the same state frames give the same command frames.
``link.delay_ms`` becomes whole ticks of delay in each direction (rounded to the nearest
tick; sub-tick remainders are dropped and said so in docs/architecture.md).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from protocol import CommandFrame, StateFrame
from protocol.config import Config
from protocol.frames import FLAG_DRIVES_ENABLED


def command_frame(seq: int, duty: np.ndarray, *, ack: int = 0, sim_time_s: float = 0.0,
                  enable: bool = True) -> CommandFrame:
    """The command frame the firmware sends (seq/ack/time travel on the framed wire only)."""
    return CommandFrame._trusted(duty, seq & 0xFFFFFFFF, ack & 0xFFFFFFFF, sim_time_s,
                                 FLAG_DRIVES_ENABLED if enable else 0)


class _Fifo:
    """Whole-tick delay line (``ticks`` = 0 passes through; None while filling)."""

    def __init__(self, ticks: int) -> None:
        self.ticks = ticks
        self.q: deque = deque()

    def push(self, item):
        if self.ticks == 0:
            return item
        self.q.append(item)
        return self.q.popleft() if len(self.q) > self.ticks else None

    def clear(self) -> None:
        self.q.clear()


def transport_ticks(cfg: Config) -> int:
    return int(round(cfg.link.delay_ms * 1e-3 / cfg.controller.period_s))


class LockstepController:
    """``step(k, frame) -> CommandFrame``: tick ``k`` at simulated time ``k T``."""

    def __init__(self, cfg: Config, firmware) -> None:
        self.fw = firmware
        self.T = cfg.controller.period_s
        ticks = transport_ticks(cfg)
        self.states = _Fifo(ticks)
        self.commands = _Fifo(ticks)
        self.seq = 0

    def link_reset(self) -> None:
        """A new connection: what was in flight on the old one is gone."""
        self.states.clear()
        self.commands.clear()

    def step(self, k: int, frame: StateFrame) -> CommandFrame:
        duty, enable = self.fw.tick(k, k * self.T, self.states.push(frame))
        delayed = self.commands.push((duty, enable))
        if delayed is None:
            duty, enable = np.zeros(self.fw.n), False
        else:
            duty, enable = delayed
        cmd = command_frame(self.seq, duty, ack=frame.seq, sim_time_s=frame.sim_time_s,
                            enable=enable)
        self.seq += 1
        return cmd
