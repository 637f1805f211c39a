"""One lockstep tick of the firmware with its transport delay lines, transport-free.

The executive (over TCP), the in-process runner and ``hil replay --check`` all drive the
firmware through this class: the same state frames give the same command frames.
``link.delay_ms`` = d ticks each way (a real number: 2.5 ms at 1 kHz is 2.5 ticks) is
emulated so that the ROUND TRIP is exactly 2 d ticks, fractions included: commands wait
``floor(d)`` whole ticks, and the state frames the rest, ``2 d - floor(d)`` = w + f ticks,
the fraction by linear interpolation between the frames of ticks k - w and k - w - 1
(q and tau; header fields from the newer one). For the loop only the round trip matters
(the plant's response to the torque is the same whichever side of the plant the delay sits
on); linear interpolation is a first-order fractional delay, exact for signals linear over
one tick. Whole-tick delays give the frames unchanged, bit for bit.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from protocol import CommandFrame, StateFrame
from hil_config.schema import Config
from hil_timing.ticks import to_ticks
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


class _FractionalFifo:
    """Delay line of ``ticks`` = w + f state frames (f in [0, 1)): the frame of tick k - w,
    or with f > 0 the interpolation (1 - f) frame[k - w] + f frame[k - w - 1] of q and tau;
    None while filling."""

    def __init__(self, ticks: float) -> None:
        self.whole = int(math.floor(ticks + 1e-9))
        self.frac = max(0.0, ticks - self.whole) if ticks - self.whole > 1e-9 else 0.0
        self.fifo = _Fifo(self.whole)
        self.older: StateFrame | None = None

    def push(self, frame):
        newer = self.fifo.push(frame)
        if self.frac == 0.0:
            return newer
        older, self.older = self.older, newer
        if newer is None or older is None:
            return None
        f = self.frac
        return StateFrame._trusted((1.0 - f) * newer.q_rad + f * older.q_rad,
                                   (1.0 - f) * newer.tau_nm + f * older.tau_nm,
                                   newer.seq, newer.ack, newer.sim_time_s, newer.flags)

    def clear(self) -> None:
        self.fifo.clear()
        self.older = None


def transport_delay_s(cfg: Config) -> float:
    """The emulated transport delay in each direction [s] (``link.delay_ms``)."""
    return cfg.link.delay_ms * 1e-3


def transport_ticks(cfg: Config) -> int:
    """``link.delay_ms`` as the nearest whole number of ticks, halves up (watchdog budgets;
    ``hil_timing.ticks``)."""
    return to_ticks(transport_delay_s(cfg), cfg.controller.period_s)


class LockstepController:
    """``step(k, frame) -> CommandFrame``: tick ``k`` at simulated time ``k T``."""

    def __init__(self, cfg: Config, firmware) -> None:
        self.fw = firmware
        self.T = cfg.controller.period_s
        d = transport_delay_s(cfg) / self.T
        cmd_ticks = int(math.floor(d + 1e-9))
        self.states = _FractionalFifo(2.0 * d - cmd_ticks)
        self.commands = _Fifo(cmd_ticks)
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
