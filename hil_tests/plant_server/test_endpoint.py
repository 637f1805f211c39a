"""The plant endpoint's command rules on simulated time: standstill brake, drive watchdog per
physics substep (stall catch-up included), one command per state frame in lockstep."""

import numpy as np
import pytest

from protocol import CommandFrame
from hil_config.schema import from_dict
from robot_model import RobotModel
from plant_server.core import Plant, PlantParams
from plant_server.endpoint import ControllerRanAhead, PlantEndpoint

WIRES = ("raw", "framed")
PERIOD_S = 1e-3
H_S = 1.0 / 5000.0            # default physics substep
SUB_PER_CMD = 5               # realtime: a 1 kHz controller, one command every 5 substeps
MOVE_LIMIT_RAD = 1e-3


@pytest.fixture(scope="module")
def puma():
    return RobotModel.puma560()


def make(puma, wire, **plant_cfg):
    cfg = from_dict({"link": {"wire": wire}, "plant": plant_cfg})
    plant = Plant(puma, PlantParams.from_config(cfg, puma))
    plant.reset(puma.pose(cfg.scenario.q0))
    return cfg, plant, PlantEndpoint(cfg, plant)


def cmd(duty, seq=0, enable=True):
    return CommandFrame(duty, seq=seq, flags=1 if enable else 0)


def holding_duty(puma, plant):
    """Duty that cancels gravity at the current pose: tau = duty * peak (actuator.py)."""
    g = puma.rne(plant.q, np.zeros(6), np.zeros(6))
    return g / plant.p.actuator.peak_torque_nm


def ramp(duty0, steps):
    """The firmware's ESTOP ramp: duty0 linearly to exactly zero over ``steps`` commands."""
    return [duty0 * (1.0 - (i + 1) / steps) for i in range(steps)]


class Lockstep:
    def __init__(self, endpoint):
        self.e, self.seq = endpoint, 0

    def send(self, duty, enable=True):
        frame, problem = self.e.lockstep(cmd(duty, self.seq, enable))
        self.seq += 1
        assert problem is None
        state = self.e.plant.state
        assert frame.drives_enabled == state.drives_enabled  # the flag the wire reports
        return state


class Realtime:
    """The realtime server's data path on simulated time: a command, then 5 substeps."""

    def __init__(self, endpoint):
        self.e, self.seq = endpoint, 0

    def send(self, duty, enable=True):
        problem = self.e.command(cmd(duty, self.seq, enable), None, self.e.plant.t_s)
        self.seq += 1
        assert problem is None
        return self.e.advance(H_S, SUB_PER_CMD)


PACINGS = {"lockstep": Lockstep, "realtime": Realtime}


def test_the_plant_starts_braked(puma):
    _, plant, _ = make(puma, "raw")
    assert plant.state.braked and not plant.state.drives_enabled


@pytest.mark.parametrize("pacing", PACINGS)
@pytest.mark.parametrize("wire", WIRES)
def test_three_seconds_of_zero_duty_hold_the_arm(puma, wire, pacing):
    """INIT_CHECK: the firmware sends exact zeros; the arm must stay on its brakes."""
    _, plant, e = make(puma, wire)
    link = PACINGS[pacing](e)
    q0 = plant.q.copy()
    for _ in range(3000):
        link.send(np.zeros(6))
        assert not plant.drives_enabled
    assert plant.t_s == pytest.approx(3.0)
    assert np.abs(plant.q - q0).max() < MOVE_LIMIT_RAD


@pytest.mark.parametrize("pacing", PACINGS)
@pytest.mark.parametrize("wire", WIRES)
def test_a_ramp_to_zero_parks_the_arm(puma, wire, pacing):
    """SAFE_STOP after the ESTOP ramp: exact zeros on the raw wire (no drives-off flag)."""
    cfg, plant, e = make(puma, wire)
    link = PACINGS[pacing](e)
    hold = holding_duty(puma, plant)
    for _ in range(100):
        link.send(hold)
    assert plant.drives_enabled
    for duty in ramp(hold, 5):  # 5 ms ramp, the last command exactly zero
        link.send(duty)
    q_end = plant.q.copy()
    for _ in range(3000):
        link.send(np.zeros(6))
    assert plant.state.braked
    assert np.abs(plant.q - q_end).max() < MOVE_LIMIT_RAD
    assert e.reason.startswith("standstill brake")


