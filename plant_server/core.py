"""The plant core: the simulated arm as a pure step function (STYLE.md section 2).

No socket, no clock, no viewer: ``reset(q0, qd0, seed)`` and ``step(duty, dt_s)``. The TCP
server (plant_server.server) is a shell around it; the same core runs in-process for sweeps.

Physics per substep ``h = 1 / physics_rate_hz`` (default 5 kHz)::

    tau_act = actuator(duty)                      # saturating drive model (actuator.py)
    tau_net = tau_act - friction(qd) + stops(q, qd)
    qdd     = ABA(q, qd, tau_net)                 # Pinocchio, reflected rotor inertia on
    qd     += h qdd ;  q += h qd                  # semi-implicit (symplectic) Euler

(``integrator = "rk4"`` is available for comparison; see docs/benchmarks.md for the energy
drift of both on an unforced, frictionless arm.) With the brakes engaged (drives disabled and
``brake_on_disable``), every joint is held where it is.

The ``tau_nm`` a state reports is the actuator torque actually applied, averaged over the
last step, after saturation: what a joint torque sensor with an anti-alias filter reads.
Same seed and inputs give bit-identical states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hil_config.schema import Config, joint_vector
from robot_model import RobotModel

from plant_server.actuator import Actuator, ActuatorParams
from plant_server.friction import Friction, FrictionParams
from plant_server.stops import StopParams, stop_torque


# Bounds used to skip the end-stop check when no joint can reach a stop within a step.
_MAX_ACCEL_RAD_S2 = 2000.0
_STOP_MARGIN_RAD = 1e-3


@dataclass(frozen=True)
class ThermalParams:
    """Winding temperature: ``dT/dt = (i^2 R R_th - (T - T_amb)) / tau_th`` per joint."""

    ambient_c: float
    resistance_ohm: np.ndarray
    thermal_resistance_k_w: np.ndarray
    time_constant_s: np.ndarray


@dataclass(frozen=True)
class PlantParams:
    physics_rate_hz: float
    integrator: str
    actuator: ActuatorParams
    friction: FrictionParams
    stops: StopParams
    thermal: ThermalParams
    q_noise_std_rad: float = 0.0
    brake_on_disable: bool = False

    @classmethod
    def from_config(cls, cfg: Config, model: RobotModel) -> "PlantParams":
        """Resolve the [plant] section against the robot's drive data."""
        n, d, pc = model.n, model.drive, cfg.plant
        a = pc.actuator
        peak = np.array(joint_vector(a.peak_torque_nm, n, "plant.actuator.peak_torque_nm",
                                     d.peak_torque_nm))
        km = np.array(joint_vector(a.torque_constant_nm_a, n, "plant.actuator.torque_constant_nm_a",
                                   d.torque_constant_nm_a))
        g_abs = np.abs(np.asarray(d.gear_ratio, dtype=float))
        i_peak = peak / (g_abs * km)
        i_lim = np.array(joint_vector(a.current_limit_a, n, "plant.actuator.current_limit_a", i_peak))
        coul = np.asarray(d.coulomb_joint_nm, dtype=float)
        th = pc.thermal
        return cls(
            physics_rate_hz=pc.physics_rate_hz,
            integrator=pc.integrator,
            actuator=ActuatorParams(peak, km, g_abs, i_lim, a.electrical_lag_s),
            friction=FrictionParams(
                model=pc.friction,
                viscous_nms_rad=np.asarray(d.viscous_joint_nms_rad, dtype=float),
                coulomb_pos_nm=np.abs(coul[:, 0]),
                coulomb_neg_nm=np.abs(coul[:, 1]),
                smoothing_rad_s=pc.coulomb_smoothing_rad_s,
                sigma0_nm_rad=pc.lugre.sigma0_nm_rad,
                sigma1_nms_rad=pc.lugre.sigma1_nms_rad,
                stribeck_rad_s=pc.lugre.stribeck_velocity_rad_s,
                static_ratio=pc.lugre.static_ratio),
            stops=StopParams(model.qlim_rad[:, 0].copy(), model.qlim_rad[:, 1].copy(),
                             pc.hard_stop_stiffness_nm_rad, pc.hard_stop_damping_nms_rad),
            thermal=ThermalParams(
                th.ambient_c,
                np.array(joint_vector(th.resistance_ohm, n, "plant.thermal.resistance_ohm",
                                      d.winding_resistance_ohm)),
                np.array(joint_vector(th.thermal_resistance_k_w, n,
                                      "plant.thermal.thermal_resistance_k_w", d.thermal_resistance_k_w)),
                np.array(joint_vector(th.time_constant_s, n, "plant.thermal.time_constant_s",
                                      d.thermal_time_constant_s))),
            q_noise_std_rad=pc.q_noise_std_rad,
            brake_on_disable=pc.brake_on_disable,
        )


