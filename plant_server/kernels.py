"""The plant's substep arithmetic, compiled: plant_server.core's ``Plant.step`` runs on these.

A control step of the default plant is five substeps of a few operations on arrays of six;
as numpy, each operation costs its call overhead (0.5-2 us), not its arithmetic. Here the
arithmetic of one stretch between two Pinocchio calls is one compiled call over the plant's
work array, and ``Plant.step``'s loop is

    np.tanh (friction) -> substep_forces -> pinocchio.aba -> euler_update

(plus ``fast_begin`` / ``general_drive`` for the drives and ``*_end`` for the step's means,
the winding temperature and the divergence check). Pinocchio still does every rigid-body
computation. The formulas are the components' own (``actuator.current_command``,
``friction.viscous_coulomb_nm``, ``stops.joint_stop_nm``, ``winding_temperature_c`` here):
each kernel loops over the joints and performs exactly the numpy code's IEEE operations in
its order (no fastmath, nothing reassociated), so the compiled plant is bit-identical to the
numpy one (hil_tests/plant_server/test_kernels.py; the reference traces hold the whole loop
to it). Two functions stay numpy's because compiled code would call the C library's
version, which differs from numpy's SIMD one in the last bit: ``np.tanh`` (once per substep)
and the thermal decay ``np.exp(-dt / tau_th)`` (once per step length, by the caller).

With the Pinocchio shim (hil_jit.pinocchio) and numpy's own tanh loop (hil_jit.numpy_loops:
the function numpy calls for ``np.tanh``, called from compiled code), a whole step is one
call, ``fast_step_shim`` or ``general_step_shim``: the same kernels in the same order as the
loop of calls above, without returning to Python per substep. Without either, ``Plant.step``
runs that loop (``np.tanh`` from Python), with the same results bit for bit
(hil_tests/test_numpy_loops.py, hil_tests/test_pinocchio_shim.py).

The kernels work on ``q``, ``v``, ``tnet`` (n,) (arrays of their own: Pinocchio's binding
takes them 0.5 us faster than views), the work array ``w`` (ROWS, n) with the rest of the
state (rows CUR, ICMD, TEMP: the actuator's current and command, the winding temperature are
views of it) and the step's intermediates, and ``p`` (PARAM_ROWS, n), the per-joint
parameters. The first STATE_ROWS rows of ``w`` are what a ``PlantState`` reports (the
``*_end`` kernels copy q and v there), copied in one block.
"""

from __future__ import annotations

import math

import numpy as np

from hil_jit import compiling_notice, jit, numba
from hil_jit.numpy_loops import np_tanh
from hil_jit.pinocchio import shim_aba
from plant_server import actuator as _actuator, friction as _friction, stops as _stops
from plant_server.actuator import current_command, lag_step
from plant_server.friction import viscous_coulomb_nm
from plant_server.stops import joint_stop_nm

# work array rows; the first STATE_ROWS are the reported state, in PlantState's order
Q, V, TAU_OUT, FRIC_OUT, CUR, TEMP = range(6)
STATE_ROWS = 6
(ICMD, TAU_OLD, TAU_NEW, I2_OLD, FSUM, F, TNET, U, TH, TAU_SUM, I2_SUM,
 DECAY_T, ACC) = range(6, 19)
TAU = TAU_OLD            # the general path's torque over the current substep
ROWS = 19

# parameter rows
(I_PEAK, I_LIM, NM_PER_A, VISCOUS, COULOMB_POS, COULOMB_NEG, Q_MIN, Q_MAX, K_STOP, D_STOP,
 RES, RTH) = range(12)
PARAM_ROWS = 12

MAX_ABS_Q_RAD = 1e3


@jit
def winding_temperature_c(temp: float, i2: float, ambient: float, res: float, rth: float,
                          decay: float) -> float:
    """One joint's winding temperature after a step at mean square current ``i2``
    (core.ThermalParams): ``T_ss + (T - T_ss) decay``, ``T_ss = T_amb + i2 R R_th``,
    ``decay = exp(-dt / tau_th)``."""
    t_ss = ambient + i2 * res * rth
    return t_ss + (temp - t_ss) * decay


@jit
def finite(q, v) -> bool:
    """Every ``|q| < MAX_ABS_Q_RAD`` and every ``v`` finite."""
    for j in range(q.shape[0]):
        if not (abs(q[j]) < MAX_ABS_Q_RAD) or not math.isfinite(v[j]):
            return False
    return True


