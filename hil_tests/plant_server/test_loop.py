"""The plant's one loop body (plant_server/loop.py) on a simulated clock, over a fake stream:
the realtime pacing (absolute deadlines, a state frame every 1 ms, deadlines skipped after a
stall with the drive rules applied at every catch-up substep, the idle timeout) and the
lockstep pacing (one period per command, the step timeout, a controller that runs ahead).
No sockets, no sleeps: the clock moves only when the loop waits."""

from types import SimpleNamespace

import numpy as np
import pytest

from hil_config.schema import from_dict
from hil_timing.clock import SimClock
from plant_server.core import Plant, PlantParams
from plant_server.endpoint import PlantEndpoint
from plant_server.loop import Lockstep, PlantLoop, Realtime
from plant_server.server import PlantStats
from protocol import CommandFrame, Decoder, FrameKind
from robot_model import RobotModel

H_S = 1.0 / 5000.0
PER_FRAME = 5             # 5 kHz physics, 1 kHz state frames


@pytest.fixture(scope="module")
def puma():
    return RobotModel.puma560()


class FakeStream:
    """What the loop reads and writes: commands that arrive at given clock times."""

    def __init__(self, clock, wire="raw"):
        self.clock = clock
        self.inbox = []             # [(arrival time, frame or None, problem or None)]
        self.sent = []              # [(clock time, bytes)]
        self.lost = None
        self.closed = self.closing = False
        self.conn = SimpleNamespace(peer="127.0.0.1:4242")
        self.wire = wire

    def arrive(self, t, frame, problem=None):
        self.inbox.append((t, frame, problem))
        self.inbox.sort(key=lambda item: item[0])

    def receive(self, max_frames):
        now = self.clock.now()
        due = [item for item in self.inbox if item[0] <= now + 1e-12][:max_frames]
        del self.inbox[:len(due)]
        return [(frame, problem) for _, frame, problem in due]

    def send(self, data):
        self.sent.append((self.clock.now(), data))
        return True

    def send_all(self, data, timeout_s):
        self.sent.append((self.clock.now(), data))

    def wait(self, timeout_s, spin_s):
        """Lockstep: the clock moves to the next arrival, or by the whole timeout."""
        now = self.clock.now()
        if self.inbox and self.inbox[0][0] <= now + timeout_s:
            self.clock.sleep_until(self.inbox[0][0])
            return True
        self.clock.advance(timeout_s)
        return False

    def states(self, n=6):
        dec = Decoder(FrameKind.STATE, n, self.wire)
        out = []
        for t, data in self.sent:
            dec.feed(data)
            out.append((t, dec.next_frame()))
        return out


class FakeShell:
    def __init__(self):
        self.closed, self.lost, self.failures = [], [], []

    def close_stream(self, rt, reason):
        self.closed.append(reason)

    def stream_lost(self, rt):
        self.lost.append(rt.lost)

    def diverged(self, why):
        self.failures.append(why)


def rig(puma, *, mode="realtime", wire="raw", clock=None, **plant_cfg):
    cfg = from_dict({"link": {"wire": wire, "mode": mode}, "plant": plant_cfg})
    plant = Plant(puma, PlantParams.from_config(cfg, puma))
    plant.reset(puma.pose(cfg.scenario.q0))
    endpoint = PlantEndpoint(cfg, plant)
    clock = clock or SimClock()
    shell = FakeShell()
    body = PlantLoop(endpoint, PlantStats(), shell, clock=clock)
    stream = FakeStream(clock, wire)
    endpoint.new_connection()
    endpoint.stream_started(plant.t_s)
    body.stream = stream
    return SimpleNamespace(cfg=cfg, plant=plant, endpoint=endpoint, clock=clock, shell=shell,
                           body=body, stream=stream)


def holding(puma, plant):
    return puma.rne(plant.q, np.zeros(6), np.zeros(6)) / plant.p.actuator.peak_torque_nm


def until_steps(body, n):
    return lambda: body.stats.steps >= n


