"""The plant's physics on demand (plant_server/loop.py OnDemand) on a simulated clock: the
same substeps, commands and state frames as the 5 kHz loop (Realtime), from two wake-ups
per control period instead of five (plus the command's); the watchdog still fires on time
with no command."""

from __future__ import annotations

import numpy as np
import pytest

from hil_timing.clock import SimClock
from protocol import CommandFrame

from plant_server.loop import OnDemand, Realtime
from hil_tests.plant_server.test_loop import H_S, PER_FRAME, holding, puma, rig, until_steps  # noqa: F401


class CountingClock(SimClock):
    """A SimClock that counts the loop's sleeps (its wake-ups on the clock)."""

    def __init__(self):
        super().__init__()
        self.sleeps = 0

    def sleep_until(self, t):
        self.sleeps += 1
        return super().sleep_until(t)


def run_both(puma, arrivals, steps, **plant_cfg):
    """The same command arrivals through Realtime and OnDemand: (realtime rig, on-demand rig).
    ``steps`` is one more than a multiple of PER_FRAME (a frame's substep: on demand the
    loop's stop is checked once per frame)."""
    assert steps % PER_FRAME == 1
    out = []
    for pacing in (Realtime, OnDemand):
        r = rig(puma, wire="framed", clock=CountingClock(), **plant_cfg)
        trips = []
        r.endpoint.on_drives = lambda on, why, r=r, trips=trips: trips.append((r.plant.t_s, on, why))
        r.trips = trips
        for t, duty in arrivals(r):
            r.stream.arrive(t, CommandFrame(duty, seq=len(r.stream.inbox), flags=1))
        r.pacing = pacing(r.clock, H_S, PER_FRAME)
        r.pacing.run(r.body, until_steps(r.body, steps))
        out.append(r)
    return out


def test_the_frames_and_states_are_those_of_the_5_khz_loop_bit_for_bit(puma):
    """Commands at odd times inside substeps: each applied at the first substep after it
    arrives, so every state frame (bytes on the wire) is the 5 kHz loop's."""
    def arrivals(r):
        duty = holding(puma, r.plant)
        return [(0.3 * H_S, duty), (3.5 * H_S, 1.1 * duty), (12.2 * H_S, 0.9 * duty),
                (17.0 * H_S, duty), (31.9 * H_S, 1.05 * duty)]
    a, b = run_both(puma, arrivals, 51)
    assert b.body.stats.steps == a.body.stats.steps == 51
    assert b.plant.t_s == a.plant.t_s
    assert [data for _, data in b.stream.sent] == [data for _, data in a.stream.sent]
    # sent at the same deadlines: the frames stay on the 1/state_rate grid
    assert [t for t, _ in b.stream.sent] == pytest.approx([t for t, _ in a.stream.sent], abs=1e-15)
    assert np.array_equal(b.plant.q, a.plant.q) and np.array_equal(b.plant.v, a.plant.v)
    assert b.endpoint.commands_applied == a.endpoint.commands_applied == 5
    assert b.trips == a.trips
    # woken at each frame deadline and at each command, not at every substep
    # per frame: the last substep before it, the frame (not the first); the commands (the
    # fake stream's wait moves the clock to an arrival with a sleep too)
    frames = len(b.stream.sent)
    assert frames == 11 and b.pacing.wakes == 5
    assert b.clock.sleeps == 2 * frames - 1 + b.pacing.wakes
    assert a.clock.sleeps == 51
    assert b.body.stats.physics_lateness.count == 11    # one sample per frame


def test_the_watchdog_fires_at_its_substep_with_no_command_coming(puma):
    """One command at 2 ms, then none: the frame-rate wake-ups apply the drive watchdog
    (50 ms) at its substep, as the 5 kHz loop does."""
    def arrivals(r):
        return [(10 * H_S, holding(puma, r.plant))]
    a, b = run_both(puma, arrivals, 301)
    (t_on, on, _), (t_off, off, why) = b.trips
    assert on and not off and why.startswith("drive watchdog")
    assert t_off == pytest.approx(10 * H_S + 251 * H_S)
    assert b.trips == a.trips and b.endpoint.watchdog_trips == 1
    assert [data for _, data in b.stream.sent] == [data for _, data in a.stream.sent]


def test_a_stall_skips_whole_frame_periods_and_catches_up_in_simulated_time(puma):
    class StallClock(SimClock):
        stalled = False

        def sleep_until(self, t):
            super().sleep_until(t)
            if not self.stalled and t >= 10 * H_S - 1e-12:
                self.stalled = True
                self.advance(0.1)            # the VM stops us for 100 ms
            return self.now()

    r = rig(puma, clock=StallClock())
    r.stream.arrive(0.0, CommandFrame(holding(puma, r.plant), seq=0))
    OnDemand(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 20))
    skipped = r.body.stats.physics_overruns
    assert skipped % PER_FRAME == 0 and skipped >= 500
    assert r.endpoint.watchdog_trips == 1            # caught up: the rules at every substep
    # the one frame deadline released late is logged with its time and lateness
    (deadline, late_ms), = r.body.stats.late_events
    assert late_ms == pytest.approx(100.0, abs=0.5)
    assert deadline == pytest.approx(round(deadline / (PER_FRAME * H_S)) * PER_FRAME * H_S)
    # every substep either stepped or caught up; the frames stay on the grid
    assert r.plant.t_s == pytest.approx((r.body.stats.steps + skipped) * H_S)
    for t, _ in r.stream.sent:
        assert (t / H_S) % PER_FRAME == pytest.approx(0.0, abs=1e-6) or \
            (t / H_S) % PER_FRAME == pytest.approx(PER_FRAME, abs=1e-6)


def test_the_busy_wait_is_at_most_one_substep():
    p = OnDemand(SimClock(), H_S, PER_FRAME, spin_s=1e-3)
    assert p.spin_s == H_S and p.idle_spin_s <= H_S