def _stable_stops(params: "PlantParams", model: RobotModel, h: float) -> "PlantParams":
    """Soften the end stops of joints too light for them at this step size.

    An explicit integrator is stable for a spring K on an inertia I while sqrt(K/I) h < 2 and
    for a damper D while D h / I < 2; the stops are limited to half of that (0.5 and 1.0)
    using each joint's smallest effective inertia 1/(M^-1)_jj at the zero pose. The PUMA560's
    stops are far inside these limits and unchanged; a light URDF wrist gets softer stops
    instead of a simulation that blows up when it reaches one.
    """
    import dataclasses

    try:
        minv = np.linalg.inv(model.inertia(np.zeros(model.n)))
        i_eff = 1.0 / np.diag(minv)
    except (np.linalg.LinAlgError, ValueError):  # pragma: no cover - degenerate model
        return params
    st = params.stops
    k = np.minimum(st.stiffness_nm_rad, (0.5 / h) ** 2 * i_eff)
    d = np.minimum(st.damping_nms_rad, 1.0 * i_eff / h)
    if np.all(k == st.stiffness_nm_rad) and np.all(d == st.damping_nms_rad):
        return params
    return dataclasses.replace(params, stops=dataclasses.replace(st, stiffness_nm_rad=k,
                                                                 damping_nms_rad=d))


class PlantDiverged(ValueError):
    """The simulation left the physical range (a joint angle beyond 1000 rad or not finite)."""


class PlantEnded(Exception):
    """A plant source has nothing more to give (a recording played to its end): the server
    stops in order, as on a shutdown request, and exits 0."""


MAX_ABS_Q_RAD = 1e3


@dataclass(frozen=True)
class PlantState:
    """Everything the plant knows after a step; arrays have shape ``(n,)``."""

    t_s: float
    q_rad: np.ndarray          # true joint angles
    qd_rad_s: np.ndarray       # true joint velocities
    q_meas_rad: np.ndarray     # what the sensors report (q plus noise, if configured)
    tau_nm: np.ndarray         # applied actuator torque, mean over the last step
    friction_nm: np.ndarray    # friction torque resisting motion, mean over the last step
    current_a: np.ndarray      # amplifier current at the end of the step
    temperature_c: np.ndarray  # winding temperature
    drives_enabled: bool
    braked: bool


