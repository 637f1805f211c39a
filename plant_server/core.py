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

The arithmetic between two Pinocchio calls runs compiled (plant_server.kernels: numba,
bit-identical to the numpy formulas of actuator.py, friction.py, stops.py and this module);
``integrator = "rk4"`` and the LuGre friction run as numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from hil_config.schema import Config, joint_vector
from robot_model import RobotModel

from hil_jit.numpy_loops import TABLE_SIZE, tanh_loop
from hil_jit.pinocchio import dynamics_for, prefetch as prefetch_shim
from plant_server import kernels as K
from plant_server.actuator import Actuator, ActuatorParams
from plant_server.friction import Friction, FrictionParams
from plant_server.stops import StopParams, stop_torque


# Bounds used to skip the end-stop check when no joint can reach a stop within a step.
_MAX_ACCEL_RAD_S2 = 2000.0
_STOP_MARGIN_RAD = 1e-3
_NO_TABLE = np.zeros(TABLE_SIZE, dtype=np.int64)   # friction off: no tanh to call
# Plant._state unpacks the state rows in this order
assert (K.Q, K.V, K.TAU_OUT, K.FRIC_OUT, K.CUR, K.TEMP) == tuple(range(K.STATE_ROWS))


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


MAX_ABS_Q_RAD = K.MAX_ABS_Q_RAD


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
        # the state and the step's intermediates (plant_server.kernels); the drives' current
        # and command and the winding temperature are views of its rows
        self._w = w = np.zeros((K.ROWS, self.n))
        self.q, self.v, self._tnet = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
        self.temperature_c = w[K.TEMP]
        self._u, self._th = w[K.U], w[K.TH]
        self.actuator = Actuator(params.actuator, w[K.CUR], w[K.ICMD])
        self.friction = Friction(params.friction)
        if params.integrator not in ("semi_implicit_euler", "rk4"):
            raise ValueError(f"integrator {params.integrator!r}: expected 'semi_implicit_euler' or 'rk4'")
        self._substep = self._euler if params.integrator == "semi_implicit_euler" else self._rk4
        # compiled: semi-implicit Euler with stateless friction (LuGre and RK4 run as numpy)
        self._compiled = (params.integrator == "semi_implicit_euler"
                          and params.friction.model != "lugre")
        self._friction_on = params.friction.model == "viscous_coulomb"
        self._inv_eps = self.friction._inv_eps
        self.p = _stable_stops(params, model, self.h)
        self._params = K.params_array(self.actuator, self.p.friction, self.p.stops, self.p.thermal,
                                      self.n)
        self._decay_dt: float | None = None
        self._substeps = (1, self.h)   # (substeps, their length) of a step of _decay_dt
        self.drives_enabled = False
        self.t_s = 0.0
        self.temperature_c[:] = params.thermal.ambient_c
        self._rng = np.random.default_rng(0)
        self._duty = np.zeros(self.n)
        self._last: PlantState | None = None
        if self._compiled:
            prefetch_shim()   # a first run: g++ builds the shim while numba compiles below
        K.compile_kernels(numpy_path=not self._compiled)
        # Pinocchio's ABA for the compiled substep (hil_jit.pinocchio); None: the binding's
        self._aba = dynamics_for(self._pm) if self._compiled else None
        # with it and numpy's tanh loop (hil_jit.numpy_loops), a whole step is one kernel call
        tanh = tanh_loop(self.n) if self._aba is not None and self._friction_on else None
        self._tanh = tanh.table if tanh is not None else None
        self._tanh_loop = tanh   # (owns what the table points to)
        self._one_call = self._aba is not None and (tanh is not None or not self._friction_on)

    # ------------------------------------------------------------------ API
    def reset(self, q0, qd0=None, seed: int = 0) -> PlantState:
        """Put the arm at rest (or at ``qd0``) at ``q0``, drives disabled, time zero."""
        q0 = np.array(q0, dtype=np.float64)
        if q0.shape != (self.n,) or not np.isfinite(q0).all():
            raise ValueError(f"q0 must be {self.n} finite joint angles in rad, got {q0!r}")
        self.q[:] = q0
        self.v[:] = 0.0 if qd0 is None else np.array(qd0, dtype=np.float64).reshape(self.n)
        self.t_s = 0.0
        self.temperature_c[:] = self.p.thermal.ambient_c
        self._rng = np.random.default_rng(seed)
        self.actuator.reset()
        self.friction.reset()
        self.drives_enabled = False
        self._duty = np.zeros(self.n)
        w = self._w
        w[K.Q], w[K.V], w[K.TAU_OUT], w[K.FRIC_OUT] = self.q, self.v, 0.0, 0.0
        return self._finish()

    @property
    def state(self) -> PlantState:
        assert self._last is not None, "call reset() first"
        return self._last

    def set_drives(self, enabled: bool) -> None:
        """Enable or disable the drives (disabled: no current; brakes if configured)."""
        self.drives_enabled = bool(enabled)
        if self._compiled:
            K.command(self._w, self._params, np.ascontiguousarray(self._duty, dtype=np.float64),
                      self.drives_enabled)
        else:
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
        if dt_s != self._decay_dt:   # numpy's exp (kernels module docstring), once per dt
            self._w[K.DECAY_T] = np.exp(-dt_s / self.p.thermal.time_constant_s)
            n = max(1, int(math.ceil(dt_s / self.h - 1e-9)))
            self._substeps = (n, dt_s / n)
            self._decay_dt = dt_s
        n_sub, h = self._substeps
        act = self.actuator
        lag = act.p.electrical_lag_s > 0.0
        braked = self.braked
        stops = self._stops_needed(dt_s)
        if self._compiled:
            duty_c = np.ascontiguousarray(duty, dtype=np.float64)
            if not duty_c.flags.writeable:   # (a decoded frame's): the one-call steps are
                duty_c = duty_c.copy()       # compiled for writable arrays only (cold start)
            if not (lag or braked or stops):
                return self._step_fast(duty, duty_c, dt_s, n_sub, h, switch_substeps)
            return self._step_general(duty, duty_c, dt_s, n_sub, h, switch_substeps, lag,
                                      braked, stops)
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
        w = self._w
        w[K.TAU_SUM], w[K.FSUM], w[K.I2_SUM] = tau_sum, fric_sum, i2_sum
        if not K.general_end(w, self._params, self.q, self.v, n_sub,
                             self.p.thermal.ambient_c):
            self._diverged()
        return self._finish()

    def _diverged(self) -> None:
        j = int(np.argmax(~(np.abs(self.q) < MAX_ABS_Q_RAD) | ~np.isfinite(self.v)))
        raise PlantDiverged(
            f"the simulation diverged at t = {self.t_s:.4f} s: joint {j + 1} q = {self.q[j]:.3g} "
            f"rad, qd = {self.v[j]:.3g} rad/s; the physics step (1/{self.p.physics_rate_hz:g} s) "
            "is too long for this model or the commanded torques: raise plant.physics_rate_hz "
            "or lower the gains")

    def _step_fast(self, duty: np.ndarray, duty_c: np.ndarray, dt_s: float, n_sub: int,
                   h: float, switch: int) -> PlantState:
        """The common case: semi-implicit Euler, no electrical lag, no brake, no joint near a
        stop, stateless friction. The torque is the old duty's for the first ``switch``
        substeps, then the new one's; the step's mean torque and square current are weighted
        by those counts (not summed, as on the general path: the tests hold both to the same
        results)."""
        self._duty = duty
        sw = min(max(switch, 0), n_sub)
        fr = self._friction_on
        if self._one_call:
            self.t_s += dt_s
            if not K.fast_step_shim(self._w, self._params, self.q, self.v, duty_c,
                                    self.drives_enabled, n_sub, sw, fr, h, self._inv_eps,
                                    self.p.thermal.ambient_c, self._aba.table,
                                    self._tanh if fr else _NO_TABLE):
                self._diverged()
            return self._finish()
        w, p, inv_eps = self._w, self._params, self._inv_eps
        aba, pm, pd = pin.aba, self._pm, self._pd
        tanh, forces, update = np.tanh, K.substep_forces, K.euler_update
        q, v, u, th, tnet = self.q, self.v, self._u, self._th, self._tnet
        K.fast_begin(w, p, self.v, duty_c, self.drives_enabled, inv_eps)
        if self._aba is not None:
            one, dyn = K.substep_shim, self._aba.table
            for s in range(n_sub):
                if fr:
                    tanh(u, out=th)
                one(w, p, q, v, K.TAU_OLD if s < sw else K.TAU_NEW, fr, False, h, inv_eps, dyn)
        else:
            for s in range(n_sub):
                if fr:
                    tanh(u, out=th)
                forces(w, p, q, v, tnet, K.TAU_OLD if s < sw else K.TAU_NEW, fr, False)
                update(w, q, v, aba(pm, pd, q, v, tnet), h, inv_eps)
        self.t_s += dt_s
        if not K.fast_end(w, p, q, v, n_sub, sw, self.p.thermal.ambient_c):
            self._diverged()
        return self._finish()

    def _step_general(self, duty: np.ndarray, duty_c: np.ndarray, dt_s: float, n_sub: int,
                      h: float, switch: int, lag: bool, braked: bool, stops: bool
                      ) -> PlantState:
        """Semi-implicit Euler with an electrical lag, the brakes or a joint near a stop: the
        drives advance every substep, the step reports the means of the substeps' sums."""
        w, p, inv_eps = self._w, self._params, self._inv_eps
        decay = math.exp(-h / self.actuator.p.electrical_lag_s) if lag else 0.0
        enabled, fr = self.drives_enabled, self._friction_on
        aba, pm, pd = pin.aba, self._pm, self._pd
        q, v, u, th, tnet = self.q, self.v, self._u, self._th, self._tnet
        shim = self._aba
        if self._one_call:
            if 0 <= switch < n_sub:
                self._duty = duty
            self.t_s += dt_s
            if not K.general_step_shim(w, p, q, v, duty_c, switch, enabled, lag, decay, braked,
                                       n_sub, fr, stops, h, inv_eps, self.p.thermal.ambient_c,
                                       shim.table, self._tanh if fr else _NO_TABLE):
                self._diverged()
            return self._finish()
        K.general_begin(w, p, v, lag, inv_eps)
        for s in range(n_sub):
            if s == switch:
                self._duty = duty
            K.general_drive(w, p, v, duty_c, s == switch, enabled, lag, decay, braked)
            if braked:
                continue
            if fr:
                np.tanh(u, out=th)
            if shim is not None:
                K.substep_shim(w, p, q, v, K.TAU, fr, stops, h, inv_eps, shim.table)
                continue
            K.substep_forces(w, p, q, v, tnet, K.TAU, fr, stops)
            K.euler_update(w, q, v, aba(pm, pd, q, v, tnet), h, inv_eps)
        self.t_s += dt_s
        if not K.general_end(w, p, q, v, n_sub, self.p.thermal.ambient_c):
            self._diverged()
        return self._finish()

    def _stops_needed(self, dt_s: float) -> bool:
        """Can any joint reach an end stop within ``dt_s``? (skips the check on the fast path)"""
        return K.stops_needed(self._params, self.q, self.v, dt_s, _MAX_ACCEL_RAD_S2,
                              _STOP_MARGIN_RAD)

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
        q[:] = q + h / 6.0 * (v + 2 * v2 + 2 * v3 + v4)
        v[:] = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        return f

    def _finish(self) -> PlantState:
        self._last = self._state()
        return self._last

    def _state(self) -> PlantState:
        """The state rows (kernels.STATE_ROWS) copied in one block."""
        q, v, tau, fric, cur, temp = self._w[:K.STATE_ROWS].copy()   # (Q, V, ... TEMP: rows 0-5)
        if self.p.q_noise_std_rad > 0.0:
            q_meas = q + self._rng.normal(0.0, self.p.q_noise_std_rad, self.n)
        else:
            q_meas = q
        return PlantState(self.t_s, q, v, q_meas, tau, fric, cur, temp, self.drives_enabled,
                          self.braked)
