"""One clock interface, real or simulated (STYLE.md section 5).

Code that waits asks a clock: ``now()`` and ``sleep_until(t)``. In realtime mode that is
:class:`RealClock` (monotonic ``perf_counter`` seconds and a precise sleep); in lockstep and
replay it is :class:`SimClock`, whose time only moves when the simulation says so, so that
watchdogs and timeouts are tested by advancing it, never by sleeping.

The clock lives in ``hil_timing/`` because both programs (and ``hil``) use the same one and
must not import each other; so does the GIL switch interval both programs set
(:func:`set_switch_interval`).
"""

from __future__ import annotations

import ctypes
import os
import sys
import time

_PR_SET_TIMERSLACK = 29


def reduce_timer_slack(ns: int = 1000) -> bool:
    """Ask Linux for a small timer slack so ``time.sleep`` wakes close to its deadline.

    The default slack of 50 us for normal threads makes every sleep late by up to that much.
    Returns True if the kernel accepted it (best effort; False elsewhere).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, ns, 0, 0, 0) == 0
    except (OSError, AttributeError):  # pragma: no cover - non-glibc systems
        return False


SWITCH_INTERVAL_S = 100e-6
"""The GIL switch interval both programs run with (``sys.setswitchinterval``): a thread that
wants the GIL gets it within 0.1 ms. CPython's default, 5 ms, is the controller's whole
stale-data budget: with it the control loop (or the plant's loop thread, which sends the
state frames) could wait that long behind the admin thread, the physics thread or the
recording writer. Call :func:`set_switch_interval` once at a program's start."""


def set_switch_interval(interval_s: float = SWITCH_INTERVAL_S) -> float:
    """Set the GIL switch interval to ``interval_s`` (default :data:`SWITCH_INTERVAL_S`)
    unless it is already shorter; returns the interval in force."""
    if sys.getswitchinterval() > interval_s:
        sys.setswitchinterval(interval_s)
    return sys.getswitchinterval()


# give the core to anything runnable; returns at once when nothing is (the core stays awake)
yield_cpu = getattr(os, "sched_yield", lambda: time.sleep(0))


class RealClock:
    """Wall-clock time in seconds from an arbitrary origin (``time.perf_counter``).

    ``sleep_until`` sleeps in the kernel until ``spin_s`` before the deadline, then spins on
    the clock: release lateness is then the wake-up jitter of the spin loop (sub-microsecond
    on an idle core) instead of the scheduler's (tens of microseconds). ``asyncio.sleep`` is
    never used for pacing: its timers round to a millisecond.
    """

    def __init__(self, spin_s: float = 100e-6, yield_until_s: float = 0.0) -> None:
        self.spin_s = spin_s
        self.yield_until_s = yield_until_s
        self._perf = time.perf_counter

    def now(self) -> float:
        return self._perf()

    def sleep_until(self, t: float) -> float:
        """Return at ``t`` or just after; returns the time of return.

        With ``yield_until_s`` > 0 the spin calls ``sched_yield`` until that long before
        ``t`` (anything runnable on this core gets it; with nothing runnable the call returns
        at once and the core stays awake), then spins without yielding."""
        perf = self._perf
        remaining = t - perf() - self.spin_s
        if remaining > 0:
            time.sleep(remaining)
        now = perf()
        if self.yield_until_s > 0.0:
            soft = t - self.yield_until_s
            while now < soft:
                yield_cpu()
                now = perf()
        while now < t:
            now = perf()
        return now


class SimClock:
    """Simulated time: starts at ``t0`` and moves only by :meth:`advance` or :meth:`sleep_until`."""

    def __init__(self, t0: float = 0.0) -> None:
        self._t = float(t0)

    def now(self) -> float:
        return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"cannot advance a clock by a negative time ({dt} s)")
        self._t += dt
        return self._t

    def set(self, t: float) -> None:
        """Jump to ``t`` (used by lockstep, where the plant's frames carry the time)."""
        if t < self._t:
            raise ValueError(f"simulated time cannot go back from {self._t} s to {t} s")
        self._t = float(t)

    def sleep_until(self, t: float) -> float:
        if t > self._t:
            self._t = float(t)
        return self._t