@pytest.mark.parametrize("pacing", PACINGS)
@pytest.mark.parametrize("wire", WIRES)
def test_the_first_non_zero_command_releases_the_brakes(puma, wire, pacing):
    _, plant, e = make(puma, wire)
    link = PACINGS[pacing](e)
    for _ in range(10):
        link.send(np.zeros(6))
    assert plant.state.braked
    state = link.send(np.array([0.0, 0.0, 0.0, 0.0, 1e-3, 0.0]))
    assert state.drives_enabled and not state.braked
    assert e.reason == "valid commands resumed"


@pytest.mark.parametrize("wire", WIRES)
def test_lockstep_zero_duty_brakes_after_zero_duty_brake_s(puma, wire):
    """Commands every 1 ms, plant.zero_duty_brake_s = 2 ms: the zero run starts with the
    first zero command; the third one (2 ms later) disables the drives."""
    _, plant, e = make(puma, wire)
    link = Lockstep(e)
    link.send(holding_duty(puma, plant))
    on = [link.send(np.zeros(6)).drives_enabled for _ in range(4)]
    assert on == [True, True, False, False]


def test_the_framed_drives_off_flag_still_brakes_at_once(puma):
    _, plant, e = make(puma, "framed")
    link = Lockstep(e)
    hold = holding_duty(puma, plant)
    assert link.send(hold).drives_enabled
    assert not link.send(hold, enable=False).drives_enabled
    assert plant.state.braked
    assert e.reason == "controller requested drives off"


def test_stall_catch_up_trips_the_watchdog_at_its_substep(puma):
    """A VM stall: no command arrives while the physics catches up substep by substep. The
    watchdog (50 ms) must cut the drives at the first substep whose simulated time is more
    than 50 ms after the last command: substep 251 of 5 kHz (250 x 0.2 ms = 50 ms exactly
    is still allowed), not after the whole catch-up."""
    cfg, plant, e = make(puma, "raw")
    trips = []
    e.on_drives = lambda enabled, reason: trips.append((plant.t_s, enabled, reason))
    duty = holding_duty(puma, plant)
    t_cmd = plant.t_s
    e.command(cmd(duty), None, t_cmd)
    enabled = [e.advance(H_S).drives_enabled for _ in range(1000)]  # a 200 ms stall
    expected = int(round(cfg.plant.cmd_timeout_s / H_S)) + 1
    assert expected == 251
    assert enabled.index(False) == expected and not any(enabled[expected:])
    assert e.watchdog_trips == 1
    (t_trip, en, reason), = trips[1:]   # trips[0]: enabled by the command
    assert not en and t_trip == pytest.approx(t_cmd + expected * H_S)
    assert reason == "drive watchdog: no valid command for 50 ms (limit 50 ms)"
    # the commands queued during the stall are read afterwards and resume the drives
    e.command(cmd(duty), None, plant.t_s)
    assert plant.drives_enabled


def test_stall_catch_up_applies_the_standstill_brake_at_its_substep(puma):
    """The last command before the stall was all zero (right after a ramp): the brake
    engages zero_duty_brake_s (2 ms = 10 substeps) after it, inside the catch-up."""
    cfg, plant, e = make(puma, "raw")
    e.command(cmd(holding_duty(puma, plant)), None, plant.t_s)
    e.advance(H_S, SUB_PER_CMD)
    e.command(cmd(np.zeros(6)), None, plant.t_s)
    enabled = [e.advance(H_S).drives_enabled for _ in range(100)]
    expected = int(round(cfg.plant.zero_duty_brake_s / H_S))
    assert expected == 10
    assert enabled.index(False) == expected and not any(enabled[expected:])
    assert e.watchdog_trips == 0 and plant.state.braked


def test_zero_duty_brake_s_zero_brakes_at_the_first_zero_command(puma):
    _, plant, e = make(puma, "raw", zero_duty_brake_s=0.0)
    link = Lockstep(e)
    assert link.send(holding_duty(puma, plant)).drives_enabled
    assert not link.send(np.zeros(6)).drives_enabled


def test_a_rejected_command_then_zeros_keep_the_drives_off(puma):
    _, plant, e = make(puma, "raw")
    link = Lockstep(e)
    link.send(holding_duty(puma, plant))
    frame, problem = e.lockstep(cmd([0.0, 1.5, 0, 0, 0, 0]))
    assert "outside [-1, 1]" in problem and not frame.drives_enabled
    assert not link.send(np.zeros(6)).drives_enabled