@jit
def stops_needed(p, q, v, dt_s: float, max_accel: float, margin: float) -> bool:
    """Can a joint reach an end stop within ``dt_s``: ``room <= (max|v| + A dt) dt + margin``
    with numpy's NaN rules (a NaN angle or velocity: no)."""
    n = q.shape[0]
    above = math.inf
    below = math.inf
    vmax = -math.inf
    for j in range(n):   # numpy's min / max: a NaN wins
        a = p[Q_MAX, j] - q[j]
        b = q[j] - p[Q_MIN, j]
        s = abs(v[j])
        if a < above or a != a:
            above = a if above == above else above
        if b < below or b != b:
            below = b if below == below else below
        if s > vmax or s != s:
            vmax = s if vmax == vmax else vmax
    room = below if below < above else above   # Python's min(above, below)
    reach = (vmax + max_accel * dt_s) * dt_s
    return room <= reach + margin


@jit
def command(w, p, duty, enabled: bool) -> None:
    """Actuator.command: latch the duty's current command; disabled drives carry none."""
    for j in range(w.shape[1]):
        if enabled:
            w[ICMD, j] = current_command(duty[j], p[I_PEAK, j], p[I_LIM, j])
        else:
            w[ICMD, j] = 0.0
            w[CUR, j] = 0.0


@jit
def fast_begin(w, p, v, duty, enabled: bool, inv_eps: float) -> None:
    """The fast path's drives: the torque before (``TAU_OLD``, ``I2_OLD``) and after
    (``TAU_NEW``) latching ``duty`` (no electrical lag: the current is the command)."""
    n = w.shape[1]
    for j in range(n):
        w[CUR, j] = w[ICMD, j]
        w[TAU_OLD, j] = w[CUR, j] * p[NM_PER_A, j]
        w[I2_OLD, j] = w[CUR, j] * w[CUR, j]
    command(w, p, duty, enabled)
    for j in range(n):
        w[CUR, j] = w[ICMD, j]
        w[TAU_NEW, j] = w[CUR, j] * p[NM_PER_A, j]
        w[FSUM, j] = 0.0
        w[U, j] = v[j] * inv_eps


@jit
def general_begin(w, p, v, lag: bool, inv_eps: float) -> None:
    """The general path's start: sums to zero; without lag the torque of the held command."""
    for j in range(w.shape[1]):
        w[TAU_SUM, j] = 0.0
        w[I2_SUM, j] = 0.0
        w[FSUM, j] = 0.0
        if not lag:
            w[CUR, j] = w[ICMD, j]
            w[TAU, j] = w[CUR, j] * p[NM_PER_A, j]
        w[U, j] = v[j] * inv_eps


@jit
def general_drive(w, p, v, duty, switch: bool, enabled: bool, lag: bool, decay: float,
                  braked: bool) -> None:
    """One substep's drives (``switch``: latch ``duty`` now): the torque ``TAU`` over the
    substep, its sums; braked joints held (``v = 0``)."""
    if switch:
        command(w, p, duty, enabled)
    for j in range(w.shape[1]):
        if switch and not lag:
            w[CUR, j] = w[ICMD, j]
            w[TAU, j] = w[CUR, j] * p[NM_PER_A, j]
        if lag:
            w[CUR, j] = lag_step(w[ICMD, j], w[CUR, j], decay)
            w[TAU, j] = w[CUR, j] * p[NM_PER_A, j]
        w[TAU_SUM, j] += w[TAU, j]
        w[I2_SUM, j] += w[CUR, j] * w[CUR, j]
        if braked:
            v[j] = 0.0


@jit
def substep_forces(w, p, q, v, tnet, tau_row: int, friction: bool, stops: bool) -> None:
    """Friction ``F`` (from ``TH`` = np.tanh(v / v_eps)) and the net torque for the ABA,
    ``TNET = tau - F (+ stop)``."""
    for j in range(w.shape[1]):
        f = 0.0
        if friction:
            f = viscous_coulomb_nm(v[j], w[TH, j], p[VISCOUS, j], p[COULOMB_POS, j],
                                   p[COULOMB_NEG, j])
        w[F, j] = f
        t = w[tau_row, j] - f
        if stops:
            t = t + joint_stop_nm(q[j], v[j], p[Q_MIN, j], p[Q_MAX, j], p[K_STOP, j],
                                  p[D_STOP, j])
        tnet[j] = t


@jit
def euler_update(w, q, v, a, h: float, inv_eps: float) -> None:
    """Semi-implicit Euler with the ABA's ``a``: ``v += h a; q += h v``; the friction sum;
    the next substep's tanh argument ``U = v / v_eps``."""
    for j in range(w.shape[1]):
        vj = v[j] + h * a[j]
        v[j] = vj
        q[j] = q[j] + h * vj
        w[FSUM, j] = w[FSUM, j] + w[F, j]
        w[U, j] = vj * inv_eps