# ---------------------------------------------------------------- realtime
def test_realtime_steps_on_absolute_deadlines_and_sends_a_frame_every_1_ms(puma):
    r = rig(puma, wire="framed")   # the framed state frame carries the simulated time
    Realtime(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 50))
    assert r.body.stats.steps == 50 and r.plant.t_s == pytest.approx(50 * H_S)
    states = r.stream.states()
    assert len(states) == 10 == r.body.stats.state_frames_sent
    # frame j leaves at the deadline of substep 5 j and carries the state after it
    for j, (t, frame) in enumerate(states):
        assert t == pytest.approx(5 * j * H_S, abs=1e-15)
        assert frame.seq == j
        assert frame.sim_time_s == pytest.approx((5 * j + 1) * H_S, abs=1e-7)
    assert r.body.stats.physics_overruns == 0
    assert r.body.stats.physics_lateness.summary_us()["max"] == 0.0   # a SimClock is never late


def test_realtime_applies_a_command_at_the_first_substep_after_it_arrives(puma):
    r = rig(puma)
    duty = holding(puma, r.plant)
    r.stream.arrive(3.5 * H_S, CommandFrame(duty, seq=0))
    enabled = []
    r.body.stats.steps = 0

    def stop():
        enabled.append(r.plant.drives_enabled)
        return r.body.stats.steps >= 8

    Realtime(r.clock, H_S, PER_FRAME).run(r.body, stop)
    # substeps at 0, h, 2h, 3h run braked; the one at 4h takes the command
    assert enabled == [False] * 5 + [True] * 4
    assert r.endpoint.commands_applied == 1 and r.body.stats.commands == 1


def test_a_stall_skips_whole_frame_periods_and_the_watchdog_trips_at_its_substep(puma):
    """A 100 ms stall right after a command: the deadlines missed are skipped (counted),
    caught up in simulated time, and the drive watchdog (50 ms) cuts the drives at the
    first catch-up substep more than 50 ms after the command, not at the end."""

    class StallClock(SimClock):
        stalled = False

        def sleep_until(self, t):
            now = super().sleep_until(t)
            if not self.stalled and t >= 10 * H_S - 1e-12:
                self.stalled = True
                self.advance(0.1)            # the VM stops us for 100 ms
            return self.now()

    r = rig(puma, clock=StallClock())
    trips = []
    r.endpoint.on_drives = lambda on, why: trips.append((r.plant.t_s, on, why))
    duty = holding(puma, r.plant)
    t_cmd = 10 * H_S
    r.stream.arrive(t_cmd, CommandFrame(duty, seq=0))
    Realtime(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 12))
    skipped = r.body.stats.physics_overruns
    assert skipped % PER_FRAME == 0 and skipped >= 500
    assert r.endpoint.watchdog_trips == 1
    (t_on, on, _), (t_off, off, why) = trips
    assert on and not off and why.startswith("drive watchdog")
    assert t_on == pytest.approx(t_cmd)
    # enforce runs before a substep, at the plant's time: the first one more than 50 ms on
    assert t_off == pytest.approx(t_cmd + 251 * H_S)
    # simulated time stays honest: every deadline either stepped or caught up
    assert r.plant.t_s == pytest.approx((12 + skipped) * H_S)


def test_the_standstill_brake_engages_at_its_substep_between_commands(puma):
    """An all-zero command at 1 ms, then none (a stalled link): the brake engages
    zero_duty_brake_s (2 ms) after it, at that substep, not at a later command."""
    r = rig(puma)
    changes = []
    r.endpoint.on_drives = lambda on, why: changes.append((r.plant.t_s, on, why))
    r.stream.arrive(0.0, CommandFrame(holding(puma, r.plant), seq=0))
    r.stream.arrive(5 * H_S, CommandFrame(np.zeros(6), seq=1))   # then nothing more
    Realtime(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 30))
    assert r.cfg.plant.zero_duty_brake_s == pytest.approx(10 * H_S)
    (_, on, _), (t_off, off, why) = changes
    assert on and not off and why.startswith("standstill brake")
    assert t_off == pytest.approx(15 * H_S)
    assert r.plant.state.braked and r.endpoint.watchdog_trips == 0


