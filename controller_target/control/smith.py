"""Smith predictor for a known loop delay of d control ticks (seed 002 section 6.2).

A delay of d ticks between "command computed" and "its effect measured" (sensor, compute,
actuation, network; ``link.delay_ms`` each way) costs phase margin in the feedback loop. The
Smith predictor runs an undelayed internal model of the arm, driven by the torques actually
sent, and feeds back, for both q and qd,

    y_fb[k] = y_meas[k] + y_model[k] - y_model[k - d]

If the model is exact, ``y_meas[k] = y_model[k - d]`` and the loop sees ``y_model[k]``, the
undelayed output: the delay leaves the loop. Any model error shows up in ``y_meas[k] -
y_model[k - d]`` and is fed back like a disturbance.

Internal model (:class:`NominalDynamics`): the firmware's NOMINAL robot model (its
``RobotModel.nominal(...)``, with the armature Jm G^2 when that model has it) with its
nominal viscous and Coulomb friction, the Coulomb term tanh-regularised with the plant's
smoothing velocity ``plant.coulomb_smoothing_rad_s``:

    F(qd)   = B qd + Tc(sign qd) tanh(qd / v_eps)          (resists motion)
    qdd     = M(q)^-1 (tau - F(qd) - C(q, qd) qd - g(q))   (``model.accel(q, qd, tau - F)``)

integrated over one control period per tick, the torque held, in ``substeps`` semi-implicit
Euler steps (``qd += h qdd; q += h qd``; 5 substeps of 0.2 ms at 1 kHz by default, as the
plant's 5 kHz physics: the stiff regularised Coulomb slope Tc / v_eps needs them).

Drift correction. An open-loop model of a real arm drifts away from it (mass errors,
friction, a payload, the emulated actuation delay inside a period), and the model's M(q),
g(q) and friction are then evaluated at the wrong place, so its prediction gets worse the
longer it runs. Each tick the whole model trajectory, its current state AND its stored
history, is shifted by

    delta = L (y_meas[k] - y_model[k - d])          (q and qd, gain L per tick)

Shifting the history with the state keeps ``y_model[k] - y_model[k - d]`` unchanged, so the
correction never disturbs the fed-back signal directly; it only keeps the model where the
arm is, with the error shrinking by (1 - L) per tick. ``L = 0`` is the textbook predictor;
the default 0.05 per tick gives a 20-tick (20 ms at 1 kHz) time constant, slow next to the
loop, fast next to the drift.

Timing, per tick k: :meth:`SmithPredictor.update` first advances the model over the last
period with the torque sent at tick k - 1 (the joint torque the drives were told to apply:
``duty peak_torque`` after PWM quantisation and saturation), then forms y_fb from the
measurement of tick k. The first call (and the first after :meth:`~SmithPredictor.reset`)
initialises the model and its history from the measurement, the arm assumed at rest before.
With ``d = 0`` the predictor is a pass-through and runs no model.

Delay: ``controller.smith.delay_s``, or ``'auto'`` = 1.2 x the loop delay (the seed's
margin: "τ取实测值的1.2倍"); the firmware measures the round trip on the framed wire in
realtime and otherwise uses the configured one (firmware.py). The delay is a REAL number of
ticks d = n + f (0 <= f < 1), not rounded: the delayed model output is interpolated,

    y_model[k - d] = (1 - f) y_model[k - n] + f y_model[k - n - 1]

so a 0.15-tick delay (the seed's 125 us loop at 1 kHz, x 1.2) is modelled as 0.15 ticks
rather than rounded to a pass-through. Linear interpolation is a first-order fractional
delay: exact for signals linear over a tick, a gain error of ``1 - cos(w T / 2)``-order at
frequency w (1e-4 at 10 Hz, 1 kHz), negligible inside the loop's bandwidth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_jit import jit
from hil_jit.numpy_loops import np_tanh, tanh_loop
from hil_jit.pinocchio import dynamics_for, shim_aba

from controller_target.hal import ParameterError, joint_array, set_frozen, whole_number

AUTO_DELAY_FACTOR = 1.2  # seed 002 section 6.2: model 1.2 x the measured delay
MAX_DELAY_TICKS = 10_000


@dataclass(frozen=True)
class SmithParams:
    """delay_ticks: modelled loop delay d in ticks, a real number >= 0 (0 = pass-through;
    fractions interpolated, module docstring); period_s: control period [s]; substeps: model
    integration steps per period (>= 1); drift_gain: L per tick, [0, 1]."""

    delay_ticks: float
    period_s: float
    substeps: int = 5
    drift_gain: float = 0.05

    def __post_init__(self) -> None:
        d = self.delay_ticks
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not math.isfinite(d) \
                or d < 0 or d > MAX_DELAY_TICKS:
            raise ParameterError(f"delay_ticks = {d!r}: expected a delay of 0..{MAX_DELAY_TICKS} "
                                 "ticks (a real number; 0 turns the predictor off)")
        set_frozen(self, delay_ticks=float(d) if d != int(d) else int(d),
                   substeps=whole_number(self.substeps, "substeps", 1))
        if not (math.isfinite(self.period_s) and self.period_s > 0.0):
            raise ParameterError(f"period_s = {self.period_s!r}: expected a period > 0 s")
        if not (math.isfinite(self.drift_gain) and 0.0 <= self.drift_gain <= 1.0):
            raise ParameterError(f"drift_gain = {self.drift_gain!r}: expected a gain per tick "
                                 "in [0, 1] (0 = textbook predictor)")

    @classmethod
    def from_config(cls, smith: Any, period_s: float, loop_delay_s: float, substeps: int = 5,
                    drift_gain: float = 0.05) -> "SmithParams":
        """From ``[controller.smith]``: disabled -> d = 0 (pass-through); ``delay_s = 'auto'``
        -> d = 1.2 x ``loop_delay_s`` (the round-trip delay [s]) / T, a real number of ticks."""
        if not smith.enabled:
            ticks = 0
        elif smith.delay_s == "auto":
            ticks = fractional_ticks(AUTO_DELAY_FACTOR * loop_delay_s, period_s)
        else:
            ticks = fractional_ticks(float(smith.delay_s), period_s)
        return cls(delay_ticks=ticks, period_s=period_s, substeps=substeps,
                   drift_gain=drift_gain)


def fractional_ticks(delay_s: float, period_s: float) -> float:
    """``delay_s / period_s`` as a real number of ticks, snapped to a whole number within 1e-9
    (so 10 ms / 1 ms is exactly 10)."""
    ratio = delay_s / period_s
    return int(round(ratio)) if abs(ratio - round(ratio)) < 1e-9 * max(1.0, ratio) else ratio


@jit
def friction_j(qd: float, tanh_u: float, viscous: float, tc_pos: float, tc_neg: float) -> float:
    """One joint's ``F = B qd + Tc(sign qd) tanh_u``, ``tanh_u = np.tanh(qd / v_eps)``."""
    level = tc_pos if qd >= 0.0 else tc_neg
    return viscous * qd + level * tanh_u


