"""The session configuration: one TOML format that the plant, the controller and ``hil`` read.

It lives in ``protocol/`` because it is part of what both programs must agree on (joint
count, period, wire format, ports); each program uses its own sections. Every key has an
embedded default, so an empty file (or none) is a valid configuration. Unknown keys and bad
values raise :class:`ConfigError` naming the key, the value and what is accepted.

Per-joint values may be given as one number (applied to every joint) or a list with one
value per joint; ``None``/absent means "from the robot description" and is resolved by the
program that knows the robot (see ``robot_model``). Joint indices in override keys are
1-based, as in the seeds: ``controller.kp[2] = 120`` is joint 2.

Sections: ``[robot]``, ``[plant]`` (+ ``.actuator``, ``.lugre``, ``.thermal``),
``[controller]`` (+ ``.encoder``, ``.velocity``, ``.pwm``, ``.delays``, ``.smith``,
``.safety``, ``.nominal``), ``[link]``, ``[scenario]``, ``[record]``. See
docs/configuration.md for every key with its unit and default (``hil config --dump``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


class ConfigError(ValueError):
    """A configuration value or key is wrong; the message says which and what to do."""


VIEWER_MODES = ("none", "spawn", "web")
VIEWER_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


# ---------------------------------------------------------------- field helpers
def _opt(default: Any, doc: str, *, unit: str = "", kind: str = "scalar",
         choices: tuple[str, ...] | None = None, ge: float | None = None,
         gt: float | None = None, le: float | None = None, lt: float | None = None) -> Any:
    meta = dict(doc=doc, unit=unit, kind=kind, choices=choices, ge=ge, gt=gt, le=le, lt=lt)
    return field(default=_frozen(default), metadata=meta)


def _frozen(v: Any) -> Any:
    """Lists become tuples (recursively): configs are immutable values, ``Config() == loads('')``."""
    if isinstance(v, (list, tuple)):
        return tuple(_frozen(x) for x in v)
    return v


def _section(cls: type) -> Any:
    return field(default_factory=cls, metadata=dict(doc=cls.__doc__ or "", kind="section"))


# the real-time keys of the two programs' time-critical threads (hil_timing/realtime.py)
def _cpu_opt(thread: str, auto: str) -> Any:
    return _opt("auto", f"realtime: the CPU the {thread} is pinned to; 'auto' = with >= 2 "
                f"CPUs {auto}; 'none' = not pinned; a number = that CPU", kind="cpu")


def _rt_priority_opt(thread: str, default: int, why: str = "") -> Any:
    return _opt(default, f"realtime: SCHED_FIFO priority of the {thread} where the OS permits "
                f"it (root or CAP_SYS_NICE; one log line when not){why}; 0 = normal scheduling",
                ge=0, le=99)


def _cpu_idle_opt(thread: str) -> Any:
    return _opt("poll", f"realtime: 'poll' = while the session runs, the CPU of the {thread} "
                "polls instead of halting when it has nothing to run (Linux PM QoS: that "
                "CPU's pm_qos_resume_latency_us set to 'n/a', root only, restored at exit; "
                "where that has no effect (no cpuidle driver, as on Firecracker VMs) or is "
                "not permitted, a process spinning on that CPU at SCHED_IDLE, ended with the "
                "session; one log line when neither can): on a VM a halted vCPU wakes late "
                "and with cold caches (a firmware tick 15-33 us after a 1 ms halt, 7 us back "
                "to back, 10.5 us beside the spinner, see docs/benchmarks.md); 'os' = the "
                "OS's idle states", choices=("poll", "os"))


def _gc_opt(thread: str) -> Any:
    return _opt("between_deadlines", "realtime: 'between_deadlines' = the objects of start-up "
                "frozen, automatic garbage collection off, the young generation collected by "
                f"the {thread} when there is slack before its next deadline; 'python' = "
                "CPython's automatic collector", choices=("between_deadlines", "python"))


# ---------------------------------------------------------------- sections
@dataclass(frozen=True)
class RobotConfig:
    """The arm: built-in model or a URDF, and the true payload the plant carries."""

    model: str = _opt("puma560", "'puma560' (built in) or a path to a URDF file")
    payload_kg: float = _opt(0.0, "true payload mass at the tool flange", unit="kg", ge=0.0)
    payload_com_m: list = _opt([0.0, 0.0, 0.0], "payload centre of mass in the tool frame",
                               unit="m", kind="vec3")
    link_mass_add_kg: Any = _opt(None, "point mass added at each link's centre of mass (the "
                                 "plant's truth; seed 000 section 4.4: 1 kg on link 2)", unit="kg",
                                 kind="joints", ge=0.0)


@dataclass(frozen=True)
class ActuatorConfig:
    """Drive model: PWM duty -> amplifier current -> motor torque -> gear -> joint torque."""

    peak_torque_nm: Any = _opt(None, "joint torque at |duty| = 1 (robot default if unset)",
                               unit="N m", kind="joints", gt=0.0)
    torque_constant_nm_a: Any = _opt(None, "motor torque constant Km (robot default if unset)",
                                     unit="N m/A", kind="joints", gt=0.0)
    current_limit_a: Any = _opt(None, "amplifier current limit; unset: the current at |duty| = 1",
                                unit="A", kind="joints", gt=0.0)
    electrical_lag_s: float = _opt(0.0, "first-order current-loop time constant; 0 = ideal",
                                   unit="s", ge=0.0)


@dataclass(frozen=True)
class LugreConfig:
    """LuGre friction parameters (Canudas de Wit et al. 1995), joint side."""

    sigma0_nm_rad: float = _opt(1.0e5, "bristle stiffness", unit="N m/rad", gt=0.0)
    sigma1_nms_rad: float = _opt(300.0, "bristle damping", unit="N m s/rad", ge=0.0)
    stribeck_velocity_rad_s: float = _opt(0.01, "Stribeck velocity", unit="rad/s", gt=0.0)
    static_ratio: float = _opt(1.3, "static / Coulomb friction ratio Fs/Fc", ge=1.0)


@dataclass(frozen=True)
class ThermalConfig:
    """First-order motor winding temperature model (I^2 R heating)."""

    ambient_c: float = _opt(25.0, "ambient temperature", unit="degC")
    resistance_ohm: Any = _opt(None, "winding resistance (robot default if unset)", unit="ohm",
                               kind="joints", gt=0.0)
    thermal_resistance_k_w: Any = _opt(None, "winding-to-ambient thermal resistance",
                                       unit="K/W", kind="joints", gt=0.0)
    time_constant_s: Any = _opt(None, "winding thermal time constant", unit="s",
                                kind="joints", gt=0.0)


@dataclass(frozen=True)
class PlantConfig:
    """The simulated arm: physics, friction, limits, drives."""

    physics_rate_hz: float = _opt(5000.0, "physics integration rate", unit="Hz", gt=0.0)
    state_rate_hz: float = _opt(1000.0, "state-frame rate in realtime mode", unit="Hz", gt=0.0)
    wake_spin_s: float = _opt(1e-3, "realtime, while a controller is connected: the physics "
                              "thread busy-waits (yielding the core to anything runnable) this "
                              "long before each substep instead of sleeping; >= the substep "
                              "keeps its core (a sleeping thread on a VM wakes 2-10 ms late "
                              "several times a second, see docs/benchmarks.md)", unit="s",
                              ge=0.0)
    physics_pacing: str = _opt("on_demand", "realtime: 'on_demand' = the physics thread "
                               "sleeps until a command arrives or a state frame is due and "
                               "integrates the substeps due by then (two wake-ups per control "
                               "period); 'substeps' = it wakes at every substep's deadline "
                               "(physics_rate_hz times a second)",
                               choices=("on_demand", "substeps"))
    cpu: Any = _cpu_opt("physics thread", "the last one, shared with the controller's tick "
                        "thread (one polling CPU for both, see cpu_idle), the plant's other "
                        "threads kept off it")
    rt_priority: int = _rt_priority_opt("physics thread", 10, ", level with the controller's "
                                        "tick thread: on their shared CPU neither preempts the "
                                        "other (docs/benchmarks.md, soak)")
    gc: str = _gc_opt("physics thread")
    cpu_idle: str = _cpu_idle_opt("physics thread")
    integrator: str = _opt("semi_implicit_euler", "integration scheme",
                           choices=("semi_implicit_euler", "rk4"))
    friction: str = _opt("viscous_coulomb", "friction model",
                         choices=("none", "viscous_coulomb", "lugre"))
    coulomb_smoothing_rad_s: float = _opt(
        0.005, "velocity scale of the tanh-regularised Coulomb term", unit="rad/s", gt=0.0)
    hard_stop_stiffness_nm_rad: float = _opt(2.0e4, "joint end-stop spring", unit="N m/rad", gt=0.0)
    hard_stop_damping_nms_rad: float = _opt(400.0, "joint end-stop damper", unit="N m s/rad", ge=0.0)
    q_noise_std_rad: float = _opt(0.0, "std of Gaussian noise added to reported q", unit="rad", ge=0.0)
    seed: int = _opt(0, "seed of the plant's random generator (noise)", ge=0)
    cmd_timeout_s: float = _opt(0.05, "drive watchdog: no valid command for this long disables "
                                "the drives (realtime)", unit="s", gt=0.0)
    brake_on_disable: bool = _opt(True, "engage the holding brakes while the drives are disabled "
                                  "(power-up, watchdog trip, framed-mode drives-off request, "
                                  "standstill brake)")
    zero_duty_brake_s: float = _opt(0.002, "standstill brake, any wire and pacing: every commanded "
                                    "duty exactly zero for this long (simulated time) disables "
                                    "the drives (brakes on); the first command with a non-zero "
                                    "duty enables them again; 0 = at the first all-zero command",
                                    unit="s", ge=0.0)
    step_timeout_s: float = _opt(1.0, "lockstep: longest wait for a command before the plant "
                                 "gives up on the controller", unit="s", gt=0.0)
    hello_timeout_s: float = _opt(3.0, "framed wire: a controller that has not sent its hello "
                                  "this long after connecting is closed (frees the slot)",
                                  unit="s", gt=0.0)
    idle_timeout_s: float = _opt(3.0, "realtime: a controller that has sent no valid command "
                                 "for this long is closed (frees the slot); 0 = never",
                                 unit="s", ge=0.0)
    takeover: bool = _opt(False, "a new controller connection replaces the current one "
                          "(default: it is refused)")
    actuator: ActuatorConfig = _section(ActuatorConfig)
    lugre: LugreConfig = _section(LugreConfig)
    thermal: ThermalConfig = _section(ThermalConfig)


@dataclass(frozen=True)
class EncoderConfig:
    """Motor-side incremental encoders, 4x quadrature, 32-bit counters."""

    lines: Any = _opt(None, "encoder lines per motor revolution (robot default if unset)",
                      kind="joints", gt=0.0)


@dataclass(frozen=True)
class VelocityConfig:
    """Velocity estimate from encoder counts: filtered difference or an observer."""

    cutoff_hz: float = _opt(150.0, "low-pass cutoff of the velocity estimate", unit="Hz", gt=0.0)
    observer: str = _opt("difference", "velocity estimate: the filtered difference, an EKF or a "
                         "sliding-mode observer on the nominal model, or 'switched' (EKF at low "
                         "speed, SMO at high speed, seed 002 section 3.3)",
                         choices=("difference", "ekf", "smo", "switched"))
    ekf_accel_noise_rad_s2: float = _opt(1.0, "EKF process noise: std of the acceleration the "
                                         "nominal model misses", unit="rad/s^2", gt=0.0)
    smo_bandwidth_hz: float = _opt(40.0, "SMO bandwidth inside its boundary layer (both poles)",
                                   unit="Hz", gt=0.0)
    smo_boundary_rad_s: float = _opt(0.02, "SMO boundary layer phi of sat(s / phi) (seed: "
                                     "0.01-0.05 rad/s)", unit="rad/s", gt=0.0)
    switch_speed_rad_s: float = _opt(0.5, "'switched': EKF below, SMO above this joint speed",
                                     unit="rad/s", gt=0.0)
    switch_hysteresis_rad_s: float = _opt(0.1, "'switched': half-width of the hysteresis band "
                                          "around switch_speed_rad_s", unit="rad/s", ge=0.0)


@dataclass(frozen=True)
class PwmConfig:
    """PWM timer: torque command -> current -> duty, quantised to timer counts."""

    counts_per_period: int = _opt(4000, "timer counts per PWM period (duty resolution)", ge=2)
    deadband: float = _opt(0.0, "duty magnitude below which the output is zero", ge=0.0, lt=1.0)


@dataclass(frozen=True)
class DelayConfig:
    """Firmware-side delays (seed 002 section 6.2)."""

    sensor_us: float = _opt(5.0, "encoder sampling to availability", unit="us", ge=0.0)
    compute_us: float = _opt(20.0, "control-law computation", unit="us", ge=0.0)
    actuation_us: float = _opt(100.0, "PWM update to torque", unit="us", ge=0.0)


@dataclass(frozen=True)
class SmithConfig:
    """Smith predictor for a known loop delay."""

    enabled: bool = _opt(False, "compensate the loop delay with a Smith predictor")
    delay_s: Any = _opt("auto", "modelled loop delay (fractions of a tick interpolated), or "
                        "'auto' = 1.2 x the round trip (seed 002 section 6.2): measured, median "
                        "of the first 20 frames, in realtime on the framed wire; else the "
                        "configured 2 x link.delay_ms + controller.delays", unit="s",
                        kind="auto_float", ge=0.0)
    substeps: int = _opt(2, "semi-implicit Euler steps of the internal model per control period "
                         "(2 is stable for the PUMA560 at 1 kHz; each costs one ABA)", ge=1)
    drift_gain: float = _opt(0.05, "per-tick pull of the model towards the measurement "
                             "(0 = the textbook predictor)", ge=0.0, le=1.0)


@dataclass(frozen=True)
class FrictionConfig:
    """Friction compensation from the nominal model (controller_target/control/friction.py)."""

    compensation: str = _opt("nominal", "'nominal': add the nominal model's friction at the "
                             "intended velocity qd_ref + lambda (q_ref - q), times the thermal "
                             "gain; 'none': off (the seed's bare PD + G)",
                             choices=("none", "nominal"))
    error_gain_per_s: float = _opt(5.0, "lambda: how strongly a position error turns the "
                                   "Coulomb compensation on in a hold (0 = feed-forward of "
                                   "qd_ref only)", unit="1/s", ge=0.0)
    smoothing_rad_s: float = _opt(0.005, "velocity scale v_s of the compensation's smooth sign "
                                  "tanh(v / v_s)", unit="rad/s", gt=0.0)
    temp_points_c: Any = _opt([25.0], "winding temperatures of the gain table (increasing)",
                              unit="degC", kind="floats")
    gain_points: Any = _opt([1.0], "compensation gain at each temp_points_c (linear between, "
                            "flat beyond; seed 002 section 3.2)", kind="floats", ge=0.0)


@dataclass(frozen=True)
class RatesConfig:
    """Multi-rate firmware: tasks released inside the timer interrupt (controller_target/scheduler.py)."""

    position_hz: float = _opt(1000.0, "position loop (control law, PWM update) rate: the timer "
                              "rate 1 / period_s divided by a whole number (the seed also names "
                              "10 ms position loops: 100)", unit="Hz", gt=0.0)
    trajectory_hz: float = _opt(100.0, "task / trajectory loop rate (reference sampled, then "
                                "extrapolated by the position loop)", unit="Hz", gt=0.0)


@dataclass(frozen=True)
class SafetyConfig:
    """Safety state machine limits."""

    stale_ticks: int = _opt(5, "ticks without a new state frame before ESTOP (5 ms at 1 kHz, "
                            "seed 002 section 6.3); realtime, also the periods' worth of "
                            "frames the stream may fall behind the plant's rate", ge=1)
    soft_limit_margin_rad: float = _opt(0.02, "soft limits sit this far inside the hard limits",
                                        unit="rad", ge=0.0)
    torque_assert_nm: Any = _opt(None, "|law output| above this trips ESTOP (an assertion; "
                                 "default: the actuator peak torque)", unit="N m",
                                 kind="joints", gt=0.0)
    temp_warn_c: float = _opt(80.0, "motor temperature where torque derating starts", unit="degC")
    temp_limit_c: float = _opt(110.0, "motor temperature that trips ESTOP", unit="degC")
    estop_ramp_ms: float = _opt(0.0, "duty ramp to zero on ESTOP (must be <= 5 ms)", unit="ms",
                                ge=0.0, le=5.0)
    init_timeout_s: float = _opt(2.0, "INIT_CHECK that has not passed after this long fails "
                                 "(ESTOP, then SAFE_STOP, with the reason)", unit="s", gt=0.0)


@dataclass(frozen=True)
class NominalConfig:
    """The firmware's model of the arm, with deliberate parameter errors."""

    mass_scale: float = _opt(1.0, "every link mass multiplied by this", gt=0.0)
    link_mass_scale: Any = _opt(None, "per-link mass factor (on top of mass_scale)", kind="joints",
                                gt=0.0)
    payload_kg: float = _opt(0.0, "payload the firmware believes is at the tool", unit="kg", ge=0.0)


