"""The firmware's safety state machine, as one transition table, and its checks.

States (seed 002 section 2.2: an e-stop leads to a safe stop; a reset passes an
initialisation check and never jumps back to automatic operation):

    BOOT        no state frame yet; drives off
    INIT_CHECK  frames arriving; checks run (valid, finite, q inside soft limits, temperature
                normal); drives off
    READY       checks passed; drives on, holding
    RUNNING     following the reference trajectory; drives on
    HOLD        stopped on request or at the end of the trajectory; drives on, holding
    ESTOP       a fault or an e-stop request: the duty ramps to zero within
                ``estop_ramp_ms`` <= 5 ms (seed 002 section 6.3), then ``duty_zeroed``
    SAFE_STOP   drives disabled, latched; leaving it needs ``reset`` or a reconnect
                (``link_up``) and goes through INIT_CHECK, never straight to RUNNING

:data:`TABLE` gives, for every state and every :class:`Event`, one of three outcomes:

* a target state: the event is accepted and the machine moves (a :class:`Transition`,
  logged with its tick and cause);
* ``Ignore(reason)``: harmless here (a repeat, or a fault that is already being handled);
  nothing changes and nothing is reported;
* ``Refuse(reason)``: a request that cannot be honoured in this state (``start`` in
  SAFE_STOP, ``reset`` while running); nothing changes, the refusal is recorded with its
  reason so that the admin endpoint can say why.

Faults (``estop_request``, ``stale_data``, ``soft_limit``, ``torque_assert``, ``non_finite``,
``over_temperature``, ``byte_order``, ``protocol_error``, ``link_lost``, ``drives_off`` (only
where the drives should be on) and, in INIT_CHECK, ``init_failed``) lead every state where the
drives are or may soon be on to ESTOP; in ESTOP and
SAFE_STOP they are ignored (the duty is already going or gone to zero and the latch holds).
In BOOT, ``stale_data`` and ``link_lost`` are ignored: no frame has arrived and no link was
up, so there is nothing to be stale or to lose.

The checks are pure functions returning a :class:`Fault` (event, message, joint, value,
limit) or None; the messages say cause and action (STYLE.md section 6), e.g.
``"no new state frame for 12 ms (limit 5 ms): drives disabled, state SAFE_STOP"``.
Joints are numbered from 1 in messages, as in the seeds and the config overrides.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from hil_jit import jit
from hil_timing.stats import BoundedLog

from controller_target.hal import ParameterError, joint_array, set_frozen, whole_number
from controller_target.states import Event, State


FAULTS = frozenset({Event.ESTOP_REQUEST, Event.STALE_DATA, Event.SOFT_LIMIT,
                    Event.TORQUE_ASSERT, Event.NON_FINITE, Event.OVER_TEMPERATURE,
                    Event.BYTE_ORDER, Event.PROTOCOL_ERROR, Event.LINK_LOST,
                    Event.INIT_FAILED, Event.DRIVES_OFF})


@dataclass(frozen=True)
class Ignore:
    """Table cell: the event has no effect in this state, for ``reason``."""

    reason: str


@dataclass(frozen=True)
class Refuse:
    """Table cell: the request is refused in this state, for ``reason`` (said to the caller)."""

    reason: str


Cell = State | Ignore | Refuse

# ---------------------------------------------------------------- the transition table
S = State
_ALREADY = Ignore("already stopping or stopped: the first cause stands, the latch holds")
_IDLE = Ignore("nothing is moving")
_NOT_HERE = Ignore("only meaningful in another state")
_NO_LINK = Ignore("no link has been up yet")
_RESET_WHILE_OK = Refuse("there is no latched fault to reset; stop or e-stop first")
_RAMPING = Refuse("the e-stop ramp is in progress; wait for SAFE_STOP, then reset")
_FAULT = S.ESTOP

# Columns: BOOT, INIT_CHECK, READY, RUNNING, HOLD, ESTOP, SAFE_STOP (see _COLUMNS).
_ROWS: dict[Event, tuple[Cell, ...]] = {
    Event.FRAMES_OK: (_NOT_HERE, S.READY, _NOT_HERE, _NOT_HERE, _NOT_HERE, _NOT_HERE,
                      _NOT_HERE),
    Event.INIT_FAILED: (_NOT_HERE, _FAULT, _NOT_HERE, _NOT_HERE, _NOT_HERE, _NOT_HERE,
                        _NOT_HERE),
    Event.START: (Refuse("no state frame from the plant yet; wait for the link"),
                  Refuse("the initialisation checks have not passed yet"),
                  S.RUNNING, Ignore("already running"), S.RUNNING,
                  _RAMPING, Refuse("drives are disabled after a fault; send reset first "
                                   "(it passes INIT_CHECK again)")),
    Event.STOP: (_IDLE, _IDLE, S.HOLD, S.HOLD, Ignore("already holding"), _ALREADY, _ALREADY),
    Event.TRAJECTORY_DONE: (_IDLE, _IDLE, S.HOLD, S.HOLD, Ignore("already holding"),
                            _ALREADY, _ALREADY),
    Event.ESTOP_REQUEST: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.STALE_DATA: (_NO_LINK, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.SOFT_LIMIT: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.TORQUE_ASSERT: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.NON_FINITE: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.OVER_TEMPERATURE: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.BYTE_ORDER: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.PROTOCOL_ERROR: (_FAULT, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.LINK_LOST: (_NO_LINK, _FAULT, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.DRIVES_OFF: (_NOT_HERE, _NOT_HERE, _FAULT, _FAULT, _FAULT, _ALREADY, _ALREADY),
    Event.LINK_UP: (S.INIT_CHECK, Ignore("link already up"), Ignore("link already up"),
                    Ignore("link already up"), Ignore("link already up"), _RAMPING,
                    S.INIT_CHECK),
    Event.RESET: (Ignore("nothing to reset"), Ignore("already re-checking"), _RESET_WHILE_OK,
                  _RESET_WHILE_OK, _RESET_WHILE_OK, _RAMPING, S.INIT_CHECK),
    Event.DUTY_ZEROED: (_NOT_HERE, _NOT_HERE, _NOT_HERE, _NOT_HERE, _NOT_HERE, S.SAFE_STOP,
                        _NOT_HERE),
}
_COLUMNS = (S.BOOT, S.INIT_CHECK, S.READY, S.RUNNING, S.HOLD, S.ESTOP, S.SAFE_STOP)

#: ``TABLE[state][event]`` -> target State, Ignore or Refuse; complete over State x Event.
TABLE: dict[State, dict[Event, Cell]] = {
    state: {event: row[col] for event, row in _ROWS.items()} for col, state in enumerate(_COLUMNS)
}
if set(_COLUMNS) != set(State) or set(_ROWS) != set(Event) \
        or any(len(row) != len(_COLUMNS) for row in _ROWS.values()):  # pragma: no cover
    raise RuntimeError("safety.TABLE does not cover every state x event; fix _ROWS")

#: States in which the drives may carry current.
DRIVES_ON = frozenset({S.READY, S.RUNNING, S.HOLD})


# ---------------------------------------------------------------- the machine
@dataclass(frozen=True)
class Transition:
    """One accepted transition: at ``tick``, ``from_state`` -> ``to_state`` on ``event``."""

    tick: int
    from_state: State
    to_state: State
    event: Event
    cause: str


class Refusal(NamedTuple):
    """A refused request: at ``tick``, in ``state``, ``event`` was refused for ``reason``."""

    tick: int
    state: State
    event: Event
    reason: str
    cause: str


class SafetyMachine:
    """The state machine over :data:`TABLE`, with its log.

    ``handle(event, cause, tick)`` applies one event and returns the :class:`Transition`
    or None (ignored or refused; see :meth:`outcome` for why). ``log`` keeps every
    transition, ``refusals`` every refused request. ``entered_tick`` is the tick at which
    the current state was entered (the e-stop ramp counts from it).
    """

    def __init__(self, state: State = State.BOOT, tick: int = 0) -> None:
        self.state = State(state)
        self.entered_tick = int(tick)
        self.log = BoundedLog()        # transitions: the first and the newest kept
        self.refusals = BoundedLog()

    @property
    def drives_allowed(self) -> bool:
        """True only in READY, RUNNING and HOLD."""
        return self.state in DRIVES_ON

    def outcome(self, event: Event | str) -> Cell:
        """What ``event`` would do in the current state (the table cell), without doing it."""
        return TABLE[self.state][_event(event)]

    def handle(self, event: Event | str, cause: str, tick: int) -> Transition | None:
        """Apply ``event`` (with a human-readable ``cause``) at ``tick``."""
        ev = _event(event)
        cell = TABLE[self.state][ev]
        if isinstance(cell, Refuse):
            self.refusals.append(Refusal(int(tick), self.state, ev, cell.reason, cause))
            return None
        if isinstance(cell, Ignore):
            return None
        tr = Transition(int(tick), self.state, cell, ev, cause)
        self.state = cell
        self.entered_tick = int(tick)
        self.log.append(tr)
        return tr

    def ticks_in_state(self, tick: int) -> int:
        """Ticks since the current state was entered (0 on the entry tick)."""
        return int(tick) - self.entered_tick


def _event(event: Event | str) -> Event:
    try:
        return Event(event)
    except ValueError:
        raise ParameterError(f"unknown safety event {event!r}; expected one of "
                             + ", ".join(e.value for e in Event)) from None


# ---------------------------------------------------------------- e-stop ramp
MAX_ESTOP_RAMP_MS = 5.0  # seed 002 section 6.3: PWM cut within 5 ms


def estop_ramp_ticks(ramp_ms: float, period_s: float) -> int:
    """Whole ticks of the ramp, ``floor(ramp / period)`` (never longer than ``ramp_ms``)."""
    if not (math.isfinite(ramp_ms) and 0.0 <= ramp_ms <= MAX_ESTOP_RAMP_MS):
        raise ParameterError(f"estop_ramp_ms = {ramp_ms!r}: expected 0 to {MAX_ESTOP_RAMP_MS:g} "
                             "ms (seed 002 section 6.3: PWM cut within 5 ms)")
    if not (math.isfinite(period_s) and period_s > 0.0):
        raise ParameterError(f"period_s = {period_s!r}: expected a period > 0 s")
    return int(math.floor(ramp_ms * 1e-3 / period_s * (1.0 + 1e-9)))


def estop_duty(duty_at_entry: Any, ticks_since_entry: int, ramp_ms: float,
               period_s: float) -> np.ndarray:
    """The duty (n,) to output ``ticks_since_entry`` ticks after entering ESTOP.

    Linear ramp from ``duty_at_entry`` (the last duty sent before the fault) to zero:
    ``duty0 max(0, 1 - (k + 1) / K)`` with K = :func:`estop_ramp_ticks`, so the entry tick
    (k = 0) already lowers the duty and the output is exactly zero from k = K - 1, i.e.
    within ``(K - 1) period <= ramp_ms``. ``ramp_ms = 0`` (or shorter than a period): zero
    at once.
    """
    d0 = np.asarray(duty_at_entry, dtype=np.float64)
    k_ramp = estop_ramp_ticks(ramp_ms, period_s)
    if k_ramp == 0:
        return np.zeros_like(d0)
    return d0 * max(0.0, 1.0 - (int(ticks_since_entry) + 1) / k_ramp)


# ---------------------------------------------------------------- checks
_ACTION = "drives disabled, state SAFE_STOP"


class Fault(NamedTuple):
    """A failed check: the event to feed the machine, the message (cause and action), the
    joint (0-based index, None if not per joint), the offending value and the limit."""

    event: Event
    message: str
    joint: int | None
    value: float
    limit: float


@dataclass(frozen=True, eq=False)
class SafetyParams:
    """Limits of the checks.

    stale_ticks: ticks without a new state frame allowed (>= 1); qlim_rad: hard joint limits
    (n, 2) rows (min, max); soft_limit_margin_rad: soft limits sit this far inside (>= 0);
    torque_assert_nm: |law output| limit (n,) (> 0); temp_limit_c: over-temperature trip;
    estop_ramp_ms: 0 to 5; period_s: control period.
    """

    stale_ticks: int
    qlim_rad: np.ndarray
    soft_limit_margin_rad: float
    torque_assert_nm: np.ndarray
    temp_limit_c: float
    estop_ramp_ms: float
    period_s: float

    def __post_init__(self) -> None:
        stale = whole_number(self.stale_ticks, "stale_ticks", 1, "ticks")
        qlim = np.array(self.qlim_rad, dtype=np.float64)
        if qlim.ndim != 2 or qlim.shape[1] != 2 or not np.isfinite(qlim).all():
            raise ParameterError(f"qlim_rad must be a finite (n, 2) array of [min, max] rows, "
                                 f"got shape {qlim.shape}")
        m = float(self.soft_limit_margin_rad)
        if not (math.isfinite(m) and m >= 0.0):
            raise ParameterError(f"soft_limit_margin_rad = {m!r}: expected a margin >= 0 rad")
        narrow = qlim[:, 1] - qlim[:, 0] <= 2.0 * m
        if narrow.any():
            j = int(np.argmax(narrow))
            raise ParameterError(f"joint {j + 1}: limits {qlim[j].tolist()} rad leave no room "
                                 f"inside a soft-limit margin of {m:g} rad; lower "
                                 "controller.safety.soft_limit_margin_rad")
        tau = joint_array(self.torque_assert_nm, qlim.shape[0], "torque_assert_nm", "N m",
                          min_value=0.0, strict=True)
        estop_ramp_ticks(self.estop_ramp_ms, self.period_s)  # validates both
        set_frozen(self, stale_ticks=stale, qlim_rad=qlim,
                   soft_limit_margin_rad=m, torque_assert_nm=tau)

    @classmethod
    def from_config(cls, safety: Any, qlim_rad: Any, peak_torque_nm: Any,
                    period_s: float) -> "SafetyParams":
        """From ``[controller.safety]``, the robot's joint limits, the drive peak torque
        (the default of ``torque_assert_nm``) and the control period."""
        from hil_config.schema import joint_vector

        qlim = np.asarray(qlim_rad, dtype=np.float64)
        tau = joint_vector(safety.torque_assert_nm, qlim.shape[0],
                           "controller.safety.torque_assert_nm",
                           np.asarray(peak_torque_nm, dtype=np.float64).tolist())
        return cls(stale_ticks=safety.stale_ticks, qlim_rad=qlim,
                   soft_limit_margin_rad=safety.soft_limit_margin_rad,
                   torque_assert_nm=np.array(tau), temp_limit_c=safety.temp_limit_c,
                   estop_ramp_ms=safety.estop_ramp_ms, period_s=period_s)

    @property
    def soft_limits_rad(self) -> np.ndarray:
        """(n, 2) [min + margin, max - margin] [rad]."""
        m = self.soft_limit_margin_rad
        return self.qlim_rad + np.array([m, -m])


@jit
def within(q, lo, hi) -> bool:
    """``(q >= lo).all() and (q <= hi).all()`` (a NaN is outside)."""
    for j in range(q.shape[0]):
        if not (q[j] >= lo[j] and q[j] <= hi[j]):
            return False
    return True


@jit
def torque_within(tau, limit) -> bool:
    """``(|tau| <= limit).all()`` (a NaN is beyond)."""
    for j in range(tau.shape[0]):
        if not abs(tau[j]) <= limit[j]:
            return False
    return True


@jit
def below(t, limit: float) -> bool:
    """``t.max() < limit`` (a NaN is not below)."""
    for j in range(t.shape[0]):
        if not t[j] < limit:
            return False
    return True


def check_stale(ticks_since_frame: int, stale_ticks: int, period_s: float) -> Fault | None:
    """``stale_data`` if more than ``stale_ticks`` ticks have passed without a new frame."""
    if ticks_since_frame <= stale_ticks:
        return None
    age_ms, limit_ms = ticks_since_frame * period_s * 1e3, stale_ticks * period_s * 1e3
    return Fault(Event.STALE_DATA, f"no new state frame for {age_ms:.3g} ms (limit "
                 f"{limit_ms:.3g} ms): {_ACTION}", None, age_ms, limit_ms)


STREAM_SLACK = 0.1   # of the plant's frame rate: a stream up to this much slower is let be


def stream_deficit(deficit: float, expected: float, arrived: int) -> float:
    """The frames the stream is behind the plant's rate, after one tick (realtime).

    ``expected``: frames the plant sends per tick (``plant.state_rate_hz x period``);
    ``arrived``: frames received since the last tick, the superseded ones included (framed
    wire: the frames the seq says were sent, so that a dropped frame does not count as a
    late one). Each tick adds what should have come, less ``STREAM_SLACK`` of it, and takes
    off what came; never below 0 (a burst after a late frame pays the wait back). The
    slack: the plant skips frames after a stall of its own, and the raw wire cannot tell a
    dropped frame from a late one; neither may add up over an hour. A stream that falls
    behind, frames that keep coming but ever older (a link slower than the stream, a proxy
    queueing them), grows it by what it lacks every tick, where the gap between frames
    (:func:`check_stale`) can stay under the limit for ever: frames 4.8 ms apart at 10 kB/s
    never leave 5 ticks without one while their age grows by 0.8 s every second."""
    return max(0.0, deficit + expected * (1.0 - STREAM_SLACK) - arrived)


def check_stream_deficit(deficit_frames: float, frame_period_s: float, stale_ticks: int,
                         period_s: float) -> Fault | None:
    """``stale_data`` if the stream is behind by more than ``stale_ticks`` periods' worth of
    frames: its newest data is at least that much older than it should be."""
    behind_ms, limit_ms = deficit_frames * frame_period_s * 1e3, stale_ticks * period_s * 1e3
    if not behind_ms > limit_ms:
        return None
    return Fault(Event.STALE_DATA, f"the state frames are falling behind the plant's rate: "
                 f"{deficit_frames:.3g} frames short, the newest data at least {behind_ms:.3g} ms "
                 f"old (limit {limit_ms:.3g} ms; a link slower than the stream?): {_ACTION}",
                 None, behind_ms, limit_ms)


def check_soft_limits(q_rad: np.ndarray, qlim_rad: np.ndarray,
                      margin_rad: float) -> Fault | None:
    """``soft_limit`` naming the joint furthest outside [qmin + margin, qmax - margin].

    ``Fault.value`` is q, ``Fault.limit`` the soft limit crossed; the message says by how much.
    """
    q = np.asarray(q_rad, dtype=np.float64)
    lo = qlim_rad[:, 0] + margin_rad
    hi = qlim_rad[:, 1] - margin_rad
    if within(q, lo, hi):  # the common case, without building a message
        return None
    excess = np.maximum(lo - q, q - hi)
    j = int(np.argmax(excess))
    if not excess[j] > 0.0:
        return None
    below = q[j] < lo[j]
    soft, hard = (lo[j], qlim_rad[j, 0]) if below else (hi[j], qlim_rad[j, 1])
    side = "lower" if below else "upper"
    return Fault(Event.SOFT_LIMIT,
                 f"joint {j + 1} at {q[j]:.4f} rad is {excess[j]:.4f} rad beyond its {side} soft "
                 f"limit {soft:.4f} rad (hard limit {hard:.4f} rad, margin {margin_rad:g} rad): "
                 f"{_ACTION}", j, float(q[j]), float(soft))


def check_torque(tau_unsat_nm: np.ndarray, torque_assert_nm: np.ndarray) -> Fault | None:
    """``torque_assert`` naming the joint whose |law output| most exceeds its limit (the
    seed's assertion on |tau_cmd|, checked on the unsaturated output)."""
    tau = np.asarray(tau_unsat_nm, dtype=np.float64)
    if torque_within(tau, torque_assert_nm):
        return None
    ratio = np.abs(tau) / torque_assert_nm
    j = int(np.argmax(ratio))
    if not ratio[j] > 1.0:
        return None
    return Fault(Event.TORQUE_ASSERT,
                 f"torque command of joint {j + 1} is {tau[j]:.1f} N m, beyond the assertion "
                 f"|tau_cmd| <= {torque_assert_nm[j]:.1f} N m (check the gains and the "
                 f"reference): {_ACTION}", j, float(tau[j]), float(torque_assert_nm[j]))


def check_finite(values: np.ndarray, name: str) -> Fault | None:
    """``non_finite`` naming the first NaN/inf entry of ``values`` (called ``name``)."""
    v = np.asarray(values, dtype=np.float64)
    bad = ~np.isfinite(v)
    if not bad.any():
        return None
    j = int(np.argmax(bad))
    return Fault(Event.NON_FINITE, f"{name}[{j}] (joint {j + 1}) is {float(v[j])!r}, expected a "
                 f"finite number: {_ACTION}", j, float(v[j]), math.inf)


def check_temperature(temp_c: np.ndarray, temp_limit_c: float) -> Fault | None:
    """``over_temperature`` naming the hottest winding at or above ``temp_limit_c``."""
    t = np.asarray(temp_c, dtype=np.float64)
    if below(t, float(temp_limit_c)):
        return None
    j = int(np.argmax(t))
    if not t[j] >= temp_limit_c:
        return None
    return Fault(Event.OVER_TEMPERATURE, f"motor {j + 1} winding estimate is {t[j]:.1f} degC "
                 f"(limit {temp_limit_c:g} degC): {_ACTION}", j, float(t[j]), float(temp_limit_c))


__all__ = ["DRIVES_ON", "FAULTS", "Cell", "Event", "Fault", "Ignore", "MAX_ESTOP_RAMP_MS",
           "Refusal", "Refuse", "SafetyMachine", "SafetyParams", "State", "TABLE", "Transition",
           "STREAM_SLACK", "below", "check_finite", "check_soft_limits", "check_stale",
           "check_stream_deficit", "check_temperature", "check_torque", "estop_duty",
           "estop_ramp_ticks", "stream_deficit", "torque_within", "within"]