@jit
def _friction_into(qd, tanh_u, viscous, tc_pos, tc_neg, out) -> None:
    for j in range(qd.shape[0]):
        out[j] = friction_j(qd[j], tanh_u[j], viscous[j], tc_pos[j], tc_neg[j])


@jit
def _net_torque_into(qd, tanh_u, viscous, tc_pos, tc_neg, tau, out) -> None:
    """``out = tau - F(qd)``, the torque the model's ABA gets."""
    for j in range(qd.shape[0]):
        out[j] = tau[j] - friction_j(qd[j], tanh_u[j], viscous[j], tc_pos[j], tc_neg[j])


@jit
def _euler_into(q, qd, a, h: float, inv_eps: float, u) -> None:
    """``qd += h a; q += h qd``; the next substep's tanh argument ``u = qd / v_eps``."""
    for j in range(q.shape[0]):
        qd[j] = qd[j] + h * a[j]
        q[j] = q[j] + h * qd[j]
        u[j] = qd[j] * inv_eps


@jit
def _substep_shim(q, qd, u, b, c_pos, c_neg, tau, net, a, h: float, inv_eps: float,
                  dyn) -> None:
    """One model substep after ``np.tanh(u)`` in one call: :func:`_net_torque_into`,
    Pinocchio's ABA through the shim (hil_jit.pinocchio: the bindings' results, bit for
    bit) into ``a``, :func:`_euler_into`. ``dyn``: the shim's table; ``q``, ``qd``,
    ``net``, ``a``: contiguous, ``n`` long (``advance`` makes them)."""
    _net_torque_into(qd, u, b, c_pos, c_neg, tau, net)
    shim_aba(dyn, q, qd, net, a)
    _euler_into(q, qd, a, h, inv_eps, u)


