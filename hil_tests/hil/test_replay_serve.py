"""The recorded plant ``hil replay --serve`` hands to plant_server's shell: one recorded
frame per step, held until a controller streams (realtime), PlantEnded after the last."""

import numpy as np
import pytest

from plant_server.core import PlantEnded
from protocol import StateFrame, encode

from hil.replay.serve import RecordedPlant, ScaledClock


def recording(count, wire="framed"):
    frames = [encode(StateFrame(np.full(6, 0.1 * i), np.full(6, -0.5 * i), seq=i,
                                sim_time_s=1.0 + i * 1e-3), wire) for i in range(count)]
    return frames, [1.0 + i * 1e-3 for i in range(count)]


def test_each_step_gives_the_next_recorded_frame_then_the_recording_ends():
    frames, t = recording(3)
    p = RecordedPlant(frames, t, 6, "framed", 1000.0)
    assert p.state.q_meas_rad == pytest.approx(np.zeros(6))
    p.set_drives(True)
    s1 = p.step(np.zeros(6), 1e-3)
    assert s1.q_meas_rad == pytest.approx(np.full(6, 0.1)) and s1.t_s == pytest.approx(1.001)
    assert s1.tau_nm == pytest.approx(np.full(6, -0.5)) and s1.drives_enabled
    p.step(np.zeros(6), 1e-3)
    assert p.played == 3 and p.t_s == pytest.approx(2e-3)   # this session's simulated time
    with pytest.raises(PlantEnded, match="the recording ended"):
        p.step(np.zeros(6), 1e-3)


def test_realtime_holds_the_first_frame_until_a_controller_streams():
    frames, t = recording(3, "raw")
    p = RecordedPlant(frames, t, 6, "raw", 1000.0)
    p.hold()
    for _ in range(5):
        assert p.step(np.zeros(6), 1e-3).q_meas_rad == pytest.approx(np.zeros(6))
    p.play()
    got = [p.step(np.zeros(6), 1e-3).q_meas_rad[0] for _ in range(3)]
    assert got == pytest.approx([0.0, 0.1, 0.2])     # the first frame is sent, then on


def test_the_scaled_clock_runs_speed_times_faster():
    class Fake:
        spin_s = 0.0

        def __init__(self):
            self.t = 10.0

        def now(self):
            return self.t

        def sleep_until(self, t):
            self.t = max(self.t, t)
            return self.t

    real = Fake()
    c = ScaledClock(real, 2.0)
    assert c.now() == 20.0
    assert c.sleep_until(22.0) == 22.0 and real.t == 11.0
    c.spin_s = 1e-4
    assert real.spin_s == 1e-4