def test_one_command_per_state_frame(puma):
    _, plant, e = make(puma, "framed")
    assert e.one_command([]) is None
    a = cmd(np.zeros(6), seq=0)
    assert e.one_command([(a, None)]) == (a, None)
    # a duplicate (same seq, e.g. a duplicating link) is dropped and counted, not an error
    b = cmd(np.zeros(6), seq=1)
    assert e.one_command([(b, None), (b, None)]) == (b, None)
    assert e.commands_duplicated == 1
    c, d = cmd(np.zeros(6), seq=2), cmd(np.zeros(6), seq=3)
    with pytest.raises(ControllerRanAhead, match=r"at least 2 commands arrived for state frame .*"
                                                 r"expected exactly one .*none of them was applied"):
        e.one_command([(c, None), (d, None)])
    t_s = plant.t_s
    assert plant.t_s == t_s  # nothing stepped


def test_raw_one_command_counts_rejected_frames_too(puma):
    _, _, e = make(puma, "raw")
    with pytest.raises(ControllerRanAhead):
        e.one_command([(cmd(np.zeros(6)), None), (None, "command rejected: duty[0] is nan")])


def test_receive_ignores_a_framed_repeat_and_counts_what_it_applied(puma):
    _, plant, e = make(puma, "framed")
    duty = holding_duty(puma, plant)
    assert e.receive(cmd(duty, seq=7), None, 0.0) is None
    assert e.receive(cmd(duty * 2, seq=7), None, 0.0) is None    # a repeat: not taken
    assert np.array_equal(e.duty, duty)
    problem = e.receive(None, "command rejected: non-finite duty", 1e-3)
    assert "drives disabled until a valid command arrives" in problem
    assert (e.commands_applied, e.commands_rejected, e.commands_duplicated) == (1, 1, 1)
    assert not plant.drives_enabled


def test_substep_applies_the_rules_at_the_time_it_is_given(puma):
    """The in-process runner gives its own clock's time (k T + i h), not the plant's."""
    cfg, plant, e = make(puma, "raw")
    e.receive(cmd(holding_duty(puma, plant)), None, 0.0)
    e.substep(H_S, t_s=cfg.plant.cmd_timeout_s)           # exactly the limit: allowed
    assert plant.drives_enabled
    e.substep(H_S, t_s=cfg.plant.cmd_timeout_s + H_S)     # more: the watchdog
    assert not plant.drives_enabled and e.watchdog_trips == 1


def test_the_idle_timeout_counts_from_the_stream_start_then_from_the_last_valid_command(puma):
    _, plant, e = make(puma, "raw", idle_timeout_s=3.0)
    e.new_connection()
    e.stream_started(10.0)
    assert e.idle(13.0, "peer") is None
    assert "for 3 s in realtime" in e.idle(13.001, "peer")
    e.receive(cmd(np.zeros(6)), None, 12.0)                # a valid (zero) command
    assert e.idle(15.0, "peer") is None and e.idle(15.001, "peer") is not None
    e.receive(None, "command rejected: non-finite duty", 14.0)   # not valid: no reset
    assert e.idle(15.001, "peer") is not None


def test_idle_timeout_zero_never_closes(puma):
    _, _, e = make(puma, "raw", idle_timeout_s=0.0)
    e.stream_started(0.0)
    assert e.idle(1e6, "peer") is None


def test_disconnect_turns_the_drives_off_and_forgets_the_command(puma):
    _, plant, e = make(puma, "raw")
    e.receive(cmd(holding_duty(puma, plant)), None, 0.0)
    assert plant.drives_enabled
    e.disconnect("controller gone")
    assert not plant.drives_enabled and e.reason == "controller gone"
    assert not e.duty.any() and e.cmd_t_s == -np.inf


def test_early_counts_the_commands_that_are_not_repeats(puma):
    _, plant, e = make(puma, "framed")
    e.state_frame(plant.state)                  # state 0 on connect
    e.lockstep(cmd(np.zeros(6), seq=0))         # command 0 -> state 1 (not sent yet)
    assert e.early([(cmd(np.zeros(6), seq=0), None)]) == 0     # a repeat of the last one
    assert e.early([(cmd(np.zeros(6), seq=1), None)]) == 1
    assert e.early_reason().startswith("controller ran ahead in lockstep: a command arrived "
                                       "before state frame 1 was sent")