@jit
def substep_shim(w, p, q, v, tau_row: int, friction: bool, stops: bool, h: float,
                 inv_eps: float, dyn) -> None:
    """One substep after ``np.tanh`` in one call: :func:`substep_forces` into ``TNET``,
    Pinocchio's ABA through the shim (hil_jit.pinocchio; ``dyn`` its table: the bindings'
    results bit for bit) into ``ACC``, :func:`euler_update`. ``q``, ``v``: the plant's own
    arrays (contiguous, ``nv`` long)."""
    tnet = w[TNET]
    a = w[ACC]
    substep_forces(w, p, q, v, tnet, tau_row, friction, stops)
    shim_aba(dyn, q, v, tnet, a)
    euler_update(w, q, v, a, h, inv_eps)


@jit
def fast_step_shim(w, p, q, v, duty, enabled: bool, n_sub: int, switch: int, friction: bool,
                   h: float, inv_eps: float, ambient: float, dyn, tanh) -> bool:
    """A whole step of the fast path in one call: :func:`fast_begin`, ``n_sub`` substeps
    (numpy's ``np.tanh`` through its own loop, hil_jit.numpy_loops, ``tanh`` its table; then
    :func:`substep_shim`), :func:`fast_end`; False if diverged. The same operations, in the
    same order, as ``Plant._step_fast``'s loop of calls."""
    fast_begin(w, p, v, duty, enabled, inv_eps)
    u, th = w[U], w[TH]
    for s in range(n_sub):
        if friction:
            np_tanh(tanh, u, th)
        substep_shim(w, p, q, v, TAU_OLD if s < switch else TAU_NEW, friction, False, h,
                     inv_eps, dyn)
    return fast_end(w, p, q, v, n_sub, switch, ambient)


@jit
def general_step_shim(w, p, q, v, duty, switch: int, enabled: bool, lag: bool, decay: float,
                      braked: bool, n_sub: int, friction: bool, stops: bool, h: float,
                      inv_eps: float, ambient: float, dyn, tanh) -> bool:
    """A whole step of the general path in one call (``Plant._step_general``'s loop of
    calls): :func:`general_begin`, per substep :func:`general_drive` then (not braked)
    numpy's tanh and :func:`substep_shim`, :func:`general_end`; False if diverged."""
    general_begin(w, p, v, lag, inv_eps)
    u, th = w[U], w[TH]
    for s in range(n_sub):
        general_drive(w, p, v, duty, s == switch, enabled, lag, decay, braked)
        if braked:
            continue
        if friction:
            np_tanh(tanh, u, th)
        substep_shim(w, p, q, v, TAU, friction, stops, h, inv_eps, dyn)
    return general_end(w, p, q, v, n_sub, ambient)


@jit
def fast_end(w, p, q, v, n_sub: int, switch: int, ambient: float) -> bool:
    """The fast path's step: False if diverged (nothing else done), else the means (weights
    ``switch / n_sub`` and the rest), the winding temperature and the state rows."""
    if not finite(q, v):
        return False
    w_old = switch / n_sub
    for j in range(w.shape[1]):
        i2 = w_old * w[I2_OLD, j] + (1.0 - w_old) * w[CUR, j] * w[CUR, j]
        w[TEMP, j] = winding_temperature_c(w[TEMP, j], i2, ambient, p[RES, j], p[RTH, j],
                                           w[DECAY_T, j])
        w[TAU_OUT, j] = w_old * w[TAU_OLD, j] + (1.0 - w_old) * w[TAU_NEW, j]
        w[FRIC_OUT, j] = w[FSUM, j] / n_sub
        w[Q, j] = q[j]
        w[V, j] = v[j]
    return True


@jit
def general_end(w, p, q, v, n_sub: int, ambient: float) -> bool:
    """The general path's step: the means of the sums, the winding temperature, the state
    rows; False if diverged."""
    for j in range(w.shape[1]):
        w[TAU_OUT, j] = w[TAU_SUM, j] / n_sub
        w[FRIC_OUT, j] = w[FSUM, j] / n_sub
        w[TEMP, j] = winding_temperature_c(w[TEMP, j], w[I2_SUM, j] / n_sub, ambient,
                                           p[RES, j], p[RTH, j], w[DECAY_T, j])
        w[Q, j] = q[j]
        w[V, j] = v[j]
    return finite(q, v)