@dataclass(frozen=True)
class ControllerConfig:
    """The firmware: period, control law, gains, HAL, safety."""

    period_s: float = _opt(0.001, "control period (the timer interrupt)", unit="s", gt=0.0)
    wake_spin_s: float = _opt(1e-4, "realtime: busy-wait (yielding the core to anything "
                              "runnable until 50 us before) this long before each release "
                              "instead of sleeping; >= period_s keeps the core as firmware owns "
                              "its MCU (lateness p99 ~15 us here, but on 2 cores it starves "
                              "the plant, see docs/benchmarks.md)", unit="s", ge=0.0)
    cpu: Any = _cpu_opt("tick thread", "the last one (shared with the plant's physics "
                        "thread, see cpu_idle), the controller's other threads (admin, "
                        "recorder) kept off it")
    rt_priority: int = _rt_priority_opt("tick thread", 10)
    gc: str = _gc_opt("tick thread")
    cpu_idle: str = _cpu_idle_opt("tick thread")
    release_sync: str = _opt("state_frames", "realtime on the wall clock: 'state_frames' puts "
                             "the releases release_offset_s after the state frames' arrival, "
                             "timed once at the first connection (the two time-critical "
                             "threads share a CPU: a fixed phase away from the plant's frame "
                             "work, where a free one may land on it); 'free': the period "
                             "starts when the link is up, at whatever phase",
                             choices=("state_frames", "free"))
    release_offset_s: float = _opt(5e-4, "release_sync = 'state_frames': the release this long "
                                   "after a state frame arrives (half a period: the plant's "
                                   "thread busy-waits for and sends its frames around the "
                                   "frame deadline; docs/benchmarks.md, soak)", unit="s",
                                   ge=0.0)
    law: str = _opt("pd", "feedback law", choices=("pd", "pid"))
    kp: Any = _opt(None, "proportional gain (PUMA560 default: seed 000)", unit="N m/rad",
                   kind="joints", ge=0.0)
    kd: Any = _opt(None, "derivative gain (PUMA560 default: seed 000)", unit="N m s/rad",
                   kind="joints", ge=0.0)
    ki: Any = _opt(0.0, "integral gain (law = 'pid')", unit="N m/(rad s)", kind="joints", ge=0.0)
    anti_windup: str = _opt("back_calculation", "PID anti-windup scheme",
                            choices=("back_calculation", "conditional"))
    gravity_comp: bool = _opt(True, "add the nominal model's gravity torque g(q)")
    computed_torque_ff: bool = _opt(True, "add the nominal inverse dynamics of the reference "
                                    "(minus g at q_ref when gravity_comp adds g(q))")
    friction_comp_kf: Any = _opt(0.0, "Coulomb friction feed-forward Kf sign(qd_ref)", unit="N m",
                                 kind="joints", ge=0.0)
    torque_limit_nm: Any = _opt(150.0, "torque saturation of the law output (seed 000: 150)",
                                unit="N m", kind="joints", gt=0.0)
    encoder: EncoderConfig = _section(EncoderConfig)
    velocity: VelocityConfig = _section(VelocityConfig)
    pwm: PwmConfig = _section(PwmConfig)
    delays: DelayConfig = _section(DelayConfig)
    smith: SmithConfig = _section(SmithConfig)
    friction: FrictionConfig = _section(FrictionConfig)
    rates: RatesConfig = _section(RatesConfig)
    safety: SafetyConfig = _section(SafetyConfig)
    nominal: NominalConfig = _section(NominalConfig)


