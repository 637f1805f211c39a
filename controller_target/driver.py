"""The controller-side driver: the emulated delays and the send rule, as functions of a time
it is given (no socket, no clock of its own).

The firmware's own latency (sensor + compute + actuation, ``[controller.delays]``, 125 us by
default) and the emulated transport delay (``link.delay_ms`` each way) live here, and so
does the rule for what is sent:

* a command every tick while connected, drives on or off: outside READY/RUNNING/HOLD and
  the e-stop ramp the duty is exactly zero, which the plant answers with its brakes
  (docs/protocol.md, "Safe states"); silence would read as a dead controller;
* realtime (:class:`RealtimeDriver`): a state frame received at ``now`` reaches the firmware
  at ``now + delay`` (the first tick at or after it); the command of the tick released at
  ``now`` is DUE at exactly ``now + latency + delay`` on the wall clock, and the loop sends
  it then (it sleeps to that instant if it falls before the next release: the rule of
  ``docs``' "released on the wall clock at the exact delay"; the TCP executive used to send
  a delayed command only at the next tick after it was due, up to a tick late, while the
  simulated-realtime runner sent it at its due time: both now use this class);
* lockstep (:class:`LockstepDriver`): time is simulated, ``k T``; the latency is emulated by
  the plant (the new duty lands that many physics substeps into the period) and the
  transport delay d ticks each way so that the ROUND TRIP is exactly 2 d ticks, fractions
  included: commands wait ``floor(d)`` whole ticks, the state frames the rest, ``2 d -
  floor(d)`` = w + f ticks, the fraction by linear interpolation
  (``hal.delay.FractionalDelayLine``). The command is due at once (one per state frame).

Both give the loop ``Command`` values: ``(due, duty, enable, ack, sim_time_s)``.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from hil_config.schema import Config
from hil_timing.ticks import to_ticks
from protocol import CommandFrame
from protocol.frames import FLAG_DRIVES_ENABLED

from controller_target.hal.delay import DelayLine, FractionalDelayLine

SEND_EARLY_S = 1e-6   # a command due within this of now is sent now (clock granularity)
SAME_INSTANT_S = 1e-9  # release times closer than this are the same instant (k T + d and
#                        (k + d/T) T, computed in another order, differ by an ulp)


class Command(NamedTuple):
    """A command the loop sends at ``due``: its duty, drives-enable flag, the seq of the
    state frame it answers (``ack``) and the time it carries (``sim_time_s``)."""

    due: float
    duty: np.ndarray
    enable: bool
    ack: int
    sim_time_s: float


def transport_delay_s(cfg: Config) -> float:
    """The emulated transport delay in each direction [s] (``link.delay_ms``)."""
    return cfg.link.delay_ms * 1e-3


def latency_s(cfg: Config) -> float:
    """The firmware's sensor + compute + actuation latency [s] (``[controller.delays]``)."""
    d = cfg.controller.delays
    return (d.sensor_us + d.compute_us + d.actuation_us) * 1e-6


class RealtimeDriver:
    """Realtime delays on a time axis (the wall clock, or simulated realtime): exact, the
    fractions kept (no rounding to ticks)."""

    def __init__(self, cfg: Config) -> None:
        self.delay_s = transport_delay_s(cfg)
        self.latency_s = latency_s(cfg)
        self._inbox: deque = deque()    # (release time, state frame)
        self._outbox: deque = deque()   # Command, in due order

    def reset(self) -> None:
        """A new (or lost) connection: what was in flight is gone."""
        self._inbox.clear()
        self._outbox.clear()

    def receive(self, now: float, got):
        """The state frame the firmware sees at ``now``, given the newest one received now
        (``got``, or None): the newest whose release time has come, or None."""
        if self.delay_s == 0.0:
            return got
        inbox = self._inbox
        if got is not None:
            inbox.append((now + self.delay_s, got))
        frame = None
        while inbox and inbox[0][0] <= now + SAME_INSTANT_S:
            frame = inbox.popleft()[1]
        return frame

    def command(self, now: float, t_s: float, duty: np.ndarray, enable: bool, frame) -> None:
        """Queue the command of the tick released at ``now`` (firmware time ``t_s``): the
        firmware's ``duty`` and ``enable`` for the state ``frame`` it was given (or None),
        due at ``now + latency + delay``."""
        self._outbox.append(Command(now + self.latency_s + self.delay_s, duty, enable,
                                    frame.seq if frame is not None else 0, t_s))

    def next_due(self) -> float:
        """When the next queued command is due (inf: none queued)."""
        return self._outbox[0].due if self._outbox else math.inf

    def pop_due(self, now: float) -> Command | None:
        """The next command if it is due at ``now``, else None."""
        box = self._outbox
        if box and box[0].due <= now + SEND_EARLY_S:
            return box.popleft()
        return None


class LockstepDriver:
    """Lockstep delays on the tick index (module docstring)."""

    def __init__(self, cfg: Config) -> None:
        self.T = cfg.controller.period_s
        d = transport_delay_s(cfg) / self.T
        cmd_ticks = int(math.floor(d + 1e-9))
        self.states = FractionalDelayLine(2.0 * d - cmd_ticks)
        self.commands = DelayLine(cmd_ticks, fill=None)
        # no transport delay (the default): both lines pass through, skipped per tick
        self._through = cmd_ticks == 0 and self.states.whole == 0 and self.states.frac == 0.0
        self._due: Command | None = None
        self._got = None

    def reset(self) -> None:
        """A new connection: what was in flight on the old one is gone."""
        self.states.clear()
        self.commands.clear()
        self._due = None

    def receive(self, now: float, got):
        """The state frame the firmware sees for the plant's frame ``got`` of this tick (the
        command of the tick answers ``got``: its ack and sim time)."""
        self._got = got
        return got if self._through else self.states.push(got)

    def command(self, now: float, t_s: float, duty: np.ndarray, enable: bool, frame) -> None:
        """This tick's command, due at once: the firmware's ``duty`` and ``enable`` of
        ``floor(d)`` ticks ago (all-zero, drives off, while the line fills), answering the
        plant's frame of this tick (``frame``, what the firmware got, is not used: the
        delay lines hide it)."""
        got = self._got
        if self._through:
            self._due = Command(now, duty, enable, got.seq, got.sim_time_s)
            return
        delayed = self.commands.push((duty, enable))
        if delayed is None:
            delayed = (np.zeros(duty.shape[0]), False)
        self._due = Command(now, delayed[0], delayed[1], got.seq, got.sim_time_s)

    def next_due(self) -> float:
        return self._due.due if self._due is not None else math.inf

    def pop_due(self, now: float) -> Command | None:
        cmd, self._due = self._due, None
        return cmd

def command_frame(seq: int, duty: np.ndarray, *, ack: int = 0, sim_time_s: float = 0.0,
                  enable: bool = True) -> CommandFrame:
    """The command frame the firmware sends (seq/ack/time travel on the framed wire only)."""
    return CommandFrame._trusted(duty, seq & 0xFFFFFFFF, ack & 0xFFFFFFFF, sim_time_s,
                                 FLAG_DRIVES_ENABLED if enable else 0)


def transport_ticks(cfg: Config) -> int:
    """``link.delay_ms`` as the nearest whole number of ticks, halves up (watchdog budgets;
    ``hil_timing.ticks``)."""
    return to_ticks(transport_delay_s(cfg), cfg.controller.period_s)


__all__ = ["Command", "LockstepDriver", "RealtimeDriver", "command_frame", "latency_s",
           "transport_delay_s", "transport_ticks"]
