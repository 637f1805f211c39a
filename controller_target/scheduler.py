"""The firmware's multi-rate task table, released inside the timer interrupt as on an MCU.

The timer interrupt fires every ``controller.period_s`` (1 kHz by default: the fast inner
loop, where the encoders are read, the velocity estimated and the safety checks run). Inside
it a cyclic executive releases each task on its own period, a whole number of timer ticks
(seed 002 section 2.1: current loop fastest, then the position loop, then the task /
trajectory loop; ``[controller.rates]``):

    task          default    released at tick k when
    position      1 kHz      k % (f_timer / position_hz) == 0     the control law, PWM update
    trajectory    100 Hz     k % (f_timer / trajectory_hz) == 0   sample the reference plan

Between its releases a task's outputs hold: the duty the position loop computed (zero-order
hold, as a PWM compare register keeps its value), and the trajectory sample, which the
position loop carries forward to its own release with constant jerk (the task samples the
plan at its release and the acceleration one task period ahead, j = (qdd(t + P) - qdd) / P):

    q_ref = q + qd h + qdd h^2 / 2 + j h^3 / 6,   qd_ref = qd + qdd h + j h^2 / 2,   qdd_ref = qdd + j h

Holding only q, qd, qdd (a second-order hold) left a 10 ms sawtooth in the computed-torque
feed-forward, M j h, that the seed's Kp = 100 turned into 1 mrad of RMSE on joint 1.

Accounting, per task: releases; execution time (``exec_us``); overruns, the releases whose
execution took longer than the task's period (it would still be running at its next
release, so a real MCU would skip or delay that one). The times are measured on the
injected clock and only reported; they never change what the firmware computes, so lockstep
runs stay bit-identical.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from hil_timing.stats import LatencyStats
from hil_timing.ticks import nearest_ticks

from controller_target.hal import ParameterError

TASKS = ("position", "trajectory")


def divisor(rate_hz: float, timer_period_s: float, name: str) -> int:
    """Timer ticks per period of a task at ``rate_hz``; refuses rates that are not a whole
    fraction of the timer rate (an MCU cannot release them on its tick)."""
    timer_hz = 1.0 / timer_period_s
    ratio = timer_hz / rate_hz if rate_hz > 0 else 0.0
    ticks = nearest_ticks(ratio)
    if ticks < 1 or abs(ratio - ticks) > 1e-9 * ratio:
        raise ParameterError(f"controller.rates.{name}_hz = {rate_hz:g}: expected the timer "
                             f"rate {timer_hz:g} Hz (1 / controller.period_s) divided by a whole "
                             f"number, e.g. {timer_hz:g}, {timer_hz / 2:g} or {timer_hz / 10:g} Hz")
    return ticks


@dataclass
class Task:
    """One periodic task: its name, period in timer ticks, and its accounting."""

    name: str
    every_ticks: int
    period_s: float
    releases: int = 0
    overruns: int = 0
    exec: LatencyStats = field(default_factory=LatencyStats)

    def due(self, k: int) -> bool:
        return k % self.every_ticks == 0

    def account(self, exec_s: float) -> None:
        self.releases += 1
        self.exec.add(exec_s)
        if exec_s > self.period_s:
            self.overruns += 1

    def summary(self) -> dict:
        return {"task": self.name, "rate_hz": round(1.0 / self.period_s, 6),
                "every_ticks": self.every_ticks, "releases": self.releases,
                "overruns": self.overruns, "exec_us": self.exec.summary_us()}


class RateTable:
    """The task table of ``[controller.rates]`` for a timer of ``timer_period_s``."""

    def __init__(self, rates, timer_period_s: float) -> None:
        self.tasks = {name: Task(name, t := divisor(getattr(rates, f"{name}_hz"), timer_period_s, name),
                                 t * timer_period_s)
                      for name in TASKS}

    def __getitem__(self, name: str) -> Task:
        return self.tasks[name]

    def summary(self) -> list[dict]:
        return [t.summary() for t in self.tasks.values()]


__all__ = ["RateTable", "TASKS", "Task", "divisor"]