@dataclass(frozen=True)
class LinkConfig:
    """How the two programs meet: address, wire format, pacing, timeouts."""

    host: str = _opt("127.0.0.1", "plant address (the plant binds it, the controller connects)")
    port: int = _opt(50001, "plant data port (the seed's 50001; 0 = any free port)", ge=0, le=65535)
    admin_host: str = _opt("127.0.0.1", "controller admin endpoint address")
    admin_port: int = _opt(50002, "controller admin port (JSON lines; 0 = any free port)",
                           ge=0, le=65535)
    admin_token_file: str = _opt("", "where the controller writes its admin session token "
                                 "(mode 0600); empty = <runtime dir>/admin-<port>.token, the "
                                 "runtime dir being $XDG_RUNTIME_DIR/hil-workbench or "
                                 "/tmp/hil-workbench-<uid>")
    wire: str = _opt("raw", "wire format", choices=("raw", "framed"))
    mode: str = _opt("lockstep", "pacing", choices=("lockstep", "realtime"))
    delay_ms: float = _opt(0.0, "extra transport delay in each direction, emulated by the "
                           "controller (round trip = 2 x delay_ms)", unit="ms", ge=0.0)
    faults: Any = _opt((), "fault models on the link, as hil proxy --fault specs (e.g. "
                       "['latency:downstream,ms=20']): hil sweep runs such a config as "
                       "simulated realtime through them (docs/sweeps.md); hil up needs "
                       "--via-proxy and starts the proxy with them", kind="strings")
    connect_timeout_s: float = _opt(10.0, "controller: give up connecting after this long",
                                    unit="s", gt=0.0)
    connect_backoff_s: float = _opt(0.05, "controller: first reconnect delay (doubles)", unit="s",
                                    gt=0.0)
    connect_backoff_max_s: float = _opt(1.0, "controller: longest reconnect delay", unit="s", gt=0.0)
    reconnect: bool = _opt(True, "controller: reconnect after the link is lost")
    silence_timeout_s: float = _opt(1.0, "controller, realtime: a connected plant that sends no "
                                    "state frame for this long is dropped as stale and "
                                    "reconnected (a half-open link, a proxy that stopped "
                                    "forwarding)", unit="s", gt=0.0)
    via_proxy: bool = _opt(False, "hil up: put the fault proxy (hil proxy) between the two "
                           "programs; inject faults with hil fault add ...")
    proxy_port: int = _opt(50011, "fault proxy data port (0 = any free port)", ge=0, le=65535)
    proxy_control_port: int = _opt(8474, "fault proxy control API port (0 = any free port)",
                                   ge=0, le=65535)


