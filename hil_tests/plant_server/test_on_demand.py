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


class StallClock(SimClock):
    """A SimClock that stalls once by ``stall_s`` (the VM stops the thread) at the first
    sleep to 2 ms (substep 10: a frame's deadline) or later."""

    def __init__(self, stall_s):
        super().__init__()
        self.stall_s = stall_s
        self.stalled = False

    def sleep_until(self, t):
        super().sleep_until(t)
        if not self.stalled and t >= 10 * H_S - 1e-12:
            self.stalled = True
            self.advance(self.stall_s)
        return self.now()


def test_a_stall_skips_whole_frame_periods_and_catches_up_in_simulated_time(puma):
    r = rig(puma, clock=StallClock(0.1))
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


@pytest.mark.parametrize("pacing", [Realtime, OnDemand])
def test_a_frame_held_up_by_a_stall_carries_the_state_of_when_it_leaves(puma, pacing):
    """A 3.7 ms stall at a frame's deadline: the frame sent when the thread runs again is
    the newest one of the grid whose deadline has passed (3 frame periods integrated
    first), not the held-up one of 3.7 ms ago, which a controller would take for the
    arm's present position and read the next frame as a jump. Oracle: the same loop
    without the stall, frame for frame at the same simulated time."""
    stall_s = 3.7e-3
    runs = []
    for clock, steps in ((SimClock(), 71), (StallClock(stall_s), 41)):
        r = rig(puma, wire="framed", clock=clock)
        r.stream.arrive(0.0, CommandFrame(holding(puma, r.plant), seq=0, flags=1))
        pacing(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, steps))
        runs.append(r)
    calm, stalled = runs
    assert stalled.body.stats.physics_overruns == 3 * PER_FRAME
    by_time = {round(f.sim_time_s / H_S): f for _, f in calm.stream.states()}
    sent = stalled.stream.states()
    for t_sent, f in sent:
        # what leaves is never more than a frame period old, and it is the calm loop's frame
        assert t_sent - f.sim_time_s < PER_FRAME * H_S
        twin = by_time[round(f.sim_time_s / H_S)]
        assert np.array_equal(f.q_rad, twin.q_rad) and np.array_equal(f.tau_nm, twin.tau_nm)
    # the frame after the stall: substep 25's (deadline 5 ms), sent at 2 ms + 3.7 ms
    t_sent, f = next((t, f) for t, f in sent if t > 10 * H_S)
    assert t_sent == pytest.approx(10 * H_S + stall_s)
    assert f.sim_time_s == pytest.approx(26 * H_S, abs=1e-7)
