"""Pacing policies: when a loop's next iteration is released, on a clock it is given.

A loop asks its policy for the release of iteration ``k`` and, after the iteration, where
to go next. Three policies:

* :class:`Periodic` (realtime): absolute deadlines ``t0 + k T`` (never ``t_prev + T``, which
  accumulates drift); an overrun (an iteration that ends after the next deadline) is
  handled as ros2_control does: the missed cycles are counted (``overruns``), the deadline
  skips forward to the next one in the future, and a warning is logged at most once per
  ``warn_interval_s`` (default 1 s). With ``gc`` (``hil_timing.realtime.GcBetweenDeadlines``,
  automatic collection off) the young generation is collected before the sleep to a
  release when the slack allows.
* :class:`SimulatedRealtime`: the same deadlines on a :class:`~hil_timing.clock.SimClock`
  (the in-process fault runs): release ``k`` is at exactly ``k T``, computing takes no
  time, so there are no overruns; deterministic.
* :class:`Lockstep`: the peer paces the loop: release ``k`` is the arrival of the peer's
  next message (``wait(timeout)``, blocking); time is simulated, ``k T``.

``Release``: ``now`` (the clock's time at release), ``t_s`` (the loop's own time: ``now -
t0`` or ``k T``), ``late`` (``now`` minus the deadline; 0 in lockstep), ``got`` (lockstep:
what ``wait`` returned).
"""

from __future__ import annotations

import logging
import math
from typing import Any, Callable, NamedTuple

log = logging.getLogger("controller")


class Release(NamedTuple):
    now: float
    t_s: float
    late: float
    got: Any = None


class Periodic:
    """Absolute deadlines ``t0 + k T`` on ``clock`` (RealClock or SimClock)."""

    def __init__(self, clock, period_s: float, *, warn_interval_s: float = 1.0,
                 logger: logging.Logger | None = None, gc=None, between=()) -> None:
        self.clock = clock
        # hil_timing.realtime.GcBetweenDeadlines (automatic collection off): collects the
        # young generation before the sleep to a release, when the slack allows
        self.gc = gc
        # more work of that kind: callables(slack_s) that run only if the slack allows
        # (the firmware's tracking metrics fold their rows so)
        self.between = tuple(between)
        self.period_s = period_s
        self.warn_interval_s = warn_interval_s
        self.log = logger or log
        self.t0 = 0.0
        self.overruns = 0        # cycles skipped, in total
        self.warnings = 0        # overrun warnings logged
        self._last_warn = -math.inf

    def start(self, at: float | None = None) -> None:
        """Start the clock: iteration 0 is released ``at`` (a clock time not in the past,
        to put the releases at a phase), or now."""
        self.t0 = self.clock.now() if at is None else at

    def deadline(self, k: int) -> float:
        return self.t0 + k * self.period_s

    def release(self, k: int) -> Release:
        """Sleep to iteration ``k``'s deadline; its release."""
        deadline = self.t0 + k * self.period_s
        if self.gc is not None:
            self.gc.maybe_collect(deadline - self.clock.now())
        for work in self.between:
            work(deadline - self.clock.now())
        now = self.clock.sleep_until(deadline)
        return Release(now, now - self.t0, now - deadline)

    def elapsed(self, k_next: int, t_s: float) -> float:
        """The time a run has covered after the iteration released at ``t_s`` (``k_next``
        is the one after it), for a duration limit: on the wall clock the release time (a
        run of duration D ends with the tick released at D)."""
        return t_s

    def next(self, k: int, released: float) -> int:
        """After an iteration released at ``released``: the iteration to release next
        (``k`` is the one after it). An overrun skips to the next deadline in the future,
        counts the skipped cycles and warns (at most once per ``warn_interval_s``)."""
        T = self.period_s
        late = self.clock.now() - (self.t0 + k * T)
        if late <= 0:
            return k
        missed = int(late // T) + 1
        self.overruns += missed
        if released - self._last_warn > self.warn_interval_s:
            self._last_warn = released
            self.warnings += 1
            self.log.warning("overrun: tick %d ended %.0f us after the next deadline; %d "
                             "cycle(s) skipped (%d so far)", k - 1, late * 1e6, missed,
                             self.overruns)
        return k + missed


class SimulatedRealtime(Periodic):
    """:class:`Periodic` on a SimClock from ``t0`` = its time at :meth:`start`: release ``k``
    at ``t0 + k T`` exactly, no time passes while computing (no overruns)."""

    def __init__(self, clock, period_s: float) -> None:
        if not hasattr(clock, "advance"):
            raise TypeError("SimulatedRealtime needs a SimClock (its time moves only when told)")
        super().__init__(clock, period_s)

    def release(self, k: int) -> Release:
        t = self.t0 + k * self.period_s
        self.clock.set(t)
        return Release(t, k * self.period_s, 0.0)

    def elapsed(self, k_next: int, t_s: float) -> float:
        """Simulated time counts whole periods, as lockstep: ``k_next T`` (a run of
        duration D is D / T ticks)."""
        return k_next * self.period_s


class Lockstep:
    """The peer paces the loop: ``wait(timeout_s)`` blocks for its next message (None after
    ``timeout_s``); time is simulated, iteration ``k`` at ``k T``."""

    def __init__(self, wait: Callable[[float], Any], period_s: float, timeout_s: float) -> None:
        self.wait = wait
        self.period_s = period_s
        self.timeout_s = timeout_s
        self.overruns = 0

    def start(self) -> None:
        pass

    def release(self, k: int) -> Release:
        t = k * self.period_s
        return Release(t, t, 0.0, self.wait(self.timeout_s))

    def next(self, k: int, released: float) -> int:
        return k


__all__ = ["Lockstep", "Periodic", "Release", "SimulatedRealtime"]
