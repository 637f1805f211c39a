"""One lockstep tick of the firmware with its transport delay lines, transport-free.

``hil replay --check`` (and tests) drive the firmware through :class:`LockstepController`:
the same state frames give the same command frames as the TCP executive and the in-process
runner, which run the same driver (``controller_target/driver.py``: the delay lines and
the send rule) inside the controller loop (``controller_target/loop.py``).
"""

from __future__ import annotations

import numpy as np

from protocol import CommandFrame, StateFrame
from hil_config.schema import Config
from hil_timing.ticks import to_ticks
from protocol.frames import FLAG_DRIVES_ENABLED

from controller_target.driver import LockstepDriver, transport_delay_s
from controller_target.hal.delay import DelayLine, FractionalDelayLine


def command_frame(seq: int, duty: np.ndarray, *, ack: int = 0, sim_time_s: float = 0.0,
                  enable: bool = True) -> CommandFrame:
    """The command frame the firmware sends (seq/ack/time travel on the framed wire only)."""
    return CommandFrame._trusted(duty, seq & 0xFFFFFFFF, ack & 0xFFFFFFFF, sim_time_s,
                                 FLAG_DRIVES_ENABLED if enable else 0)


def transport_ticks(cfg: Config) -> int:
    """``link.delay_ms`` as the nearest whole number of ticks, halves up (watchdog budgets;
    ``hil_timing.ticks``)."""
    return to_ticks(transport_delay_s(cfg), cfg.controller.period_s)


class LockstepController:
    """``step(k, frame) -> CommandFrame``: tick ``k`` at simulated time ``k T``; ``out`` is
    the firmware's TickOutput of the last step."""

    def __init__(self, cfg: Config, firmware) -> None:
        self.fw = firmware
        self.T = cfg.controller.period_s
        self.driver = LockstepDriver(cfg)
        self.seq = 0
        self.out = None

    @property
    def states(self) -> "FractionalDelayLine":
        return self.driver.states

    @property
    def commands(self) -> "DelayLine":
        return self.driver.commands

    def link_reset(self) -> None:
        """A new connection: what was in flight on the old one is gone."""
        self.driver.reset()

    def step(self, k: int, frame: StateFrame) -> CommandFrame:
        d = self.driver
        t_s = k * self.T
        given = d.receive(t_s, frame)
        self.out = out = self.fw.tick(k, t_s, given)
        duty, enable = out
        d.command(t_s, t_s, duty, enable, given)
        c = d.pop_due(t_s)
        cmd = command_frame(self.seq, c.duty, ack=c.ack, sim_time_s=c.sim_time_s, enable=c.enable)
        self.seq += 1
        return cmd


__all__ = ["LockstepController", "command_frame", "transport_delay_s", "transport_ticks"]
