"""Pacing policies on a simulated clock: absolute deadlines, overrun skips, warn rate."""

from __future__ import annotations

import logging

import pytest

from hil_timing.clock import SimClock
from hil_timing.pacing import Lockstep, Periodic, SimulatedRealtime

T = 1e-3


def test_periodic_releases_on_absolute_deadlines_without_drift():
    clock = SimClock(5.0)
    p = Periodic(clock, T)
    p.start()
    k = 0
    for _ in range(1000):
        rel = p.release(k)
        assert rel.now == pytest.approx(5.0 + k * T, abs=1e-12) and rel.late == pytest.approx(0.0, abs=1e-12)
        clock.advance(0.3 * T)          # the work of the tick: well inside the period
        k = p.next(k + 1, rel.now)
    assert k == 1000 and p.overruns == 0
    assert p.deadline(1000) == pytest.approx(6.0)   # t0 + k T, not a sum of periods


def test_an_overrun_skips_to_the_next_deadline_in_the_future_and_counts_the_missed():
    clock = SimClock()
    p = Periodic(clock, T)
    p.start()
    rel = p.release(0)
    clock.advance(3.5 * T)              # tick 0 ends 2.5 periods after the next deadline
    k = p.next(1, rel.now)
    assert k == 4 and p.overruns == 3   # deadlines 1, 2, 3 missed; 4 is in the future
    rel = p.release(k)
    assert rel.now == pytest.approx(4 * T) and rel.late == pytest.approx(0.0, abs=1e-12)


def test_a_late_release_is_measured():
    clock = SimClock()
    p = Periodic(clock, T)
    p.start()
    clock.advance(1.2 * T)              # woke up late for tick 1 (release 1 is in the past)
    rel = p.release(1)
    assert rel.now == pytest.approx(1.2 * T) and rel.late == pytest.approx(0.2 * T)
    assert rel.t_s == pytest.approx(1.2 * T)


def test_overruns_warn_at_most_once_a_second(caplog):
    clock = SimClock()
    p = Periodic(clock, T)
    p.start()
    k = 0
    with caplog.at_level(logging.WARNING, logger="controller"):
        for _ in range(1500):           # every tick overruns by half a period: 2.5 s
            rel = p.release(k)
            clock.advance(1.5 * T)
            k = p.next(k + 1, rel.now)
    warnings = [r for r in caplog.records if "overrun" in r.getMessage()]
    assert p.overruns == 1500 and k == 3000
    assert len(warnings) == p.warnings == 3     # at 0, ~1 s and ~2 s
    assert "1 cycle(s) skipped" in warnings[0].getMessage()


def test_simulated_realtime_releases_at_exactly_k_t_and_never_overruns():
    clock = SimClock()
    p = SimulatedRealtime(clock, T)
    p.start()
    k = 0
    for _ in range(10):
        rel = p.release(k)
        assert rel.now == k * T and rel.t_s == k * T and rel.late == 0.0
        clock.sleep_until(rel.now + 0.125e-3)   # a command sent inside the period
        k = p.next(k + 1, rel.now)
    assert k == 10 and p.overruns == 0
    assert p.elapsed(10, 9 * T) == pytest.approx(10 * T)   # whole periods, as lockstep
    with pytest.raises(TypeError):
        SimulatedRealtime(object(), T)


def test_lockstep_is_paced_by_the_peer():
    waits = []
    p = Lockstep(lambda timeout: waits.append(timeout) or f"frame{len(waits)}", T, 2.0)
    p.start()
    r0, r5 = p.release(0), p.release(5)
    assert (r0.got, r5.got) == ("frame1", "frame2") and waits == [2.0, 2.0]
    assert r5.t_s == r5.now == 5 * T and r5.late == 0.0
    assert p.next(6, r5.now) == 6
