"""Safety: the whole state x event table against an independently written expectation, the
machine's log and refusals, the e-stop ramp on ticks, and the checks' messages."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.hal import ParameterError
from controller_target.safety import (TABLE, Event, Ignore, Refuse, SafetyMachine, SafetyParams,
                                      State, STREAM_SLACK, check_finite, check_soft_limits,
                                      check_stale, check_stream_deficit, check_temperature,
                                      check_torque, estop_duty, estop_ramp_ticks,
                                      stream_deficit)

# Expected outcome of every event in every state, written out by hand from the rules:
# a state name = transition; "-" = ignored; "no" = refused with a reason.
STATES = ["BOOT", "INIT_CHECK", "READY", "RUNNING", "HOLD", "ESTOP", "SAFE_STOP"]
EXPECTED = """
event             BOOT        INIT_CHECK  READY    RUNNING  HOLD     ESTOP      SAFE_STOP
frames_ok         -           READY       -        -        -        -          -
init_failed       -           ESTOP       -        -        -        -          -
start             no          no          RUNNING  -        RUNNING  no         no
stop              -           -           HOLD     HOLD     -        -          -
trajectory_done   -           -           HOLD     HOLD     -        -          -
estop_request     ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
stale_data        -           ESTOP       ESTOP    ESTOP    ESTOP    -          -
soft_limit        ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
torque_assert     ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
non_finite        ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
over_temperature  ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
byte_order        ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
protocol_error    ESTOP       ESTOP       ESTOP    ESTOP    ESTOP    -          -
link_lost         -           ESTOP       ESTOP    ESTOP    ESTOP    -          -
drives_off        -           -           ESTOP    ESTOP    ESTOP    -          -
link_up           INIT_CHECK  -           -        -        -        no         INIT_CHECK
reset             -           -           no       no       no       no         INIT_CHECK
duty_zeroed       -           -           -        -        -        SAFE_STOP  -
"""


def expected_cells():
    rows = [line.split() for line in EXPECTED.strip().splitlines()]
    assert rows[0][1:] == STATES
    return {(state, row[0]): cell for row in rows[1:] for state, cell in zip(STATES, row[1:])}


CELLS = expected_cells()


def test_expectation_covers_every_state_and_event():
    assert {s for s, _ in CELLS} == {s.value for s in State}
    assert {e for _, e in CELLS} == {e.value for e in Event}
    assert len(CELLS) == len(State) * len(Event)


@pytest.mark.parametrize("state,event", sorted(CELLS), ids=lambda x: x)
def test_every_cell_of_the_table(state, event):
    want = CELLS[(state, event)]
    m = SafetyMachine(State(state), tick=100)
    tr = m.handle(event, cause="test", tick=107)
    cell = TABLE[State(state)][Event(event)]
    if want == "-":
        assert tr is None and isinstance(cell, Ignore) and cell.reason
        assert m.state == State(state) and m.refusals == [] and m.log == []
    elif want == "no":
        assert tr is None and isinstance(cell, Refuse) and cell.reason
        assert m.state == State(state) and m.log == []
        assert m.refusals[-1].reason == cell.reason and m.refusals[-1].tick == 107
    else:
        assert tr is not None and m.state == State(want)
        assert (tr.tick, tr.from_state, tr.to_state, tr.event, tr.cause) == \
            (107, State(state), State(want), Event(event), "test")
        assert m.log == [tr] and m.entered_tick == 107


def test_drives_allowed_only_in_ready_running_hold():
    allowed = {s: SafetyMachine(s).drives_allowed for s in State}
    assert {s.value for s, ok in allowed.items() if ok} == {"READY", "RUNNING", "HOLD"}


def test_never_from_safe_stop_straight_to_running():
    for event in Event:
        m = SafetyMachine(State.SAFE_STOP)
        m.handle(event, "x", 1)
        assert m.state in (State.SAFE_STOP, State.INIT_CHECK)


def test_a_session_logs_every_transition_with_its_cause():
    m = SafetyMachine()
    steps = [("link_up", "connected to 127.0.0.1:50001", 0),
             ("frames_ok", "5 valid frames, q inside soft limits", 5),
             ("start", "autostart", 5),
             ("stale_data", "no new state frame for 6 ms (limit 5 ms)", 900),
             ("start", "admin", 901),
             ("duty_zeroed", "ramp done", 904),
             ("reset", "admin reset", 2000),
             ("frames_ok", "checks passed", 2005)]
    for ev, cause, tick in steps:
        m.handle(ev, cause, tick)
    assert [(t.tick, t.from_state.value, t.to_state.value, t.event.value, t.cause)
            for t in m.log] == [
        (0, "BOOT", "INIT_CHECK", "link_up", "connected to 127.0.0.1:50001"),
        (5, "INIT_CHECK", "READY", "frames_ok", "5 valid frames, q inside soft limits"),
        (5, "READY", "RUNNING", "start", "autostart"),
        (900, "RUNNING", "ESTOP", "stale_data", "no new state frame for 6 ms (limit 5 ms)"),
        (904, "ESTOP", "SAFE_STOP", "duty_zeroed", "ramp done"),
        (2000, "SAFE_STOP", "INIT_CHECK", "reset", "admin reset"),
        (2005, "INIT_CHECK", "READY", "frames_ok", "checks passed")]
    assert [(r.tick, r.state.value, r.event.value) for r in m.refusals] == [(901, "ESTOP", "start")]
    assert m.state == State.READY and m.ticks_in_state(2010) == 5


def test_outcome_does_not_change_state_and_unknown_events_are_named():
    m = SafetyMachine(State.SAFE_STOP)
    assert isinstance(m.outcome("start"), Refuse)
    assert "reset" in m.outcome("start").reason
    assert m.state == State.SAFE_STOP
    with pytest.raises(ParameterError, match="unknown safety event 'halt'; expected one of"):
        m.handle("halt", "x", 0)


# ---------------------------------------------------------------- e-stop ramp
def test_ramp_reaches_zero_within_5_ms_at_1_khz():
    d0 = np.array([0.8, -0.5])
    assert estop_ramp_ticks(5.0, 1e-3) == 5
    duties = [estop_duty(d0, k, 5.0, 1e-3) for k in range(8)]
    assert_allclose(duties[0], 0.8 * d0)  # already lowered on the entry tick
    assert_allclose(duties[2], 0.4 * d0)
    first_zero = next(k for k, d in enumerate(duties) if not d.any())
    assert first_zero == 4 and first_zero * 1e-3 <= 5e-3
    assert all(not d.any() for d in duties[first_zero:])
    assert all(np.abs(duties[k + 1]).max() <= np.abs(duties[k]).max() for k in range(7))


def test_ramp_of_zero_is_immediate_and_above_5_ms_is_refused():
    assert not estop_duty(np.array([1.0]), 0, 0.0, 1e-3).any()
    assert not estop_duty(np.array([1.0]), 0, 0.5, 1e-3).any()  # shorter than one period
    assert estop_ramp_ticks(5.0, 10e-3) == 0  # 10 ms period: cut at once
    with pytest.raises(ParameterError, match=r"estop_ramp_ms = 6.0: expected 0 to 5 ms \(seed 002"):
        estop_ramp_ticks(6.0, 1e-3)


# ---------------------------------------------------------------- checks and messages
def test_stale_data_message():
    assert check_stale(5, 5, 1e-3) is None
    f = check_stale(12, 5, 1e-3)
    assert f.event == Event.STALE_DATA
    assert f.message == ("no new state frame for 12 ms (limit 5 ms): drives disabled, "
                         "state SAFE_STOP")


def test_stream_deficit_grows_by_what_a_slow_stream_lacks_and_a_burst_pays_it_back():
    # one frame per tick expected; a stream at rate r owes (1 - slack - r) per tick
    d = 0.0
    for k in range(100):
        d = stream_deficit(d, 1.0, 1 if k % 4 == 3 else 0)   # a quarter of the rate
    assert d == pytest.approx(100 * (1 - STREAM_SLACK) - 25)
    assert stream_deficit(d, 1.0, 1000) == 0.0                # the backlog arrives: paid
    d = 0.0
    for k in range(10_000):                                   # 10 % lost: never grows
        d = stream_deficit(d, 1.0, 0 if k % 10 == 0 else 1)
        assert d <= 1.0
    assert stream_deficit(0.0, 1.0, 1) == 0.0                 # on time: nothing owed


def test_stream_deficit_message():
    assert check_stream_deficit(5.0, 1e-3, 5, 1e-3) is None
    f = check_stream_deficit(6.5, 1e-3, 5, 1e-3)
    assert f.event == Event.STALE_DATA and f.value == pytest.approx(6.5)
    assert f.message == ("the state frames are falling behind the plant's rate: 6.5 frames "
                         "short, the newest data at least 6.5 ms old (limit 5 ms; a link slower "
                         "than the stream?): drives disabled, state SAFE_STOP")


QLIM = np.array([[-1.0, 1.0], [-2.0, 0.5]])


def test_soft_limits_name_joint_and_excess():
    assert check_soft_limits(np.array([0.97, -1.97]), QLIM, 0.02) is None
    f = check_soft_limits(np.array([0.0, 0.52]), QLIM, 0.05)
    assert f.event == Event.SOFT_LIMIT and f.joint == 1
    assert f.value == pytest.approx(0.52) and f.limit == pytest.approx(0.45)
    assert f.message == ("joint 2 at 0.5200 rad is 0.0700 rad beyond its upper soft limit "
                         "0.4500 rad (hard limit 0.5000 rad, margin 0.05 rad): drives disabled, "
                         "state SAFE_STOP")
    f = check_soft_limits(np.array([-0.99, -1.0]), QLIM, 0.02)  # joint 1, below
    assert f.joint == 0 and "lower soft limit -0.9800 rad" in f.message
    assert "0.0100 rad beyond" in f.message


def test_worst_violation_is_reported():
    f = check_soft_limits(np.array([1.5, 0.6]), QLIM, 0.0)  # 0.5 beyond vs 0.1 beyond
    assert f.joint == 0


def test_torque_assertion_message():
    limit = np.array([97.6, 186.4])
    assert check_torque(np.array([97.6, -186.4]), limit) is None
    f = check_torque(np.array([10.0, -212.4]), limit)
    assert f.event == Event.TORQUE_ASSERT and f.joint == 1 and f.value == -212.4
    assert f.message == ("torque command of joint 2 is -212.4 N m, beyond the assertion "
                         "|tau_cmd| <= 186.4 N m (check the gains and the reference): drives "
                         "disabled, state SAFE_STOP")


def test_non_finite_and_temperature_messages():
    assert check_finite(np.zeros(3), "q_rad") is None
    f = check_finite(np.array([0.0, np.inf, np.nan]), "q_rad")
    assert f.event == Event.NON_FINITE and f.joint == 1
    assert f.message.startswith("q_rad[1] (joint 2) is inf, expected a finite number: drives")
    assert check_temperature(np.array([80.0, 109.9]), 110.0) is None
    f = check_temperature(np.array([111.04, 90.0]), 110.0)
    assert f.event == Event.OVER_TEMPERATURE and f.joint == 0
    assert f.message == ("motor 1 winding estimate is 111.0 degC (limit 110 degC): drives "
                         "disabled, state SAFE_STOP")


def test_safety_params_from_config_and_validation():
    from hil_config.schema import SafetyConfig

    p = SafetyParams.from_config(SafetyConfig(), QLIM, [97.6, 186.4], 1e-3)
    assert p.stale_ticks == 5 and p.estop_ramp_ms == 0.0
    assert_allclose(p.torque_assert_nm, [97.6, 186.4])
    assert_allclose(p.soft_limits_rad, [[-0.98, 0.98], [-1.98, 0.48]])
    with pytest.raises(ParameterError, match="joint 1: limits .* leave no room inside a "
                                             "soft-limit margin of 1.5 rad"):
        SafetyParams.from_config(SafetyConfig(soft_limit_margin_rad=1.5), QLIM, [1.0, 1.0], 1e-3)