@jit
def _advance_shim(q, qd, u, b, c_pos, c_neg, tau, net, a, h: float, inv_eps: float,
                  substeps: int, dyn, tanh) -> None:
    """``advance``'s loop in one call: per substep numpy's ``np.tanh(u, out=u)`` through its
    own loop (hil_jit.numpy_loops; ``tanh`` its table) and :func:`_substep_shim`."""
    for _ in range(substeps):
        np_tanh(tanh, u, u)
        _substep_shim(q, qd, u, b, c_pos, c_neg, tau, net, a, h, inv_eps, dyn)


@jit
def _predict(q, qd, hist_q, hist_qd, i: int, whole: int, frac: float, drift: float, q_m, qd_m,
             q_fb, qd_fb) -> None:
    """SmithPredictor.update's bookkeeping after the model's step (``q``, ``qd`` its state,
    the history ring's oldest row ``i``): ``y_model[k - d]`` interpolated, the row written,
    the fed-back ``y_fb``, then the drift correction of the state and the whole history."""
    m = whole + 1
    for j in range(q.shape[0]):
        if whole == 0:                                        # y_model[k - n]
            qa, qda = q[j], qd[j]
        else:
            qa, qda = hist_q[(i + 1) % m, j], hist_qd[(i + 1) % m, j]
        qb, qdb = hist_q[i, j], hist_qd[i, j]                 # y_model[k - n - 1]
        q_old = (1.0 - frac) * qa + frac * qb                 # y_model[k - d]
        qd_old = (1.0 - frac) * qda + frac * qdb
        hist_q[i, j], hist_qd[i, j] = q[j], qd[j]             # y_model[k]
        q_fb[j] = q_m[j] + (q[j] - q_old)
        qd_fb[j] = qd_m[j] + (qd[j] - qd_old)
        if drift > 0.0:
            dq = drift * (q_m[j] - q_old)
            dqd = drift * (qd_m[j] - qd_old)
            q[j] = q[j] + dq
            qd[j] = qd[j] + dqd
            for r in range(m):
                hist_q[r, j] += dq
                hist_qd[r, j] += dqd


