"""The lockstep transport delay lines: a fractional link.delay_ms is a fractional round trip."""

import logging

import numpy as np
import pytest

from hil_tests.conftest import LockstepStepper
from protocol import StateFrame
from hil_config.schema import from_dict


class Echo:
    """Stands in for the firmware: commands the q it was given (None -> -1)."""

    n = 1

    def __init__(self):
        self.seen = []

    def tick(self, k, t_s, frame):
        q = -1.0 if frame is None else float(frame.q_rad[0])
        self.seen.append(q)
        return np.array([q]), True


def round_trip(delay_ms, ticks=20):
    fw = Echo()
    ctl = LockstepStepper(from_dict({"link": {"delay_ms": delay_ms}}), fw)
    out = []
    for k in range(ticks):  # the plant's state at tick k is q = k
        cmd = ctl.step(k, StateFrame(np.array([float(k)]), np.zeros(1), seq=k))
        out.append(float(cmd.duty[0]) if cmd.flags else None)
    return fw.seen, out


@pytest.mark.parametrize("delay_ms", [0.0, 1.0, 2.5, 3.2, 0.3])
def test_the_round_trip_is_twice_the_configured_delay_fractions_included(delay_ms):
    seen, out = round_trip(delay_ms)
    d = delay_ms   # ticks at 1 kHz
    k = 15
    # what reaches the plant at tick k is the state of tick k - 2 d (interpolated)
    assert out[k] == pytest.approx(k - 2 * d, abs=1e-9)
    # commands wait floor(d) whole ticks, the state frames the rest
    assert seen[k] == pytest.approx(k - (2 * d - np.floor(d + 1e-9)), abs=1e-9)


def test_whole_tick_delays_pass_the_frames_unchanged():
    fw = Echo()
    ctl = LockstepStepper(from_dict({"link": {"delay_ms": 2.0}}), fw)
    frames = [StateFrame(np.array([0.1 * k]), np.zeros(1), seq=k) for k in range(8)]
    got = []
    fw.tick = lambda k, t, f: (got.append(f), (np.zeros(1), True))[1]
    for k, f in enumerate(frames):
        ctl.step(k, f)
    assert got[:2] == [None, None] and all(g is frames[i] for i, g in enumerate(got[2:]))
    assert ctl.states.frac == 0.0 and ctl.commands.ticks == 2


def test_a_smith_predictor_under_half_a_tick_says_so_once(caplog):
    from hil_tests.conftest import lockstep_pair
    with caplog.at_level(logging.WARNING, logger="controller"):
        lockstep_pair(from_dict({"controller": {"smith": {"enabled": True}}}))
    notes = [r.getMessage() for r in caplog.records if "Smith" in r.getMessage()]
    assert len(notes) == 1 and "0.15 tick(s)" in notes[0], notes


def test_auto_smith_delay_on_the_raw_wire_in_realtime_falls_back_and_says_so(caplog):
    from controller_target.firmware import Firmware
    from controller_target.program import nominal_model
    cfg = from_dict({"link": {"mode": "realtime", "delay_ms": 5.0},
                     "controller": {"smith": {"enabled": True}}})
    with caplog.at_level(logging.WARNING, logger="controller"):
        fw = Firmware(cfg, nominal_model(cfg))
    assert any("raw wire" in r.getMessage() for r in caplog.records)
    assert fw.smith_p.delay_ticks == pytest.approx(1.2 * 10.125)
    fw.observe_round_trip(0.02)   # nothing to measure with: ignored
    assert fw.smith_p.delay_ticks == pytest.approx(1.2 * 10.125)


def test_auto_smith_delay_on_the_framed_wire_takes_the_median_measured_round_trip():
    from controller_target.firmware import AUTO_RTT_FRAMES, Firmware
    from controller_target.program import nominal_model
    cfg = from_dict({"link": {"mode": "realtime", "delay_ms": 5.0, "wire": "framed"},
                     "controller": {"smith": {"enabled": True}}})
    fw = Firmware(cfg, nominal_model(cfg))
    rtts = [0.0121] * (AUTO_RTT_FRAMES // 2 - 1) + [0.0125] * (AUTO_RTT_FRAMES // 2) + [0.5]
    for r in rtts:
        fw.observe_round_trip(r)
    assert fw.smith_p.delay_ticks == pytest.approx(1.2 * 12.5)   # the median, not the mean
    fw.observe_round_trip(0.05)                                   # later frames change nothing
    assert fw.smith_p.delay_ticks == pytest.approx(1.2 * 12.5)