# ----------------------------------------------------------------------------- compiling
_F = numba.float64
_W = numba.float64[:, ::1]
_A = numba.float64[::1]
# the duty as the wire decodes it (np.frombuffer: read-only), a type of its own for numba:
# left out, it compiles at the session's first command (a cold realtime plant then sends no
# frame for seconds and its controller drops the link)
_D = numba.types.Array(numba.float64, 1, "C", readonly=True)
SIGNATURES = {
    stops_needed: [(_W, _A, _A, _F, _F, _F)],
    fast_begin: [(_W, _W, _A, _A, numba.boolean, _F), (_W, _W, _A, _D, numba.boolean, _F)],
    general_begin: [(_W, _W, _A, numba.boolean, _F)],
    general_drive: [(_W, _W, _A, _A, numba.boolean, numba.boolean, numba.boolean, _F,
                     numba.boolean),
                    (_W, _W, _A, _D, numba.boolean, numba.boolean, numba.boolean, _F,
                     numba.boolean)],
    substep_forces: [(_W, _W, _A, _A, _A, numba.int64, numba.boolean, numba.boolean)],
    euler_update: [(_W, _A, _A, _A, _F, _F)],
    substep_shim: [(_W, _W, _A, _A, numba.int64, numba.boolean, numba.boolean, _F, _F,
                    numba.int64[::1])],
    fast_end: [(_W, _W, _A, _A, numba.int64, numba.int64, _F)],
    # (Plant.step passes them a writable duty: one signature each halves their compile)
    fast_step_shim: [(_W, _W, _A, _A, _A, numba.boolean, numba.int64, numba.int64,
                      numba.boolean, _F, _F, _F, numba.int64[::1], numba.int64[::1])],
    general_step_shim: [(_W, _W, _A, _A, _A, numba.int64, numba.boolean, numba.boolean, _F,
                         numba.boolean, numba.int64, numba.boolean, numba.boolean, _F, _F, _F,
                         numba.int64[::1], numba.int64[::1])],
    general_end: [(_W, _W, _A, _A, numba.int64, _F)],
    command: [(_W, _W, _A, numba.boolean), (_W, _W, _D, numba.boolean)],
    np_tanh: [(numba.int64[::1], _A, _A)],   # numpy_loops.tanh_loop's check calls it
}
# the components' array functions: the numpy path (RK4, LuGre) calls them
NUMPY_PATH_SIGNATURES = {
    _actuator._command_into: [(_A, _A, _A, _A), (_D, _A, _A, _A)],
    _actuator._lag_into: [(_A, _A, _F)],
    _friction._viscous_coulomb_into: [(_A, _A, _A, _A, _A, _A)],
    _stops._stop_into: [(_A, _A, _A, _A, _A, _A, _A)],
}
COMPILE_S = 7      # a cold compile of SIGNATURES on 2 vCPUs: 5.6-7.3 s with the one-call steps (of it 2.6 s; 2.6-4 s before)
_compiled: set[str] = set()


def compile_kernels(numpy_path: bool = False) -> None:
    """Compile (or load from the cache) every kernel for the plant's argument types, once per
    process (``numpy_path``: the components' functions too): the plant's first step then runs
    compiled code, not the compiler."""
    todo = [("kernels", SIGNATURES)] + ([("numpy path", NUMPY_PATH_SIGNATURES)] if numpy_path
                                        else [])
    todo = [(name, sigs) for name, sigs in todo if name not in _compiled]
    if not todo:
        return
    with compiling_notice("the plant kernels", COMPILE_S):
        for name, table in todo:
            for fn, sigs in table.items():
                for sig in sigs:
                    fn.compile(sig)
            _compiled.add(name)


def params_array(actuator, friction, stops, thermal, n: int) -> np.ndarray:
    """The per-joint parameter rows ``p`` from the plant's Actuator, FrictionParams,
    StopParams and ThermalParams."""
    p = np.zeros((PARAM_ROWS, n))
    for row, value in ((I_PEAK, actuator._i_peak), (I_LIM, actuator._i_lim),
                       (NM_PER_A, actuator._nm_per_a), (VISCOUS, friction.viscous_nms_rad),
                       (COULOMB_POS, friction.coulomb_pos_nm),
                       (COULOMB_NEG, friction.coulomb_neg_nm), (Q_MIN, stops.q_min_rad),
                       (Q_MAX, stops.q_max_rad), (K_STOP, stops.stiffness_nm_rad),
                       (D_STOP, stops.damping_nms_rad), (RES, thermal.resistance_ohm),
                       (RTH, thermal.thermal_resistance_k_w)):
        p[row] = value
    return p