def test_the_idle_timeout_closes_a_controller_that_sends_no_valid_command(puma):
    r = rig(puma, idle_timeout_s=0.01)
    r.stream.arrive(0.0, None, "command rejected: non-finite duty")   # not valid
    Realtime(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 60))
    (reason,) = r.shell.closed
    assert reason.startswith("no valid command from controller 127.0.0.1:4242 for 0.01 s")
    assert r.stream.closing and r.body.stats.rejected_commands == 1
    # closed once, at the first substep more than 10 ms after the stream started
    assert r.endpoint.idle(0.01, "x") is None and r.endpoint.idle(0.01 + H_S, "x") is not None


def test_a_lost_stream_is_handed_back_and_no_longer_served(puma):
    r = rig(puma)
    r.stream.lost = "controller closed the connection"
    Realtime(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 3))
    assert r.shell.lost == ["controller closed the connection"]
    assert r.body.stream is None and r.stream.sent == []


def test_framed_duplicates_are_ignored_and_gaps_counted(puma):
    r = rig(puma, wire="framed")
    duty = holding(puma, r.plant)
    for t, seq in ((0.0, 0), (H_S, 0), (2 * H_S, 3)):
        r.stream.arrive(t, CommandFrame(duty, seq=seq, flags=1))
    Realtime(r.clock, H_S, PER_FRAME).run(r.body, until_steps(r.body, 4))
    s = r.body.stats
    assert (s.commands, s.commands_duplicated, s.commands_missing) == (3, 1, 2)
    assert r.endpoint.commands_applied == 2


# ---------------------------------------------------------------- lockstep
def test_lockstep_answers_each_command_with_the_next_state(puma):
    r = rig(puma, mode="lockstep", wire="framed")
    duty = holding(puma, r.plant)
    for k in range(5):
        r.stream.arrive(k * 1e-4, CommandFrame(duty, seq=k, flags=1))
    pacing = Lockstep(r.clock, timeout_s=1.0)
    pacing.run(r.body, r.stream)          # ends at the step timeout after the 5th
    states = [f for _, f in r.stream.states()]
    assert [f.seq for f in states] == [0, 1, 2, 3, 4, 5]
    assert [round(f.sim_time_s, 6) for f in states] == [0.0, 0.001, 0.002, 0.003, 0.004, 0.005]
    assert r.body.stats.steps == 5
    (reason,) = r.shell.closed
    assert reason.startswith("no command for 1 s in lockstep (step timeout after state 5)")


def test_lockstep_step_timeout_counts_from_the_last_state_sent(puma):
    r = rig(puma, mode="lockstep")
    r.stream.arrive(0.4, CommandFrame(np.zeros(6), seq=0))
    Lockstep(r.clock, timeout_s=1.0).run(r.body, r.stream)
    # state 0 at t = 0, command at 0.4 -> state 1 at 0.4, then the timeout at 1.4
    assert r.clock.now() == pytest.approx(1.4)
    assert len(r.shell.closed) == 1 and r.body.stats.steps == 1


def test_a_lockstep_controller_that_runs_ahead_is_closed_with_nothing_stepped(puma):
    r = rig(puma, mode="lockstep")
    r.stream.arrive(0.1, CommandFrame(np.zeros(6), seq=0))
    r.stream.arrive(0.1, CommandFrame(np.zeros(6), seq=1))
    Lockstep(r.clock, timeout_s=1.0).run(r.body, r.stream)
    (reason,) = r.shell.closed
    assert reason.startswith("controller ran ahead in lockstep: at least 2 commands")
    assert r.body.stats.steps == 0 and r.plant.t_s == 0.0 and r.body.stats.commands == 2


def test_a_lockstep_command_before_its_state_was_sent_closes_the_stream(puma):
    """The second command arrives while the first is being stepped (before the state it
    should answer left): one ahead; the state is not sent."""
    r = rig(puma, mode="lockstep")
    r.stream.arrive(0.1, CommandFrame(np.zeros(6), seq=0))
    original = r.endpoint.lockstep

    def lockstep(*args, **kw):
        out = original(*args, **kw)
        r.stream.arrive(r.clock.now(), CommandFrame(np.zeros(6), seq=1))
        return out

    r.endpoint.lockstep = lockstep
    Lockstep(r.clock, timeout_s=1.0).run(r.body, r.stream)
    (reason,) = r.shell.closed
    assert reason.startswith("controller ran ahead in lockstep: a command arrived before "
                             "state frame 1 was sent")
    assert len(r.stream.sent) == 1 and r.body.stats.steps == 1