@dataclass(frozen=True)
class ScenarioConfig:
    """What the arm does: start pose, waypoints with move and hold times."""

    name: str = _opt("default", "scenario name (shown in reports)")
    q0: Any = _opt("qs", "the plant's initial pose: a named pose or one angle per joint",
                   unit="rad", kind="pose")
    waypoints: list = _opt([[0.6, 0.3, -1.2, 0.4, -0.6, 0.5], [-0.5, 0.6, -1.9, -0.3, 0.5, -0.4], "qs"],
                           "poses to visit, in order: named poses, joint vectors, or {line = POSE} "
                           "for a Cartesian straight line to that pose's tool frame", unit="rad",
                           kind="poses")
    move_s: Any = _opt(1.5, "jtraj duration of each move (one value or one per move)", unit="s",
                       kind="floats", gt=0.0)
    hold_s: Any = _opt([0.5, 0.5, 1.0], "hold time after each move (one value or one per "
                       "move)", unit="s", kind="floats", ge=0.0)
    start_delay_s: float = _opt(0.2, "hold at the start before the first move", unit="s", ge=0.0)
    duration_s: float = _opt(0.0, "run length; 0 = until the last hold ends", unit="s", ge=0.0)
    autostart: bool = _opt(True, "start the trajectory as soon as the controller is READY")
    when_done: str = _opt("repeat", "open-ended realtime run (duration_s = 0): at the end of the "
                          "trajectory start it again from where the arm is (repeat) or hold the "
                          "last pose (hold); lockstep and timed runs end with the scenario",
                          choices=("repeat", "hold"))


