"""The firmware core: one control tick as a pure function of its inputs (no socket, no clock).

Per tick ``k`` (period T), given the newest state frame (or None):

    counts   = encoder(q_frame)                 32-bit motor-side counters (hal/encoder.py)
    q, qd    = decode(counts), filtered diff    (hal/velocity.py)
    safety   : stale data, soft limits, temperature, link events -> state machine (safety.py)
    q_ref... = reference(t)                     RUNNING: the scenario's plan; READY/HOLD: hold
    q_fb     = Smith(q, qd, tau_sent)           when enabled (control/smith.py)
    tau      = law(q_fb, qd_fb, q_ref, qd_ref) + g_nom(q_fb) + feed-forward
    assert |tau| <= torque_assert               else ESTOP (seed 002 section 6)
    tau_sat  = saturate(tau, torque_limit x thermal derating)
    duty     = pwm(tau_sat)                     quantised to the timer (hal/pwm.py)

ESTOP ramps the duty to zero within ``estop_ramp_ms`` (<= 5 ms), then SAFE_STOP; the
drives are enabled only in READY, RUNNING and HOLD. The TCP shell (executive.py) calls
:meth:`Firmware.tick`; sweeps and ``hil replay --check`` call it in-process with the same
frames and get the same duties, bit for bit.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from hil_config.schema import Config, ConfigError, joint_vector
from hil_jit.numpy_loops import tanh_loop
from hil_timing.stats import BoundedLog
from hil_timing.ticks import nearest_ticks
from robot_model import RobotModel

from controller_target import kernels as K
from controller_target.control.feedforward import COULOMB_FF_THRESHOLD_RAD_S, rne_nominal
from controller_target.control.friction import FrictionCompParams, _velocity_into
from controller_target.hal import ParameterError
from controller_target.control.pid import PidParams, pid_init, pid_step
from controller_target.control.smith import (AUTO_DELAY_FACTOR, NominalDynamics, SmithParams, SmithPredictor,
                            fractional_ticks)
from controller_target.estimation.velocity_observers import ObserverParams, VelocityObserver
from controller_target.gains import default_gains
from controller_target.hal.encoder import EncoderParams, EncoderReader, counter_value
from controller_target.hal.pwm import PwmParams, torque_to_duty
from controller_target.hal.velocity import VelocityParams
from controller_target.admin_requests import Request, RequestError, parse_request
from controller_target.driver import transport_ticks
from controller_target.metrics import TrackingAccumulator
from controller_target.reference import CartesianTarget, ReferencePlan
from controller_target.scheduler import RateTable
from controller_target.safety import (DRIVES_ON, Event, SafetyMachine, SafetyParams, State, check_soft_limits,
                     check_stale, check_stream_deficit, check_temperature, check_torque,
                     estop_duty, estop_ramp_ticks, stream_deficit)
from controller_target.thermal import ThermalEstimateParams, decay_factor, thermal_init

log = logging.getLogger("controller")

INIT_FRAMES = 3           # valid frames INIT_CHECK wants before READY
AUTO_RTT_FRAMES = 20      # round trips whose median sets the 'auto' Smith delay
# a release that skipped ticks (realtime: the loop was late by a period or more): the frame
# it takes may have waited in the socket since before the stall, so the velocity estimate
# is held at that sample and at the next (whose difference would span it); see _sense
VEL_HOLD_SAMPLES = 2
# the states the tick tests, as module constants (an Enum member lookup costs ~80 ns)
_NO_LOOP = np.zeros(0, dtype=np.int64)   # law_dynamics: the caller computes the tanh
_BOOT, _INIT_CHECK, _RUNNING, _HOLD, _ESTOP = (State.BOOT, State.INIT_CHECK, State.RUNNING,
                                               State.HOLD, State.ESTOP)
LINK_EVENTS = {"link_lost": Event.LINK_LOST, "stale": Event.STALE_DATA,
               "stalled": Event.LINK_LOST, "refused": Event.LINK_LOST,
               "byte_order": Event.BYTE_ORDER, "non_finite": Event.NON_FINITE}


class _Series:
    """Growable (N, m) float64 table for the per-tick tracking record."""

    def __init__(self, m: int) -> None:
        self.a = np.empty((4096, m))
        self.len = 0

    def append(self, t: float, a: np.ndarray, b: np.ndarray) -> None:
        """One row ``(t, a, b)``."""
        if self.len == self.a.shape[0]:
            self.a = np.concatenate((self.a, np.empty_like(self.a)))
        K.put_row(self.a, self.len, t, a, b)
        self.len += 1

    @property
    def data(self) -> np.ndarray:
        return self.a[:self.len]


class _KernelRow:
    """A per-joint gain vector of the firmware, kept in the kernels' parameter row ``row``
    too (set whole: ``fw.kp = vec``); ``flag``: an attribute set to ``vec.any()``."""

    def __init__(self, row: int, flag: str | None = None) -> None:
        self.row, self.flag = row, flag

    def __set_name__(self, owner, name: str) -> None:
        self.attr = "_" + name

    def __get__(self, fw, owner=None):
        return self if fw is None else getattr(fw, self.attr)

    def __set__(self, fw, vec: np.ndarray) -> None:
        setattr(fw, self.attr, vec)
        fw.p[self.row] = vec
        if self.flag is not None:
            setattr(fw, self.flag, bool(vec.any()))


class TickOutput:
    """Everything one :meth:`Firmware.tick` decided, in one value (as Gymnasium's ``step``
    returns its observation, reward and info): what the drives get (``duty``, ``enable``)
    and the telemetry the recorder, the trace, the executive and the reports read (they
    never read the firmware's attributes).

    ``k``, ``t_s``, ``frame``: the tick, its time and the state frame it was given (after
    the delay lines; None for none). ``state``, ``ticks_in_state``: the safety state after
    the tick. ``counts``, ``q``, ``qd``: the encoder counters and the decoded position and
    velocity; ``q_ref``, ``qd_ref``: the reference; ``tau_cmd``: the law's torque; ``q_fb``:
    the feedback the law used (the Smith predictor's, when on). ``stale_ticks``: ticks
    without fresh data so far; ``sampled``: the tracking metrics took a sample this tick;
    ``done``: the scenario has finished and the arm holds. ``events``: ``(kind, text)`` of
    what the firmware announced during the tick (transitions; usually ``()``);
    ``refusals_total`` and ``refusals``: the safety machine's refusals so far and those made
    since the previous tick's output (usually ``()``).

    The arrays are fresh each tick (the ones a tick did not recompute are the previous
    tick's, e.g. ``q`` without a new frame) and the firmware never writes into them after
    the tick that made them: valid as they are after the next tick too (the driver's delay
    line and the recorder's queue keep them); copy before changing one. Iterating gives
    ``(duty, enable)``, so ``duty, enable = fw.tick(...)`` keeps working.
    """

    __slots__ = ("k", "t_s", "frame", "duty", "enable", "state", "ticks_in_state", "counts",
                 "q", "qd", "q_ref", "qd_ref", "tau_cmd", "q_fb", "stale_ticks", "sampled",
                 "done", "events", "refusals_total", "refusals")

    def __iter__(self):
        return iter((self.duty, self.enable))


class Firmware:
    """The controller as it would run on the MCU. ``model`` is the NOMINAL robot.

    The tick's arithmetic runs on the compiled kernels (kernels.py) over ``w`` (the state
    carried between ticks and the intermediates), ``p`` (per-joint parameters; the gains
    ``kp``, ``kd``, ``kf`` are written there when set) and ``s`` (the law's constants).
    ``temp_c`` and ``tau_sent`` are rows of ``w``, updated in place every tick: copy one to
    keep its value (``snapshot`` does). What a tick hands out (TickOutput) is fresh.
    """

    def __init__(self, cfg: Config, model: RobotModel, *, keep_history: bool = False) -> None:
        c = cfg.controller
        self.cfg = cfg
        self.model = model
        self.n = n = model.n
        self.T = c.period_s
        self.rates = RateTable(c.rates, self.T)          # multi-rate tasks (scheduler.py)
        self.T_pos = self.rates["position"].period_s     # the control law's own period
        self._tasks = (self.rates["trajectory"], self.rates["position"])
        self._clock = time.perf_counter                  # task accounting only
        d = model.drive
        self.enc = EncoderParams.from_config(c.encoder, d)
        self._offset = self.enc.offset_counts.copy()   # writable, for the kernels (as _tp)
        self.reader = EncoderReader(self.enc)
        self.vel_p = VelocityParams.from_config(c.velocity)
        self.pwm = PwmParams.from_config(c.pwm, cfg.plant.actuator, d)
        # the compiled tick's arrays (kernels.py): w the state carried between ticks and
        # the intermediates, p the per-joint parameters, s the law's constants
        K.compile_kernels()
        self.w = np.zeros((K.ROWS, n))
        self.p = np.zeros((K.PARAM_ROWS, n))
        self.s = np.zeros(K.CONSTANTS)
        kp0, kd0 = default_gains(model)
        self.kp = np.array(joint_vector(c.kp, n, "controller.kp", kp0))
        self.kd = np.array(joint_vector(c.kd, n, "controller.kd", kd0))
        self.ki = np.array(joint_vector(c.ki, n, "controller.ki"))
        self.kf = np.array(joint_vector(c.friction_comp_kf, n, "controller.friction_comp_kf"))
        self.friction_p = FrictionCompParams.from_config(c.friction, d) \
            if c.friction.compensation == "nominal" else None
        self.torque_limit = np.array(joint_vector(c.torque_limit_nm, n, "controller.torque_limit_nm"))
        self.law = c.law
        self.anti_windup = c.anti_windup
        self.pid = PidParams(self.kp, self.ki, self.kd, anti_windup=c.anti_windup) if c.law == "pid" else None
        self.safety_p = SafetyParams.from_config(c.safety, model.qlim_rad, self.pwm.peak_torque_nm, self.T)
        self.thermal_p = ThermalEstimateParams.from_config(cfg.plant.thermal, c.safety, d)
        self._fill_kernel_arrays()
        dl = c.delays
        self.loop_delay_s = 2 * cfg.link.delay_ms * 1e-3 + (dl.sensor_us + dl.compute_us + dl.actuation_us) * 1e-6
        self._dyn = NominalDynamics.from_model(model, cfg.plant.coulomb_smoothing_rad_s)
        # the law's Pinocchio terms inside its kernel (kernels.law_dynamics), through the
        # shim (hil_jit.pinocchio) on the nominal model; None: through the bindings
        self._dynk = None if self._dyn.shim is None else self._dyn.shim.table
        # and the friction compensation's velocity and numpy's tanh (hil_jit.numpy_loops)
        tanh = tanh_loop(n) if self._dynk is not None and self.friction_p is not None else None
        self._tanh_loop = tanh   # (owns what the table points to)
        self._tanhk = _NO_LOOP if tanh is None else tanh.table
        fp = self.friction_p
        self._error_gain = fp.error_gain_per_s if fp is not None else 0.0
        self._smoothing = fp.smoothing_rad_s if fp is not None else 1.0
        # tracking metrics as running sums (bounded, whatever the run length); the whole
        # per-tick series only when asked for (tests, offline analysis)
        self.tracking = TrackingAccumulator(n, self.T)
        self.record = _Series(1 + 2 * n) if keep_history else None  # t, q_ref, q (drives on)
        self._set_smith(SmithParams.from_config(c.smith, self.T_pos, self.loop_delay_s,
                                                substeps=c.smith.substeps,
                                                drift_gain=c.smith.drift_gain))
        self.observer = None if c.velocity.observer == "difference" else VelocityObserver(
            self._dyn, ObserverParams.from_config(c.velocity), self.enc.resolution_rad)
        self._rtt_s: list[float] | None = None   # realtime framed 'auto': round trips measured
        self._smith_auto_notes(cfg)
        estop_ramp_ticks(c.safety.estop_ramp_ms, self.T)  # validates the ramp (<= 5 ms)
        sc = cfg.scenario
        self.waypoints = []
        for i, w in enumerate(sc.waypoints):
            try:
                if isinstance(w, dict):
                    # {line = POSE}: a Cartesian straight line to POSE's tool frame (ctraj + IK)
                    self.waypoints.append(CartesianTarget(model.fkine(model.pose(w["line"]))))
                else:
                    self.waypoints.append(model.pose(w))
            except ValueError as exc:
                raise ConfigError(f"scenario.waypoints[{i + 1}] = {w!r}: {exc}") from None
        for key in ("move_s", "hold_s"):
            v = getattr(sc, key)
            if isinstance(v, tuple) and len(v) not in (1, len(self.waypoints)):
                raise ConfigError(f"scenario.{key} has {len(v)} values for {len(self.waypoints)} "
                                  "waypoints: give one value or one per waypoint")
        self.move_s, self.hold_s = sc.move_s, sc.hold_s
        self.sm = SafetyMachine()
        self.events = BoundedLog()            # transitions (report); first and newest kept
        self.gain_changes = BoundedLog()
        self.on_event = None                  # optional callback(kind, text, tick, t_s, data)
        self._tick_events: list | None = None  # (kind, text) announced during the tick
        self._refusals_out = 0                # refusals total at the previous TickOutput
        self.stale_ticks = 0
        self._pending_link_up: str | None = None
        self.framed = cfg.link.wire == "framed"
        # commands take up to the loop delay to show in the frames, plus the stale budget
        self._drives_off_limit = self.safety_p.stale_ticks + 2 + 2 * transport_ticks(cfg)
        # the stream's rate check (realtime): frames per tick, and the deficit that trips
        self._frame_period_s = 1.0 / cfg.plant.state_rate_hz
        self._frames_per_tick = self.T / self._frame_period_s
        self._behind_limit = self.safety_p.stale_ticks * self.T / self._frame_period_s
        self._tau_visible = 3.0 * float(self.pwm.torque_resolution_nm.max())
        self.reset_state()

    def _fill_kernel_arrays(self) -> None:
        p, s, w = self.p, self.s, self.w
        c = self.cfg.controller
        p[K.CPR], p[K.OFF_F] = self.enc.counts_per_rad, self.enc._off_f
        p[K.TORQUE_LIMIT] = self.torque_limit
        sp = self.safety_p
        p[K.ASSERT] = sp.torque_assert_nm
        p[K.SOFT_LO] = sp.qlim_rad[:, 0] + sp.soft_limit_margin_rad   # as check_soft_limits
        p[K.SOFT_HI] = sp.qlim_rad[:, 1] - sp.soft_limit_margin_rad
        p[K.INV_PEAK], p[K.I_PEAK] = self.pwm._inv_peak, self.pwm.peak_current_a
        p[K.PEAK] = self.pwm.peak_torque_nm
        th = self.thermal_p
        p[K.HEAT], p[K.DECAY] = th._heat, decay_factor(th, self.T)
        s[K.KF_THRESHOLD] = COULOMB_FF_THRESHOLD_RAD_S
        s[K.TEMP_WARN], s[K.TEMP_LIMIT], s[K.AMBIENT] = th.temp_warn_c, th.temp_limit_c, th.ambient_c
        s[K.COUNTS], s[K.DEADBAND] = self.pwm.counts_per_period, self.pwm.deadband
        mode = (K.GRAVITY if c.gravity_comp else 0) | (K.PD if self.pid is None else 0)
        fp = self.friction_p
        if fp is not None:
            mode |= K.FRICTION
            p[K.VISCOUS], p[K.TC_POS], p[K.TC_NEG] = (fp.viscous_nms_rad, fp.coulomb_nm[:, 0],
                                                      fp.coulomb_nm[:, 1])
            # writable copies: numba types a read-only array argument in Python, ~0.45 us
            # per argument per call (its C fast path takes writable arrays only)
            self._tp, self._gp = fp.temp_points_c.copy(), fp.gain_points.copy()
        else:
            self._tp = self._gp = np.zeros(1)
        self._mode = mode
        self._ct = c.computed_torque_ff
        # rows the tick passes to Pinocchio and numpy (views made once)
        self._zero, self._vc, self._u, self._th = w[K.ZERO], w[K.VC], w[K.U], w[K.TH]
        self._tau_unsat, self._qdd, self._ff, self._limit = (w[K.TAU_UNSAT], w[K.QDD_REF],
                                                             w[K.FF], w[K.LIMIT])
        self.tau_sent = w[K.TAU_SENT]   # the torque the drives apply (updated each tick)

    # the gains live in the kernels' parameter rows too (admin 'set' swaps whole vectors)
    kp = _KernelRow(K.KP)
    kd = _KernelRow(K.KD)
    kf = _KernelRow(K.KF, flag="_kf_on")

    @property
    def temp_c(self) -> np.ndarray:
        """The winding temperature estimate [degC] (n,): the kernels' row, updated in place
        each tick (copy to keep a value)."""
        return self.w[K.TEMP]

    @temp_c.setter
    def temp_c(self, v) -> None:
        self.w[K.TEMP] = v

    # ------------------------------------------------------------------ state
    def reset_state(self) -> None:
        n = self.n
        self.reader.reset()
        self._vel_on = False                 # the velocity filter has a first sample
        self._vel_hold = 0                   # samples whose velocity is held (a late release)
        self.velocity_holds = 0              # late releases that held it (the report's timing)
        self._alphas: dict[float, float] = {}  # the velocity filter's alpha by sample interval
        self.t_sample = 0.0
        self.q = np.zeros(n)
        self.qd = np.zeros(n)
        self.have_q = False
        self.ticks_since_frame = 0
        self.stream_behind = 0.0             # frames the stream is behind the plant's rate
        self.drives_off_ticks = 0
        self.init_frames = 0
        self.temp_c = thermal_init(self.thermal_p)
        self.integral = pid_init(n)
        self.duty = np.zeros(n)
        self.tau_cmd = np.zeros(n)
        self.tau_sent[:] = 0.0
        self.q_ref = np.zeros(n)
        self.qd_ref = np.zeros(n)
        self.q_hold: np.ndarray | None = None
        self.plan: ReferencePlan | None = None
        self.plan_t0 = 0.0
        self.plan_done = False
        self.started_once = False
        self.duty_at_estop = np.zeros(n)
        self.q_fb = np.zeros(n)
        self.counts = np.zeros(n, dtype=np.int64)
        self.tick_k = 0
        self.t_s = 0.0
        self._t_control: float | None = None
        self._traj: tuple | None = None      # (t_s, q_ref, qd_ref, qdd_ref, jerk) of the task loop
        self._driving = False

    def _set_smith(self, params: SmithParams) -> None:
        self.smith_p = params
        self.smith = SmithPredictor(self._dyn, params) if params.delay_ticks > 0 else None
        self.tracking.lag_ticks = nearest_ticks(params.delay_ticks)  # 2.5 -> 3, halves up
        if self.cfg.controller.smith.enabled and params.delay_ticks < 0.5:
            log.warning("Smith predictor: the modelled delay is %.3g tick(s) (%.3g us), under "
                        "half a control period: it is modelled as a fraction of a tick and "
                        "changes the feedback very little (delays below a tick cost little "
                        "phase); set link.delay_ms or controller.smith.delay_s for a longer one",
                        params.delay_ticks, params.delay_ticks * self.T_pos * 1e6)

    def _smith_auto_notes(self, cfg: Config) -> None:
        """``delay_s = 'auto'``: 1.2 x the MEASURED round trip where the wire lets the firmware
        measure it (realtime, framed: the state frame's ack names the last command the plant
        applied), else 1.2 x the configured loop delay (lockstep: time is simulated, the
        configured delay is the delay; raw wire: no sequence numbers, said once)."""
        sm = cfg.controller.smith
        if not (sm.enabled and sm.delay_s == "auto") or cfg.link.mode != "realtime":
            return
        if cfg.link.wire == "framed":
            self._rtt_s = []
        else:
            log.warning("Smith predictor delay 'auto' on the raw wire: it has no sequence "
                        "numbers to measure the round trip with, so the predictor models 1.2 x "
                        "the configured loop delay (%.3g ms); use link.wire = 'framed' to "
                        "measure it", self.loop_delay_s * 1e3)

    def observe_round_trip(self, rtt_s: float) -> None:
        """A measured loop delay [s] (command computed -> its state frame back), from the
        executive. 'auto' takes the median of the first :data:`AUTO_RTT_FRAMES` as the delay."""
        if self._rtt_s is None or not math.isfinite(rtt_s) or rtt_s <= 0:
            return
        self._rtt_s.append(rtt_s)
        if len(self._rtt_s) < AUTO_RTT_FRAMES:
            return
        median = float(np.median(self._rtt_s))
        self._rtt_s = None
        sp = self.smith_p
        self._set_smith(SmithParams(fractional_ticks(AUTO_DELAY_FACTOR * median, self.T_pos), self.T_pos,
                                    sp.substeps, sp.drift_gain))
        text = (f"Smith predictor delay 'auto': measured round trip {median * 1e3:.3g} ms "
                f"(median of {AUTO_RTT_FRAMES} frames) -> models {self.smith_p.delay_ticks:.3g} "
                "ticks (x 1.2)")
        log.info(text)
        self._emit("smith", text)

    @property
    def state(self) -> State:
        return self.sm.state

    def scenario_done(self) -> bool:
        return self.plan_done and self.sm.state is State.HOLD

    # ------------------------------------------------------------------ events
    def _emit(self, kind: str, text: str, data: dict | None = None) -> None:
        """An event: into this tick's TickOutput (inside a tick) and to ``on_event`` (kind,
        text, tick, t_s, data: the structured entry of a transition, gain change or
        refusal), which sees the events between ticks too (admin requests, link events)."""
        if self._tick_events is not None:
            self._tick_events.append((kind, text))
        if self.on_event is not None:
            self.on_event(kind, text, self.tick_k, self.t_s, data)

    def handle(self, event: Event, cause: str, value: float | None = None) -> bool:
        """Feed the safety machine; log and record what happened. True if it moved.

        ``value`` is the measured figure behind a fault (e.g. the age of the newest state
        frame in ms for ``stale_data``), kept in the report for the fault matrix."""
        before = len(self.sm.refusals)
        tr = self.sm.handle(event, cause, self.tick_k)
        if tr is not None:
            entry = {"tick": tr.tick, "t_s": round(self.t_s, 6), "from": tr.from_state.value,
                     "state": tr.to_state.value, "event": tr.event.value, "cause": cause}
            if value is not None:
                entry["value"] = round(float(value), 6)
            self.events.append(entry)
            log.info("state %s -> %s (%s): %s", tr.from_state.value, tr.to_state.value,
                     tr.event.value, cause)
            self._emit("state", f"{tr.from_state.value} -> {tr.to_state.value} "
                                f"({tr.event.value}): {cause}", entry)
            self._entered(tr.to_state)
            return True
        if len(self.sm.refusals) > before:
            r = self.sm.refusals[-1]
            log.info("refused %s in %s: %s", r.event.value, r.state.value, r.reason)
            self._emit("refusal", f"refused {r.event.value} in {r.state.value}: {r.reason}",
                       {"tick": r.tick, "state": r.state.value, "event": r.event.value,
                        "reason": r.reason})
        return False

    def _entered(self, state: State) -> None:
        if state is State.SAFE_STOP and self._pending_link_up is not None:
            cause, self._pending_link_up = self._pending_link_up, None
            self.link_event("link_up", cause)
        elif state is State.ESTOP:
            self.duty_at_estop = self.duty.copy()
        elif state is State.INIT_CHECK:
            self.init_frames = 0
            self.ticks_since_frame = 0
        elif state is State.READY:
            # the stream's rate counts from here: a plant's stream starts at its own pace
            # (3 frames in 7-8 ms under load), which INIT_CHECK's frame count already judges
            self.stream_behind = 0.0
            self.q_hold = self.q.copy()
            self.integral = pid_init(self.n)
            self._t_control = None
            if self.smith is not None:
                self.smith.reset()
        elif state is State.HOLD:
            self.q_hold = self.q_ref.copy()
        elif state is State.RUNNING:
            try:
                self._plan_from_here()
            except ParameterError as exc:  # e.g. a Cartesian line through a singularity
                self.plan = None
                self.plan_done = True
                self.handle(Event.STOP, f"trajectory refused: {exc}")

    def _trajectory_task(self, t_s: float) -> None:
        """The task / trajectory loop: sample the plan (RUNNING only)."""
        if self.sm.state is State.RUNNING and self.plan is not None:
            # the sample now and the acceleration one task period ahead: the jerk in between
            tp, period = t_s - self.plan_t0, self.rates["trajectory"].period_s
            self._traj = (t_s, *self.plan.sample_with_jerk(tp, period))

    def _plan_from_here(self) -> None:
        sc = self.cfg.scenario
        if self.plan is None:
            self.plan = ReferencePlan(self.q, self.waypoints, self.move_s, self.hold_s,
                                      sc.start_delay_s, sample_period_s=self.T, model=self.model)
        else:  # resume: from where the arm is, to the waypoints not reached yet
            idx = self.plan.segment_index(self.t_s - self.plan_t0)
            self.plan = self.plan.remaining_from(idx, self.q)
        self.plan_t0 = self.t_s
        self._traj = None
        self.plan_done = not self.plan.segments

    def link_event(self, code: str, cause: str) -> None:
        """From the executive: ``link_up``, ``shutdown`` or a LinkLost code."""
        if code == "link_up":
            if self.sm.state is State.ESTOP:
                # reconnected before the e-stop ramp ended: counts once SAFE_STOP is reached
                self._pending_link_up = cause
                return
            if self.sm.state is State.SAFE_STOP or self.sm.state is State.BOOT:
                self.reader.reset()
                self._vel_on = False
                self.have_q = False
            self.handle(Event.LINK_UP, cause)
        elif code == "shutdown":
            self.handle(Event.ESTOP_REQUEST, cause)
        else:
            event = LINK_EVENTS.get(code, Event.PROTOCOL_ERROR)
            self.handle(event, cause)
            if event is not Event.LINK_LOST and self.sm.state in (State.ESTOP, State.SAFE_STOP):
                self.handle(Event.LINK_LOST, cause)

    # ------------------------------------------------------------------ the tick
    def tick(self, k: int, t_s: float, frame, arrived: int | None = None) -> TickOutput:
        """One control period at time ``t_s`` with the newest state frame (or None): what
        it decided, as a :class:`TickOutput` (``duty, enable = fw.tick(...)`` unpacks).
        ``arrived`` (realtime): the state frames received since the last tick, superseded
        ones included, for the stream's rate check (``safety.stream_deficit``); None: the
        frames pace the ticks (lockstep), no rate to check."""
        if k > self.tick_k + 1 and self._vel_on:   # released late: ticks skipped
            self._vel_hold = VEL_HOLD_SAMPLES
            self.velocity_holds += 1
        self.tick_k, self.t_s = k, t_s
        self._tick_events = events = []
        samples = self.tracking.samples
        if arrived is not None:
            self.stream_behind = stream_deficit(self.stream_behind, self._frames_per_tick, arrived)
        try:
            duty, enable = self._tick(k, t_s, frame)
        finally:
            self._tick_events = None
        sm = self.sm
        out = TickOutput()
        out.k, out.t_s, out.frame, out.duty, out.enable = k, t_s, frame, duty, enable
        out.state = sm.state
        out.ticks_in_state = sm.ticks_in_state(k)
        out.counts, out.q, out.qd, out.q_ref, out.qd_ref = (self.counts, self.q, self.qd,
                                                            self.q_ref, self.qd_ref)
        out.tau_cmd, out.q_fb, out.stale_ticks = self.tau_cmd, self.q_fb, self.stale_ticks
        out.sampled = self.tracking.samples != samples
        out.done = self.plan_done and out.state is _HOLD
        out.events = tuple(events) if events else ()
        total = sm.refusals.total
        new = total - self._refusals_out
        out.refusals_total = total
        out.refusals = () if not new else tuple(sm.refusals[-new:] if new <= len(sm.refusals)
                                                 else sm.refusals[:])
        self._refusals_out = total
        return out

    def _tick(self, k: int, t_s: float, frame) -> tuple[np.ndarray, bool]:
        sm = self.sm
        if frame is not None:
            self._sense(frame.q_rad, t_s)
            self.ticks_since_frame = 0
            if sm.state is _BOOT:
                self.handle(Event.LINK_UP, "first state frame received")
        else:
            self.ticks_since_frame += 1
        state = sm.state
        if state in DRIVES_ON:
            stale = check_stale(self.ticks_since_frame, self.safety_p.stale_ticks, self.T) \
                if self.ticks_since_frame > self.safety_p.stale_ticks else None
            if stale is None and self.stream_behind > self._behind_limit:
                stale = check_stream_deficit(self.stream_behind, self._frame_period_s,
                                             self.safety_p.stale_ticks, self.T)
            if stale is not None:
                self.stale_ticks += 1
                self.handle(stale.event, stale.message, stale.value)
            elif frame is not None:
                self._check_drive_feedback(frame)
        elif state is _INIT_CHECK:
            if frame is not None:
                self._init_check()
            if sm.state is _INIT_CHECK and \
                    sm.ticks_in_state(k) * self.T >= self.cfg.controller.safety.init_timeout_s:
                self._init_timeout()
        state = sm.state
        traj, pos = self._tasks
        if traj.due(k):   # the task loop first: the position loop uses its fresh sample
            c0 = self._clock()
            self._trajectory_task(t_s)
            traj.account(self._clock() - c0)
        c0 = self._clock() if pos.due(k) else None
        if state in DRIVES_ON and (c0 is not None or not self._driving):
            duty = self._control(t_s)
        elif state in DRIVES_ON:
            duty = self.duty                  # the PWM compare registers hold until the next release
        elif state is _ESTOP:
            duty = estop_duty(self.duty_at_estop, sm.ticks_in_state(k),
                              self.cfg.controller.safety.estop_ramp_ms, self.T)
        else:
            duty = np.zeros(self.n)
        if c0 is not None:
            pos.account(self._clock() - c0)
        self._driving = state in DRIVES_ON
        on = K.any_nonzero(duty)
        if sm.state is _ESTOP and not on:
            self.handle(Event.DUTY_ZEROED, f"duty is zero {sm.ticks_in_state(k)} tick(s) after ESTOP")
        if sm.state in DRIVES_ON and not on:
            duty = self._keep_driving(duty)
        enable = sm.state in DRIVES_ON or (sm.state is _ESTOP and on)
        self.duty = duty
        # tau_sent = duty peak_torque (0 when disabled); the winding estimate at |duty| I_peak
        K.actuate(self.w, self.p, self.s, duty, enable)
        return duty, enable

    def _keep_driving(self, duty: np.ndarray) -> np.ndarray:
        """Drives on, but the law's output quantised to exactly zero on every joint (PD only,
        at rest on the reference): command one timer count on the joint the law pushes
        hardest (its sign), because an all-zero command is the wire's "not driving" signal
        and the plant would apply its standstill brake (docs/protocol.md, "Safe states").
        One count is the PWM's resolution: the torque it adds is below what the timer can
        express otherwise."""
        j = int(np.argmax(np.abs(self.tau_cmd)))
        out = duty.copy()
        out[j] = (1.0 if self.tau_cmd[j] >= 0 else -1.0) / self.pwm.counts_per_period
        return out

    def _check_drive_feedback(self, frame) -> None:
        """The plant must apply what we command: a state frame that says its drives are off
        (framed wire) or that carries exactly zero torque while we command some (raw wire),
        for longer than the loop delay plus ``stale_ticks``, means the plant's drives are
        off (its drive watchdog tripped: the commands do not reach it) -> ESTOP."""
        if self.framed:
            off = not frame.drives_enabled
        else:
            off = not K.any_nonzero(frame.tau_nm) and np.abs(self.tau_sent).max() > self._tau_visible
        self.drives_off_ticks = self.drives_off_ticks + 1 if off else 0
        if self.drives_off_ticks > self._drives_off_limit and \
                self.sm.ticks_in_state(self.tick_k) > self._drives_off_limit:
            ms = self.drives_off_ticks * self.T * 1e3
            self.handle(Event.DRIVES_OFF,
                        f"the plant has applied no torque for {ms:.3g} ms while the firmware "
                        f"commands up to {np.abs(self.tau_sent).max():.3g} N m: its drives are off "
                        "(drive watchdog: are the commands reaching it?): drives disabled, state "
                        "SAFE_STOP", ms)

    def _sense(self, q_frame: np.ndarray, t_s: float) -> None:
        """counter_value -> EncoderReader.read -> velocity_step, as one kernel (kernels.sense)
        on the reader's and the filter's state."""
        n = self.n
        counts, q, qd = np.empty(n, dtype=np.int32), np.empty(n), np.empty(n)
        first = not self._vel_on
        dt = alpha = 0.0
        held = False
        if not first:
            # the time since the last sample, not the nominal period: after missed ticks or
            # stale frames (realtime) dividing by T would inflate the velocity (and Kd qd)
            dt = max(self.T, t_s - self.t_sample)
            if self._vel_hold:
                # after a late release the sample's age is unknown (the raw wire has no
                # time): a frame that waited out the stall in the socket, taken for the arm
                # of now, reads as an arm that stood still, and the next fresh one as a jump
                # (8 rad/s on a wrist at 1.3 rad/s after 10 ms: Kd x that past the torque
                # assertion). Hold the estimate (alpha 0: v + 0 (v_raw - v) = v) at this
                # sample and the next; the position is taken as it is
                self._vel_hold -= 1
                alpha, held = 0.0, True
            else:
                alpha = self._alphas.get(dt)
            if alpha is None:   # (lockstep: T and T + 1 ulp, as k T - (k - 1) T rounds)
                if len(self._alphas) > 64:
                    self._alphas.clear()
                alpha = self._alphas[dt] = self.vel_p.alpha(dt)
        r = self.reader
        if not K.sense(self.w, self.p, q_frame, r._pos, r._prev, self._offset, counts,
                       q, qd, not r.started, first, dt, alpha):
            counts = counter_value(q_frame, self.enc)   # beyond 2^62 counts: numpy wraps it
            K.decode(self.w, self.p, r._pos, r._prev, self._offset, counts, q, qd,
                     not r.started, first, dt, alpha)
        r.started = True
        self._vel_on = True
        if self.observer is not None:
            if first:
                self.observer.reset(q)
            else:
                # held: the observer's model advances over the stall, the sample unused
                qd = self.observer.step(q, self.tau_sent, dt, measure=not held)
        self.t_sample = t_s
        self.counts = counts
        self.q, self.qd = q, qd
        self.have_q = True

    def _init_timeout(self) -> None:
        limit = self.cfg.controller.safety.init_timeout_s
        why = (f"{self.init_frames} valid state frame(s) of the {INIT_FRAMES} needed"
               if self.init_frames < INIT_FRAMES else "the checks kept failing")
        self.handle(Event.INIT_FAILED, f"INIT_CHECK has not passed after {limit:g} s ({why}; "
                                       "limit controller.safety.init_timeout_s): drives stay "
                                       "off, state SAFE_STOP; check the plant, then reset")

    def _init_check(self) -> None:
        self.init_frames += 1
        if self.init_frames < INIT_FRAMES:
            return
        fault = (check_soft_limits(self.q, self.safety_p.qlim_rad, self.safety_p.soft_limit_margin_rad)
                 or check_temperature(self.temp_c, self.thermal_p.temp_limit_c))
        if fault is not None:
            self.init_frames = INIT_FRAMES  # keep counting time, not frames, to the timeout
            self.handle(Event.INIT_FAILED, f"initialisation check failed: {fault.message}")
            return
        self.handle(Event.FRAMES_OK, f"{self.init_frames} valid frames, q inside the soft "
                                     "limits, temperature normal")
        if self.cfg.scenario.autostart and not self.started_once and not self.plan_done:
            self.started_once = True
            self.handle(Event.START, "scenario autostart")

    def _control(self, t_s: float) -> np.ndarray:
        sm = self.sm
        n = self.n
        qdd_ref = None
        if sm.state is _RUNNING and self.plan is not None:
            tp = t_s - self.plan_t0
            if self._traj is None:
                self._trajectory_task(t_s)
            t_k, q_k, qd_k, qdd_k, j_k = self._traj
            q_ref, qd_ref, qdd_ref = np.empty(n), np.empty(n), self._qdd
            # constant-jerk hold of the task loop's sample
            K.jerk_hold(q_k, qd_k, qdd_k, j_k, t_s - t_k, q_ref, qd_ref, qdd_ref)
            if self.plan.done(tp):
                q_ref, qd_ref, qdd_ref = self.plan.sample(tp)
                self.plan_done = True
                self.q_ref = q_ref
                self.handle(Event.TRAJECTORY_DONE, "trajectory finished")
        else:
            q_ref = self.q_hold if self.q_hold is not None else self.q
            qd_ref = np.zeros(n)
        self.q_ref, self.qd_ref = q_ref, qd_ref
        if self.smith is not None:
            # after missed ticks (realtime overruns) the arm moved on for every skipped period:
            # run the model through them too, or its prediction falls behind the real delay
            missed = min(nearest_ticks((self.t_s - self._t_control) / self.T_pos) - 1, 50) \
                if self._t_control is not None else 0
            for _ in range(max(0, missed)):
                self.smith.update(self.q, self.qd, self.tau_sent)
            q_fb, qd_fb = self.smith.update(self.q, self.qd, self.tau_sent)
            self._t_control = self.t_s
        else:
            q_fb, qd_fb = self.q, self.qd
        self.q_fb = q_fb
        # the law (kernels.law): ff = 0 + rne_nominal (computed torque, RUNNING) + g(q_fb)
        # + Kf sign(qd_ref) + friction_compensation; limit = torque_limit x derating_factor;
        # tau = clip(pd_gravity(...), -limit, limit); the checks; torque_to_duty
        mode = self._mode
        ct = self._ct and qdd_ref is not None
        if ct:
            mode |= K.CT
        if self._kf_on:
            mode |= K.COULOMB
        tanh = self._tanhk
        if mode & K.FRICTION and tanh is _NO_LOOP:
            _velocity_into(q_ref, q_fb, qd_ref, self._error_gain, self._smoothing, self._vc,
                           self._u)
            np.tanh(self._u, out=self._th)   # numpy's tanh (kernels.py)
        tau, duty = np.empty(n), np.empty(n)
        if self._dynk is not None:   # the Pinocchio terms (and the tanh) in the kernel, as below
            status = K.law_dynamics(self.w, self.p, self.s, self._tp, self._gp, self.q, q_ref,
                                    qd_ref, qdd_ref if ct else self._zero, q_fb, qd_fb, tau,
                                    duty, mode, self._dynk, tanh, self._error_gain,
                                    self._smoothing)
        else:
            ct_ff = g_fb = self._zero
            if ct:
                ct_ff = rne_nominal(self._dyn, q_ref, qd_ref, qdd_ref,   # the nominal model's
                                    include_gravity=not mode & K.GRAVITY)
            if mode & K.GRAVITY:
                g_fb = self._dyn.gravload(q_fb)
            status = K.law(self.w, self.p, self.s, self._tp, self._gp, self.q, q_ref, qd_ref,
                           q_fb, qd_fb, ct_ff, g_fb, tau, duty, mode)
        tau_unsat = self._tau_unsat
        if status < 0:   # PID (numpy) on the kernel's feed-forward and limit
            self.integral, tau_unsat, tau = pid_step(self.integral, q_ref - q_fb, qd_ref - qd_fb,
                                                     self.pid, self.T_pos, self._limit.copy(),
                                                     self._ff.copy())
            status = K.finish(self.w, self.p, self.s, self.q, tau_unsat, tau, duty)
        self.tau_cmd = tau
        fault = None
        if status & K.CHECKS:   # one failed its fast test: the check functions say which, how
            fault = (check_torque(tau_unsat, self.safety_p.torque_assert_nm)
                     or check_soft_limits(self.q, self.safety_p.qlim_rad, self.safety_p.soft_limit_margin_rad)
                     or check_temperature(self.temp_c, self.thermal_p.temp_limit_c))
        self.tracking.add(t_s, q_ref, self.q)
        if self.record is not None:
            self.record.append(t_s, q_ref, self.q)
        if fault is not None:
            self.handle(fault.event, fault.message, fault.value)
            return estop_duty(self.duty, 0, self.cfg.controller.safety.estop_ramp_ms, self.T)
        if status & K.NOT_FINITE:
            torque_to_duty(tau, self.pwm)   # raises, naming the joint
        return duty

    # ------------------------------------------------------------------ admin
    def restart_scenario(self, cause: str) -> bool:
        """HOLD at the end of the trajectory: run it again from where the arm is."""
        if not self.scenario_done():
            return False
        self.plan = None
        self.plan_done = False
        return self.handle(Event.START, cause)

    def apply_admin(self, req: "dict | Request") -> dict:
        """Apply one admin request at a tick boundary; return the reply. ``req`` is a parsed
        :class:`~controller_target.admin_requests.Request` (the admin thread parses), or a
        raw dict (in-process callers), parsed here."""
        if isinstance(req, dict):
            try:
                req = parse_request(req, self.n, self.T)
            except RequestError as exc:
                return {"ok": False, "error": str(exc)}
        cmd = req.cmd
        if cmd == "status":
            from controller_target.status import status_reply
            return {"ok": True, **status_reply({"firmware": self.snapshot()})}
        if cmd == "set":
            return self._set(req)
        if cmd == "trace":
            return {"ok": False, "error": "trace is served by the admin endpoint"}
        event = {"estop": Event.ESTOP_REQUEST, "reset": Event.RESET, "start": Event.START,
                 "stop": Event.STOP}[cmd]
        before = self.sm.state
        cause = req.cause or f"admin {cmd}"
        if cmd == "start" and self.plan_done:
            self.plan = None  # a finished scenario starts again from the beginning
            self.plan_done = False
        moved = self.handle(event, str(cause))
        if cmd == "estop" and not moved and before in (State.ESTOP, State.SAFE_STOP):
            # the button pressed again: the arm is already stopping or stopped, say so
            return {"ok": True, "tick": self.tick_k, "from": before.value,
                    "state": self.sm.state.value, "note": "already stopped"}
        if moved or self.sm.state is not before:
            return {"ok": True, "tick": self.tick_k, "from": before.value, "state": self.sm.state.value}
        cell = self.sm.outcome(event)
        reason = getattr(cell, "reason", "no effect")
        return {"ok": False, "tick": self.tick_k, "state": self.sm.state.value,
                "error": f"{cmd} refused in {self.sm.state.value}: {reason}"}

    def snapshot(self) -> dict:
        """What ``status`` reports, as copies taken at a tick boundary (O(1): fixed-size
        arrays); :func:`controller_target.status.status_reply` formats it on another thread."""
        last = self.events[-1] if self.events else None
        return {"tick": self.tick_k, "t_s": self.t_s, "state": self.sm.state.value,
                "last_transition": last, "kp": self.kp.copy(), "kd": self.kd.copy(),
                "ki": self.ki.copy(), "law": self.law, "kf": self.kf.copy(),
                "smith_delay_s": self.smith_p.delay_ticks * self.T_pos,
                "q": self.q.copy(), "q_ref": self.q_ref.copy(), "duty": self.duty.copy(),
                "temperature_c": self.temp_c.copy(), "tracking": self.tracking.snapshot(),
                "gain_changes": self.gain_changes.total, "stale_ticks": self.stale_ticks}

    def _set(self, req: Request) -> dict:
        attr = {"kp": "kp", "kd": "kd", "ki": "ki", "friction_comp_kf": "kf"}
        applied = {}
        for key, pairs in req.patch.items():   # all validated: now swap each vector at once
            old = getattr(self, attr[key])
            vec = old.copy()
            for j, v in pairs:
                vec[j] = v
            applied[key] = {"old": old.tolist(), "new": vec.tolist()}
            setattr(self, attr[key], vec)
        if self.pid is not None and req.patch.keys() & {"kp", "kd", "ki"}:
            self.pid = PidParams(self.kp, self.ki, self.kd, anti_windup=self.anti_windup)
        if req.smith_delay_s is not None:
            smith = SmithParams(fractional_ticks(req.smith_delay_s, self.T_pos), self.T_pos,
                                self.smith_p.substeps, self.smith_p.drift_gain)
            applied["smith_delay_s"] = {"old": self.smith_p.delay_ticks * self.T_pos,
                                        "new": smith.delay_ticks * self.T_pos}
            self._set_smith(smith)
        request = {k: [list(p) for p in v] for k, v in req.patch.items()}
        if req.smith_delay_s is not None:
            request["smith_delay_s"] = req.smith_delay_s
        change = {"tick": self.tick_k, "t_s": round(self.t_s, 6), "applied": applied,
                  "request": request}
        if req.cause:
            change["cause"] = req.cause
        self.gain_changes.append(change)
        for i, (key, ch) in enumerate(applied.items()):
            log.info("tick %d: %s %s -> %s", self.tick_k, key, ch["old"], ch["new"])
            # one event per key, the change's structured entry with the first
            self._emit("gain", f"tick {self.tick_k}: {key} {ch['old']} -> {ch['new']}",
                       change if i == 0 else None)
        return {"ok": True, "tick": self.tick_k, "applied": applied}

    # ------------------------------------------------------------------ report
    def report(self) -> dict:
        joints = self.tracking.metrics()
        return {"joints": joints, "states": self.events.as_list(),
                "states_dropped": self.events.dropped,
                "gain_changes": self.gain_changes.as_list(),
                "gain_changes_total": self.gain_changes.total,
                "refusals": [{"tick": r.tick, "state": r.state.value, "event": r.event.value,
                              "reason": r.reason} for r in self.sm.refusals],
                "refusals_total": self.sm.refusals.total,
                "stale_ticks": self.stale_ticks, "final_state": self.sm.state.value,
                "tasks": self.rates.summary(),
                "samples": int(self.tracking.samples)}