class NominalDynamics:
    """The nominal arm with friction: ``qdd = accel(q, qd, tau - F(qd))`` (module docstring).

    Also the firmware's hot-path Pinocchio calls on the nominal model, ``rne(q, qd, qdd)``
    and ``gravload(q)`` (as ``RobotModel``'s, without its argument and result checks: the
    firmware passes float64 (n,) arrays of finite values).

    model: a ``RobotModel`` (``accel``, ``n``); viscous_nms_rad: B (n,) [N m s/rad];
    coulomb_nm: (n, 2) Coulomb levels for qd > 0 and qd < 0 [N m] (signs ignored: the
    dataset's Tc- is negative); smoothing_rad_s: v_eps [rad/s] (> 0).
    """

    def __init__(self, model: Any, viscous_nms_rad: Any, coulomb_nm: Any,
                 smoothing_rad_s: float) -> None:
        n = int(model.n)
        self.model = model
        self.n = n
        self.viscous_nms_rad = joint_array(viscous_nms_rad, n, "viscous_nms_rad", "N m s/rad",
                                           min_value=0.0)
        c = np.abs(np.array(coulomb_nm, dtype=np.float64))
        if c.shape != (n, 2) or not np.isfinite(c).all():
            raise ParameterError(f"coulomb_nm must be a finite ({n}, 2) array of [Tc+, Tc-] "
                                 f"rows, got shape {c.shape}")
        self.coulomb_pos_nm, self.coulomb_neg_nm = c[:, 0].copy(), c[:, 1].copy()
        if not (math.isfinite(smoothing_rad_s) and smoothing_rad_s > 0.0):
            raise ParameterError(f"smoothing_rad_s = {smoothing_rad_s!r}: expected a velocity "
                                 "> 0 rad/s (plant.coulomb_smoothing_rad_s)")
        self.smoothing_rad_s = float(smoothing_rad_s)
        self._inv_eps = 1.0 / self.smoothing_rad_s
        # Hot path: Pinocchio's ABA on the model's own pin_model (payload and armature
        # included) with a private Data, skipping RobotModel.accel's argument checks; a model
        # without pin_model (a test fake) goes through its accel().
        # The same for the firmware's law: ``rne`` and ``gravload`` (the RobotModel methods'
        # Pinocchio calls on the same model: the same results, bit for bit).
        pin_model = getattr(model, "pin_model", None)
        #: the shim (hil_jit.pinocchio) on the same model, None without it: ``advance`` and
        #: the firmware's law kernel call Pinocchio through it
        self.shim = dynamics_for(pin_model) if pin_model is not None else None
        #: numpy's tanh loop for ``advance``'s kernel (hil_jit.numpy_loops), with the shim
        self._tanh = tanh_loop(self.n) if self.shim is not None else None
        if pin_model is not None:
            import pinocchio as pin

            data = model.new_data()
            self._accel = lambda q, qd, tau: pin.aba(pin_model, data, q, qd, tau)
            self.rne = lambda q, qd, qdd: pin.rnea(pin_model, data, q, qd, qdd)
            self.gravload = lambda q: pin.computeGeneralizedGravity(pin_model, data, q)
        else:
            self._accel = model.accel
            self.rne = getattr(model, "rne", None)
            self.gravload = getattr(model, "gravload", None)

    @classmethod
    def from_model(cls, model: Any, smoothing_rad_s: float,
                   friction: bool = True) -> "NominalDynamics":
        """From the nominal ``RobotModel`` and its drive data (``friction = False``: none)."""
        drive = model.drive
        k = 1.0 if friction else 0.0
        return cls(model, k * np.asarray(drive.viscous_joint_nms_rad),
                   k * np.asarray(drive.coulomb_joint_nm), smoothing_rad_s)

    def friction_nm(self, qd_rad_s: np.ndarray) -> np.ndarray:
        """F(qd) = B qd + Tc(sign qd) tanh(qd / v_eps) [N m] (n,), the torque resisting motion."""
        qd = np.asarray(qd_rad_s, dtype=np.float64)
        out = np.empty(qd.shape)
        _friction_into(qd, np.tanh(qd * self._inv_eps), self.viscous_nms_rad, self.coulomb_pos_nm,
                       self.coulomb_neg_nm, out)
        return out

    def advance(self, q_rad: np.ndarray, qd_rad_s: np.ndarray, tau_nm: np.ndarray,
                dt_s: float, substeps: int) -> tuple[np.ndarray, np.ndarray]:
        """Integrate ``dt_s`` with ``tau_nm`` held, in ``substeps`` semi-implicit Euler steps.

        Returns new ``(q, qd)`` arrays (the inputs are not modified).
        """
        h = dt_s / substeps
        q = np.array(q_rad, dtype=np.float64)
        qd = np.array(qd_rad_s, dtype=np.float64)
        tau = np.asarray(tau_nm, dtype=np.float64)
        if q.shape != (self.n,) or qd.shape != (self.n,) or tau.shape != (self.n,):
            raise ValueError(f"advance: q, qd and tau must have shape ({self.n},), got "
                             f"{q.shape}, {qd.shape}, {tau.shape}")
        accel, inv_eps = self._accel, self._inv_eps
        b, c_pos, c_neg = self.viscous_nms_rad, self.coulomb_pos_nm, self.coulomb_neg_nm
        u = qd * inv_eps
        net = np.empty(qd.shape)
        if self._tanh is not None:
            _advance_shim(q, qd, u, b, c_pos, c_neg, tau, net, np.empty(qd.shape), h, inv_eps,
                          substeps, self.shim.table, self._tanh.table)
            return q, qd
        if self.shim is not None:
            a, dyn = np.empty(qd.shape), self.shim.table
            for _ in range(substeps):
                np.tanh(u, out=u)    # numpy's tanh (controller_target/kernels.py)
                _substep_shim(q, qd, u, b, c_pos, c_neg, tau, net, a, h, inv_eps, dyn)
            return q, qd
        for _ in range(substeps):
            np.tanh(u, out=u)        # numpy's tanh (controller_target/kernels.py)
            _net_torque_into(qd, u, b, c_pos, c_neg, tau, net)
            _euler_into(q, qd, accel(q, qd, net), h, inv_eps, u)
        return q, qd