@dataclass(frozen=True)
class RecordConfig:
    """Session recording (rerun)."""

    path: str = _opt("", "write the session to this .rrd file (each program writes its raw "
                     "log PATH.plant.raw / PATH.controller.raw; hil up converts and merges "
                     "them); empty = no recording")
    flush_interval_s: float = _opt(0.01, "longest time recorded data stays unwritten (a killed "
                                   "process loses about this, plus the time the OS did not run "
                                   "its writer)", unit="s", gt=0.0, le=1.0)
    recording_id: str = _opt("", "rerun recording id shared by the parts of a session; empty = "
                             "derived from path (hil up sets a fresh one)")
    viewer: str = _opt("none", "live viewer: 'none', 'spawn' (native viewer), 'web' (web viewer "
                       "on localhost) or a viewer URL rerun+http://HOST:PORT/proxy",
                       kind="viewer")
    grpc_port: int = _opt(9876, "gRPC port of a viewer that --viewer spawn/web starts (0 = any "
                          "free port)", ge=0, le=65535)
    web_port: int = _opt(9090, "HTTP port of the web viewer (--viewer web; 0 = any free port)",
                         ge=0, le=65535)
    arm_rate_hz: float = _opt(50.0, "rate of the 3D arm poses in the recording (simulated time)",
                              unit="Hz", gt=0.0)


