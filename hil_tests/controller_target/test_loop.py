"""The controller's loop body (controller_target/loop.py) over a fake link on a SimClock:
the send rule, connect / reconnect with backoff, lost links, shutdown order. No sockets,
no sleeps: the clock only moves when the pacing or the send rule says so."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller_target.executive import Executive
from controller_target.firmware import Firmware
from controller_target.link import LinkError, LinkLost
from controller_target.program import nominal_model
from controller_target.safety import DRIVES_ON
from hil_config.schema import from_dict
from hil_timing.clock import SimClock
from protocol import StateFrame, Wire


class FakeLink:
    """PlantLink's interface, scripted: ``connect_results`` (True/False per attempt),
    ``lose_at`` (poll calls that raise LinkLost), every call logged with the clock time."""

    address = "fake:1"
    link_up_cause = "connected to the fake plant"
    states_duplicated = states_missing = send_stalls = 0
    wire = Wire.RAW

    def __init__(self, clock, q, *, connect_results=(), lose_at=(), frames=True):
        self.clock, self.q = clock, q
        self.connect_results = list(connect_results)
        self.lose_at = set(lose_at)
        self.frames = frames
        self.connected = False
        self.connects = 0
        self.polls = 0
        self.seq = 0
        self.states_received = 0
        self.calls: list[tuple] = []
        self.sent: list[tuple] = []     # (time, seq, duty, enable, ack)

    def connect(self, timeout_s, backoff_s=0.0, backoff_max_s=0.0, should_stop=None):
        ok = self.connect_results.pop(0) if self.connect_results else True
        self.calls.append(("connect", self.clock.now(), timeout_s, ok))
        if not ok:
            raise LinkError("fake plant: refused")
        self.connected = True
        self.connects += 1

    def close(self, graceful=False):
        self.calls.append(("close", self.clock.now(), graceful))
        self.connected = False

    def _frame(self):
        # some torque applied: the plant's drives are on (firmware.py, _check_drive_feedback)
        f = StateFrame(self.q, np.ones(len(self.q)), seq=self.seq, sim_time_s=self.clock.now())
        self.seq += 1
        self.states_received += 1
        return f

    def poll_state(self):
        self.polls += 1
        if self.polls in self.lose_at:
            self.connected = False
            raise LinkLost("fake plant: reset by peer", "link_lost")
        return self._frame() if self.frames else None

    def recv_state(self, timeout_s):
        self.calls.append(("recv", self.clock.now()))
        return self._frame() if self.frames else None

    def send_command(self, duty, *, ack=0, sim_time_s=0.0, enable=True):
        self.calls.append(("send", self.clock.now(), bool(enable), bool(np.any(duty))))
        self.sent.append((self.clock.now(), len(self.sent), np.array(duty), enable, ack))
        return type("Sent", (), {"seq": len(self.sent) - 1})()


def rig(settings=None, **link_kw):
    cfg = from_dict(settings or {})
    fw = Firmware(cfg, nominal_model(cfg))
    clock = SimClock()
    q0 = np.array(nominal_model(cfg).pose(cfg.scenario.q0), dtype=np.float64)
    link = FakeLink(clock, q0, **link_kw)
    return cfg, fw, clock, link


def test_realtime_sends_every_tick_at_the_exact_due_time():
    """link.delay_ms = 2.5: the command of tick k leaves at k T + 125 us + 2.5 ms exactly
    (not at the next tick after it is due); the frame polled at tick k reaches the firmware
    at the first tick at or after k T + 2.5 ms; drives off -> all-zero duty, still sent."""
    cfg, fw, clock, link = rig({"link": {"delay_ms": 2.5}, "scenario": {"autostart": False}})
    got, states = [], []
    ex = Executive(cfg, fw, link, clock=clock, timing=False,
                   on_iteration=lambda k, out, sent: (got.append((k, out.frame, len(sent))),
                                                      states.append(out.state)))
    assert ex.run_realtime(0.02) == "duration reached"
    T, lat = 1e-3, 125e-6
    times = [t for t, *_ in link.sent]
    assert times == pytest.approx([k * T + lat + 2.5e-3 for k in range(len(times))], abs=1e-12)
    assert ex.stats.ticks == 20 and len(times) == 20 - 2   # ticks 0..19; two still due
    assert [n for _, _, n in got[:4]] == [0, 0, 1, 1]
    # the frame polled at tick k (seq k) is the firmware's at tick k + 3 (2.5 ms, next tick)
    assert [f.seq if f is not None else None for _, f, _ in got[:6]] == [None, None, None, 0, 1, 2]
    # the acks name the frame the firmware had; command i is tick i's
    assert [a for *_, a in link.sent[:5]] == [0, 0, 0, 0, 1]
    for i, (_, _, duty, enable, _) in enumerate(link.sent):
        driving = states[i] in DRIVES_ON
        assert enable == driving and (np.any(duty) == driving), (i, states[i])
    assert not all(s in DRIVES_ON for s in states) and any(s in DRIVES_ON for s in states)


def test_realtime_releases_are_put_in_step_with_the_state_frames():
    """controller.release_sync = 'state_frames' (the executive sets release_offset_s on the
    wall clock): tick 0 is released release_offset_s after the first new state frame's
    arrival, every later tick a whole number of periods after it (each command leaves
    125 us into its tick); no frame within the wait: free phase, released at once."""
    cfg, fw, clock, link = rig({"scenario": {"autostart": False}})
    link.arrival_phase = lambda period_s, frames, timeout_s: clock.now() + 0.37e-3
    ex = Executive(cfg, fw, link, clock=clock, timing=False)
    ex.release_offset_s = 0.1e-3
    ex.run_realtime(0.005)
    times = [t for t, *_ in link.sent]
    assert times == pytest.approx([0.47e-3 + k * 1e-3 + 125e-6 for k in range(len(times))],
                                  abs=1e-12)
    cfg, fw, clock, link = rig({"scenario": {"autostart": False}})
    link.arrival_phase = lambda period_s, frames, timeout_s: None
    ex = Executive(cfg, fw, link, clock=clock, timing=False, quiet=True)
    ex.release_offset_s = 0.1e-3
    ex.run_realtime(0.003)
    assert link.sent[0][0] == pytest.approx(125e-6, abs=1e-12)


def test_realtime_without_a_plant_at_the_start_gives_up_after_the_connect_timeout():
    cfg, fw, clock, link = rig(connect_results=[False])
    ex = Executive(cfg, fw, link, clock=clock)
    assert ex.run_realtime(1.0) == "plant unreachable"
    assert link.calls == [("connect", 0.0, cfg.link.connect_timeout_s, False)]
    assert ex.stats.ticks == 0


def test_realtime_reconnects_with_doubling_backoff_and_counts_it_as_a_reset():
    """Lost at the 10th poll; the reconnects fail twice: attempts at the next tick, then
    after 50 ms and 100 ms of backoff (in the loop, 0.2 s each), the third one succeeds."""
    cfg, fw, clock, link = rig(connect_results=[True, False, False, True], lose_at={10})
    ex = Executive(cfg, fw, link, clock=clock, quiet=True)
    ex.run_realtime(0.4)
    attempts = [(t, timeout, ok) for what, t, *rest in link.calls if what == "connect"
                for timeout, ok in [rest]]
    assert [(timeout, ok) for _, timeout, ok in attempts] == [(10.0, True), (0.2, False),
                                                              (0.2, False), (0.2, True)]
    t = [a[0] for a in attempts]
    assert t[0] == 0.0 and t[1] == pytest.approx(0.010)      # the tick after the loss
    # then at the first release at or after the backoff (50 ms, then 100 ms)
    assert t[1] + 0.05 <= t[2] < t[1] + 0.05 + 1e-3 + 1e-12
    assert t[2] + 0.1 <= t[3] < t[2] + 0.1 + 1e-3 + 1e-12
    assert ex.stats.reconnects == 1
    assert [x["code"] for x in ex.stats.link_losses] == ["link_lost"]
    events = [(s["state"], s["event"]) for s in fw.report()["states"]]
    i = events.index(("ESTOP", "link_lost"))
    assert ("INIT_CHECK", "link_up") in events[i:]     # the reconnect is the reset
    assert events[-1] == ("READY", "frames_ok")
    # no commands while the link is down: from the tick of the loss to the reconnect
    assert [s for s, *_ in link.sent if t[1] - 1e-3 < s < t[3]] == []


def test_realtime_without_state_frames_keeps_sending_zero_duty():
    cfg, fw, clock, link = rig(frames=False)
    ex = Executive(cfg, fw, link, clock=clock)
    ex.run_realtime(0.05)
    assert fw.state.value == "INIT_CHECK"   # connected, but no frame to check
    assert len(link.sent) == 50              # a command every tick all the same: drives off
    assert not any(enable or np.any(duty) for _, _, duty, enable, _ in link.sent)


def test_lockstep_shutdown_takes_the_owed_state_before_the_drives_off_command():
    cfg, fw, clock, link = rig()
    ex = Executive(cfg, fw, link, clock=clock)
    assert ex.run_lockstep(0.01) == "duration reached"
    assert ex.stats.ticks == 10
    n_calls = len(link.calls)
    ex.shutdown()
    tail = [c[0] for c in link.calls[n_calls:]]
    assert tail == ["recv", "send", "close"]
    assert link.calls[n_calls + 1][2:] == (False, False)      # enable off, zero duty
    assert link.calls[-1][2] is True                            # graceful close


def test_lockstep_without_a_state_frame_is_a_stale_link_loss():
    cfg, fw, clock, link = rig({"link": {"reconnect": False}}, frames=False)
    ex = Executive(cfg, fw, link, clock=clock, quiet=True)
    ex.max_ticks = 3
    link_stale = []

    def one_stale_then_frames(timeout):
        link.calls.append(("recv", clock.now()))
        if not link_stale:
            link_stale.append(timeout)
            return None
        return link._frame()
    link.recv_state = one_stale_then_frames
    ex.run_lockstep(0.0)
    assert link_stale == [cfg.plant.step_timeout_s + 1.0]
    assert [x["code"] for x in ex.stats.link_losses] == ["stale"]
    assert ex.stats.ticks == 3 and not math.isnan(ex.stats.compute.summary_us()["p50"] or 0.0)