class SmithPredictor:
    """Smith predictor with drift correction over a :class:`NominalDynamics` model.

    ``update(q_meas, qd_meas, tau_sent)`` once per tick returns ``(q_fb, qd_fb)`` (n,) for
    the feedback law; see the module docstring for the law, the timing and the correction.
    """

    def __init__(self, dynamics: NominalDynamics, params: SmithParams) -> None:
        self.dynamics = dynamics
        self.params = params
        n, d = dynamics.n, params.delay_ticks
        self._whole = int(math.floor(d))
        self._frac = d - self._whole
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        # y_model[k - whole - 1 .. k - 1], oldest at index _i
        self._hist_q = np.zeros((self._whole + 1, n))
        self._hist_qd = np.zeros((self._whole + 1, n))
        self._i = 0
        self._started = False

    @property
    def delay_ticks(self) -> int:
        """The modelled delay d [ticks]."""
        return self.params.delay_ticks

    @property
    def model_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The model's current (q [rad], qd [rad/s]), copies, (n,) each."""
        return self._q.copy(), self._qd.copy()

    def reset(self) -> None:
        """Forget the model: the next :meth:`update` re-initialises it from the measurement."""
        self._started = False

    def update(self, q_meas_rad: Any, qd_meas_rad_s: Any,
               tau_sent_nm: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """One tick: advance the model with the torque sent last tick, return (q_fb, qd_fb).

        q_meas_rad, qd_meas_rad_s (n,): this tick's (delayed) measurement; tau_sent_nm (n,):
        the joint torque commanded at the previous tick [N m], ignored on the first call.
        """
        q_m = np.asarray(q_meas_rad, dtype=np.float64)
        qd_m = np.asarray(qd_meas_rad_s, dtype=np.float64)
        p = self.params
        d = p.delay_ticks
        if d == 0:
            return q_m.copy(), qd_m.copy()
        if not self._started:
            self._q, self._qd = q_m.copy(), qd_m.copy()
            self._hist_q[:] = q_m
            self._hist_qd[:] = qd_m
            self._i = 0
            self._started = True
        else:
            if tau_sent_nm is None:
                raise ParameterError("tau_sent_nm is None: after the first update the predictor "
                                     "needs the torque sent at the previous tick (zeros while "
                                     "the drives are off)")
            self._q, self._qd = self.dynamics.advance(self._q, self._qd, tau_sent_nm,
                                                      p.period_s, p.substeps)
        # y_model[k - d] from the history ring, y_fb, the drift correction (_predict)
        q_fb, qd_fb = np.empty(q_m.shape), np.empty(q_m.shape)
        _predict(self._q, self._qd, self._hist_q, self._hist_qd, self._i, self._whole, self._frac,
                 float(p.drift_gain), q_m, qd_m, q_fb, qd_fb)
        self._i = (self._i + 1) % (self._whole + 1)
        return q_fb, qd_fb


__all__ = ["AUTO_DELAY_FACTOR", "NominalDynamics", "SmithParams", "SmithPredictor"]