@dataclass(frozen=True)
class Config:
    """The whole session configuration."""

    robot: RobotConfig = _section(RobotConfig)
    plant: PlantConfig = _section(PlantConfig)
    controller: ControllerConfig = _section(ControllerConfig)
    link: LinkConfig = _section(LinkConfig)
    scenario: ScenarioConfig = _section(ScenarioConfig)
    record: RecordConfig = _section(RecordConfig)


# ---------------------------------------------------------------- conversion
def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_bounds(key: str, value: float, meta: dict) -> None:
    if not math.isfinite(float(value)):
        raise ConfigError(f"{key} = {value!r}: expected a finite number")
    for name, op, text in (("ge", lambda a, b: a >= b, ">="), ("gt", lambda a, b: a > b, ">"),
                           ("le", lambda a, b: a <= b, "<="), ("lt", lambda a, b: a < b, "<")):
        bound = meta.get(name)
        if bound is not None and not op(value, bound):
            unit = f" {meta['unit']}" if meta.get("unit") else ""
            raise ConfigError(f"{key} = {value!r}: expected a value {text} {bound:g}{unit}")


def _convert(key: str, value: Any, default: Any, meta: dict) -> Any:
    kind = meta["kind"]
    if kind == "joints":
        if value is None:
            return None
        items = value if isinstance(value, (list, tuple)) else [value]
        if not items or not all(_is_number(v) for v in items):
            raise ConfigError(f"{key} = {value!r}: expected a number or a list of numbers, "
                              "one per joint")
        for v in items:
            _check_bounds(key, float(v), meta)
        return float(items[0]) if not isinstance(value, (list, tuple)) else tuple(float(v) for v in items)
    if kind == "floats":
        items = value if isinstance(value, (list, tuple)) else [value]
        if not items or not all(_is_number(v) for v in items):
            raise ConfigError(f"{key} = {value!r}: expected a number or a list of numbers")
        for v in items:
            _check_bounds(key, float(v), meta)
        return float(value) if not isinstance(value, (list, tuple)) else tuple(float(v) for v in items)
    if kind == "strings":
        items = [value] if isinstance(value, str) else value
        if not isinstance(items, (list, tuple)) or not all(isinstance(v, str) for v in items):
            raise ConfigError(f"{key} = {value!r}: expected a list of strings")
        return tuple(v for v in items if v.strip())
    if kind == "vec3":
        if not (isinstance(value, (list, tuple)) and len(value) == 3 and all(map(_is_number, value))):
            raise ConfigError(f"{key} = {value!r}: expected a list of 3 numbers [x, y, z]")
        return tuple(float(v) for v in value)
    if kind == "pose":
        return _pose(key, value)
    if kind == "poses":
        if not isinstance(value, (list, tuple)) or not value:
            raise ConfigError(f"{key} = {value!r}: expected a non-empty list of poses "
                              "(names like 'qr' or lists of joint angles)")
        return tuple(_pose(f"{key}[{i + 1}]", v) for i, v in enumerate(value))
    if kind == "viewer":
        if not isinstance(value, str) or not (
                value in VIEWER_MODES or value.startswith(VIEWER_URL_SCHEMES)):
            raise ConfigError(f"{key} = {value!r}: expected one of "
                              + ", ".join(repr(m) for m in VIEWER_MODES)
                              + " or a viewer URL like rerun+http://127.0.0.1:9876/proxy")
        return value
    if kind == "cpu":
        if value in ("auto", "none"):
            return value
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(f"{key} = {value!r}: expected 'auto', 'none' or a CPU number "
                              "(an integer >= 0)")
        return value
    if kind == "auto_float":
        if value == "auto":
            return "auto"
        if not _is_number(value):
            raise ConfigError(f"{key} = {value!r}: expected 'auto' or a number of seconds")
        _check_bounds(key, float(value), meta)
        return float(value)
    # plain scalars: the type of the default decides
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key} = {value!r}: expected true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key} = {value!r}: expected an integer")
        _check_bounds(key, value, meta)
        return value
    if isinstance(default, float):
        if not _is_number(value):
            raise ConfigError(f"{key} = {value!r}: expected a number")
        _check_bounds(key, float(value), meta)
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: expected a string")
        choices = meta.get("choices")
        if choices and value not in choices:
            raise ConfigError(f"{key} = {value!r}: expected one of "
                              + ", ".join(repr(c) for c in choices))
        return value
    raise ConfigError(f"{key}: unsupported value {value!r}")  # pragma: no cover