class Plant:
    """The simulated arm. ``model`` is the TRUE robot (payload included, armature on)."""

    def __init__(self, model: RobotModel, params: PlantParams) -> None:
        self.model = model
        self.p = params
        self.n = model.n
        self._pm = model.pin_model
        self._pd = model.new_data()
        self.h = 1.0 / params.physics_rate_hz
        self.actuator = Actuator(params.actuator)
        self.friction = Friction(params.friction)
        if params.integrator not in ("semi_implicit_euler", "rk4"):
            raise ValueError(f"integrator {params.integrator!r}: expected 'semi_implicit_euler' or 'rk4'")
        self._substep = self._euler if params.integrator == "semi_implicit_euler" else self._rk4
        self._fast = params.integrator == "semi_implicit_euler" and params.friction.model != "lugre"
        self.p = _stable_stops(params, model, self.h)
        self.drives_enabled = False
        self.q = np.zeros(self.n)
        self.v = np.zeros(self.n)
        self.t_s = 0.0
        self.temperature_c = np.full(self.n, params.thermal.ambient_c)
        self._rng = np.random.default_rng(0)
        self._duty = np.zeros(self.n)
        self._last: PlantState | None = None

    # ------------------------------------------------------------------ API
    def reset(self, q0, qd0=None, seed: int = 0) -> PlantState:
        """Put the arm at rest (or at ``qd0``) at ``q0``, drives disabled, time zero."""
        q0 = np.array(q0, dtype=np.float64)
        if q0.shape != (self.n,) or not np.isfinite(q0).all():
            raise ValueError(f"q0 must be {self.n} finite joint angles in rad, got {q0!r}")
        self.q = q0.copy()
        self.v = np.zeros(self.n) if qd0 is None else np.array(qd0, dtype=np.float64).reshape(self.n)
        self.t_s = 0.0
        self.temperature_c = np.full(self.n, self.p.thermal.ambient_c)
        self._rng = np.random.default_rng(seed)
        self.actuator.reset()
        self.friction.reset()
        self.drives_enabled = False
        self._duty = np.zeros(self.n)
        zero = np.zeros(self.n)
        self._last = self._state(zero, zero)
        return self._last

    @property
    def state(self) -> PlantState:
        assert self._last is not None, "call reset() first"
        return self._last

    def set_drives(self, enabled: bool) -> None:
        """Enable or disable the drives (disabled: no current; brakes if configured)."""
        self.drives_enabled = bool(enabled)
        self.actuator.command(self._duty, self.drives_enabled)

    @property
    def braked(self) -> bool:
        return self.p.brake_on_disable and not self.drives_enabled

    def step(self, duty: np.ndarray, dt_s: float, *, switch_substeps: int = 0) -> PlantState:
        """Advance ``dt_s`` with ``duty`` (n,) in [-1, 1] on the drives.

        The previous duty stays on the drives for the first ``switch_substeps`` substeps:
        that is how the firmware's sensor + compute + actuation latency lands inside the
        period (lockstep). ``dt_s`` is split into equal substeps no longer than
        ``1 / physics_rate_hz``. The caller validates ``duty``.
        """
        n_sub = max(1, int(math.ceil(dt_s / self.h - 1e-9)))
        h = dt_s / n_sub
        act = self.actuator
        lag = act.p.electrical_lag_s > 0.0
        braked = self.braked
        stops = self._stops_needed(dt_s)
        if not (lag or braked or stops) and self._fast:
            return self._step_fast(duty, dt_s, n_sub, h, switch_substeps)
        tau_sum = np.zeros(self.n)
        fric_sum = np.zeros(self.n)
        i2_sum = np.zeros(self.n)
        tau = act.torque(h) if not lag else None
        for s in range(n_sub):
            if s == switch_substeps:
                self._duty = duty
                act.command(duty, self.drives_enabled)
                if not lag:
                    tau = act.torque(h)
            if lag:
                tau = act.torque(h)
            tau_sum += tau
            i2_sum += act.current_a * act.current_a
            if braked:
                self.v[:] = 0.0
                continue
            fric_sum += self._substep(tau, h, stops)
        self.t_s += dt_s
        self._thermal(i2_sum / n_sub, dt_s)
        self._check_finite()
        self._last = self._state(tau_sum / n_sub, fric_sum / n_sub)
        return self._last

    def _check_finite(self) -> None:
        if not np.abs(self.q).max() < MAX_ABS_Q_RAD or not np.isfinite(self.v).all():
            j = int(np.argmax(~(np.abs(self.q) < MAX_ABS_Q_RAD) | ~np.isfinite(self.v)))
            raise PlantDiverged(
                f"the simulation diverged at t = {self.t_s:.4f} s: joint {j + 1} q = {self.q[j]:.3g} "
                f"rad, qd = {self.v[j]:.3g} rad/s; the physics step (1/{self.p.physics_rate_hz:g} s) "
                "is too long for this model or the commanded torques: raise plant.physics_rate_hz "
                "or lower the gains")

    def _step_fast(self, duty: np.ndarray, dt_s: float, n_sub: int, h: float, switch: int
                   ) -> PlantState:
        """The common case, inlined: semi-implicit Euler, no electrical lag, no brake, no
        joint near a stop, stateless friction. Same arithmetic as the general path (the
        tests hold both to the same results), a third of the Python overhead."""
        act = self.actuator
        tau_old = act.torque(h)
        i2_old = act.current_a * act.current_a
        self._duty = duty
        act.command(duty, self.drives_enabled)
        tau_new = act.torque(h)
        sw = min(max(switch, 0), n_sub)
        aba, pm, pd = pin.aba, self._pm, self._pd
        friction = self.friction.torque
        q, v = self.q, self.v
        fric_sum = np.zeros(self.n)
        for s in range(n_sub):
            tau = tau_old if s < sw else tau_new
            f = friction(v, h)
            v += h * aba(pm, pd, q, v, tau - f)
            q += h * v
            fric_sum += f
        self.t_s += dt_s
        self._check_finite()
        w_old = sw / n_sub
        i2_mean = w_old * i2_old + (1.0 - w_old) * act.current_a * act.current_a
        self._thermal(i2_mean, dt_s)
        self._last = self._state(w_old * tau_old + (1.0 - w_old) * tau_new, fric_sum / n_sub)
        return self._last

    def _stops_needed(self, dt_s: float) -> bool:
        """Can any joint reach an end stop within ``dt_s``? (skips the check on the fast path)"""
        st = self.p.stops
        room = min(float((st.q_max_rad - self.q).min()), float((self.q - st.q_min_rad).min()))
        reach = (float(np.abs(self.v).max()) + _MAX_ACCEL_RAD_S2 * dt_s) * dt_s
        return room <= reach + _STOP_MARGIN_RAD

    def energy_j(self) -> float:
        """Kinetic (incl. reflected rotor inertia) plus potential energy, for drift checks."""
        m = pin.crba(self._pm, self._pd, self.q)
        m = np.triu(m) + np.triu(m, 1).T
        return float(0.5 * self.v @ m @ self.v + pin.computePotentialEnergy(self._pm, self._pd, self.q))

    # ------------------------------------------------------------------ physics
    def _accel(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray, stops: bool) -> np.ndarray:
        if stops:
            stop = stop_torque(q, v, self.p.stops)
            if stop is not None:
                tau = tau + stop
        return pin.aba(self._pm, self._pd, q, v, tau)

    def _euler(self, tau_act: np.ndarray, h: float, stops: bool) -> np.ndarray:
        f = self.friction.torque(self.v, h)
        a = self._accel(self.q, self.v, tau_act - f, stops)
        self.v += h * a
        self.q += h * self.v
        return f

    def _rk4(self, tau_act: np.ndarray, h: float, stops: bool) -> np.ndarray:
        f = self.friction.torque(self.v, h)  # friction state advanced once per substep
        tau = tau_act - f
        q, v = self.q, self.v
        a1 = self._accel(q, v, tau, stops).copy()
        v2 = v + 0.5 * h * a1
        a2 = self._accel(q + 0.5 * h * v, v2, tau, stops).copy()
        v3 = v + 0.5 * h * a2
        a3 = self._accel(q + 0.5 * h * v2, v3, tau, stops).copy()
        v4 = v + h * a3
        a4 = self._accel(q + h * v3, v4, tau, stops).copy()
        self.q = q + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4)
        self.v = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        return f

    def _thermal(self, i2_mean: np.ndarray, dt_s: float) -> None:
        th = self.p.thermal
        t_ss = th.ambient_c + i2_mean * th.resistance_ohm * th.thermal_resistance_k_w
        self.temperature_c = t_ss + (self.temperature_c - t_ss) * np.exp(-dt_s / th.time_constant_s)

    def _state(self, tau: np.ndarray, fric: np.ndarray) -> PlantState:
        q = self.q.copy()
        if self.p.q_noise_std_rad > 0.0:
            q_meas = q + self._rng.normal(0.0, self.p.q_noise_std_rad, self.n)
        else:
            q_meas = q
        return PlantState(self.t_s, q, self.v.copy(), q_meas, tau, fric,
                          self.actuator.current_a.copy(), self.temperature_c.copy(),
                          self.drives_enabled, self.braked)