def _pose(key: str, value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) != {"line"}:
            raise ConfigError(f"{key} = {value!r}: a table waypoint must be {{line = POSE}} "
                              "(a Cartesian straight line to POSE's tool frame)")
        return {"line": _pose(f"{key}.line", value["line"])}
    if isinstance(value, str):
        if not value:
            raise ConfigError(f"{key} = '': expected a pose name or a list of joint angles")
        return value
    if isinstance(value, (list, tuple)) and value and all(_is_number(v) for v in value):
        for v in value:
            _check_bounds(key, float(v), {})
        return tuple(float(v) for v in value)
    raise ConfigError(f"{key} = {value!r}: expected a pose name (e.g. 'qr') or a list of "
                      "joint angles in rad")


def _unknown(key: str, known: list[str]) -> ConfigError:
    leaf = key.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(leaf, known, n=1)
    hint = f"; did you mean '{key.rsplit('.', 1)[0] + '.' if '.' in key else ''}{close[0]}'?" if close else ""
    return ConfigError(f"unknown config key '{key}'{hint} Known keys here: {', '.join(known)}")


def _build(cls: type, data: Any, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"[{prefix}] must be a table of keys, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            raise _unknown(f"{prefix}.{key}" if prefix else key, list(fields))
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if f.metadata.get("kind") == "section":
            kwargs[name] = _build(f.default_factory, data.get(name, {}), key)  # type: ignore[misc]
        elif name in data:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            kwargs[name] = _convert(key, data[name], default, dict(f.metadata))
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            kwargs[name] = _convert(key, default, default, dict(f.metadata)) if default is not None else None
    return cls(**kwargs)


# ---------------------------------------------------------------- public API
def from_dict(data: dict) -> Config:
    """Build and validate a :class:`Config` from a parsed TOML document."""
    return _build(Config, data, "")


def load(path: str | Path | None = None) -> Config:
    """Read a TOML config file (``None``: the embedded defaults)."""
    if path is None:
        return Config()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {str(path)!r} does not exist; pass an existing file "
                          "(hil config --dump > my.toml writes one to start from)") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {str(path)!r}: {exc.strerror}") from None
    return loads(text, source=str(path))


def loads(text: str, source: str = "<string>") -> Config:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source} is not valid TOML: {exc}") from None
    return from_dict(data)


def to_dict(cfg: Any) -> dict:
    """The config as plain TOML-ready data (tuples become lists; None values are left out)."""
    out: dict = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif v is not None:
            out[f.name] = _plain(v)
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    return v


_OVERRIDE = re.compile(r"^([a-z_][a-z0-9_.]*?)(?:\[(\d+)\])?$")


def parse_value(text: str) -> Any:
    """Parse the right-hand side of ``key=value`` as TOML, falling back to a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def with_overrides(cfg: Config, overrides: dict[str, Any], n_joints: int | None = None,
                   joint_defaults: dict[str, Any] | None = None) -> Config:
    """Apply ``{"controller.kp[2]": 120, "link.delay_ms": 10}`` to a config.

    ``[i]`` selects joint i (1-based) of a per-joint key; the other joints keep their value,
    which requires ``n_joints`` when the key is still a scalar, and ``joint_defaults[key]``
    (the robot's default vector) when it is unset.
    """
    data = to_dict(cfg)
    for raw_key, value in overrides.items():
        m = _OVERRIDE.match(raw_key.strip())
        if not m:
            raise ConfigError(f"override key {raw_key!r} is not of the form section.key or "
                              "section.key[joint]")
        key, index = m.group(1), m.group(2)
        parts = key.split(".")
        node: Any = data
        cls: Any = Config
        for depth, part in enumerate(parts):
            fields = {f.name: f for f in dataclasses.fields(cls)}
            if part not in fields:
                raise _unknown(".".join(parts[:depth + 1]), list(fields))
            f = fields[part]
            if f.metadata.get("kind") == "section":
                if depth == len(parts) - 1:
                    raise ConfigError(f"override {raw_key!r} names a section; name a key in it")
                cls = f.default_factory  # type: ignore[assignment]
                node = node.setdefault(part, {})
                continue
            if depth != len(parts) - 1:
                raise ConfigError(f"override {raw_key!r}: '{part}' is a key, not a section")
            if index is None:
                node[part] = value
                break
            if f.metadata.get("kind") != "joints":
                raise ConfigError(f"override {raw_key!r}: [{index}] selects a joint, but "
                                  f"{key} is not a per-joint key")
            j = int(index)
            current = node.get(part)
            if isinstance(current, list):
                vec = list(current)
            elif current is None and joint_defaults and key in joint_defaults:
                vec = [float(v) for v in joint_defaults[key]]
            elif current is None:
                raise ConfigError(f"override {raw_key!r}: {key} has no value to start from; "
                                  "give the whole list")
            elif n_joints is None:
                raise ConfigError(f"override {raw_key!r}: {key} is not yet a per-joint list; "
                                  "give the whole list")
            else:
                vec = [current] * n_joints
            if not 1 <= j <= len(vec):
                raise ConfigError(f"override {raw_key!r}: joint {j} is out of range 1..{len(vec)}")
            vec[j - 1] = value
            node[part] = vec
    return from_dict(data)


def with_flags(cfg: Config, flags: dict[str, Any]) -> Config:
    """Apply command-line flags (``{"link.port": 5000, "link.mode": None, ...}``); None = unset."""
    overrides = {k: v for k, v in flags.items() if v is not None}
    return with_overrides(cfg, overrides) if overrides else cfg


def dumps(cfg: Config) -> str:
    """TOML text of a config, with each key's documentation as a comment."""
    lines: list[str] = []
    _dump_section(cfg, "", lines)
    return "\n".join(lines).strip() + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)  # pragma: no cover


def _dump_section(cfg: Any, prefix: str, lines: list[str]) -> None:
    subs = []
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.metadata.get("kind") == "section":
            subs.append((f, v))
            continue
        unit = f" [{f.metadata['unit']}]" if f.metadata.get("unit") else ""
        doc = f.metadata.get("doc", "")
        if v is None:
            lines.append(f"# {f.name} =   # {doc}{unit}")
        else:
            lines.append(f"{f.name} = {_toml_value(v)}   # {doc}{unit}")
    for f, v in subs:
        name = f"{prefix}.{f.name}" if prefix else f.name
        lines.append("")
        lines.append(f"[{name}]   # {(type(v).__doc__ or '').strip()}")
        _dump_section(v, name, lines)


def iter_keys(cls: type = Config, prefix: str = "") -> list[tuple[str, dict, Any]]:
    """Every leaf key as (dotted name, metadata, default) — for docs and ``--help``."""
    out = []
    for f in dataclasses.fields(cls):
        name = f"{prefix}.{f.name}" if prefix else f.name
        if f.metadata.get("kind") == "section":
            out += iter_keys(f.default_factory, name)  # type: ignore[arg-type]
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
            out.append((name, dict(f.metadata), default))
    return out


def joint_vector(value: Any, n: int, key: str, default: Any = None) -> tuple[float, ...]:
    """Resolve a per-joint value against the robot's joint count.

    ``value`` is a float (broadcast), a tuple (must have ``n`` entries) or ``None`` (use
    ``default``, itself a float or a sequence of ``n``).
    """
    if value is None:
        value = default
    if value is None:
        raise ConfigError(f"{key} is unset and the robot description has no default for it; "
                          f"set {key} to one value or a list of {n}")
    if isinstance(value, (int, float)):
        return (float(value),) * n
    value = tuple(float(v) for v in value)
    if len(value) != n:
        raise ConfigError(f"{key} has {len(value)} values, but the robot has {n} joints; give one "
                          f"value or a list of {n}")
    return value

