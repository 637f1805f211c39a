"""The firmware tick's arithmetic, compiled: ``Firmware.tick`` runs its stages on these.

A tick of the default law is a few dozen operations on arrays of six; as numpy each one
costs its call overhead (0.3-2 us), not its arithmetic. Here each stretch between two
Pinocchio (or numpy tanh) calls is one compiled call:

    sense        counter registers, unwrapping, angle, velocity filter   (hal/)
    jerk_hold    the position loop's constant-jerk hold of the task loop's sample
    friction._velocity_into   v_c and v_c / v_s for the compensation     (control/friction.py)
                 -> np.tanh, model.gravload / rne (Pinocchio)
    law          feed-forward sum, thermal derating, PD, saturation, safety checks, PWM
                 (control/, thermal.py, safety.py, hal/pwm.py); ``finish`` the last three
                 alone after the PID law (numpy, not the default)
    actuate      the torque the drives apply and the winding estimate   (hal/pwm.py, thermal.py)
    put_row      the per-tick series row (keep_history)

and the Smith predictor's (control/smith.py): per model substep np.tanh -> _net_torque_into
-> pinocchio.aba -> _euler_into, then _predict (history ring, interpolation, drift); the
task loop's plan samples (reference.py ``_lerp_into``, 100 Hz).

The formulas are the components' own scalar functions (``pd_torque``, ``compensation_nm``,
``table_gain``, ``derating``, ``timer_count``, ``winding_estimate_c``, ``filtered_velocity``,
``counts_into``, ``unwrap_into``, the checks ``within`` / ``torque_within`` / ``below``),
which their public array functions (``pd_gravity``, ``friction_compensation``...) call too:
one definition each. Every kernel performs the numpy code's IEEE operations in its order
(no fastmath, nothing reassociated): the compiled firmware is bit-identical to the numpy
one (hil_tests/controller_target/test_kernels.py; the reference traces hold the closed loop
to it). ``np.tanh`` stays numpy's (compiled code would call libm's, which differs from
numpy's SIMD one in the last bit): ``law_dynamics`` and the Smith model's ``_advance_shim``
call numpy's own loop (hil_jit.numpy_loops) where it is available, else the firmware calls
``np.tanh`` between the kernels. The exponentials stay numpy's too, computed once per period
length (the velocity filter's alpha, the thermal decay).

The kernels work on the firmware's work array ``w`` (ROWS, n): the state carried from tick
to tick (velocity filter, winding temperatures, the torque sent) and intermediates, on the
parameter array ``p`` (PARAM_ROWS, n), and on the tick's output arrays, fresh every tick
(TickOutput's arrays are never written after the tick that made them).

Control flow with events and strings stays Python: ``law`` returns a status word (a check's
fast test failed, the torque is not finite) and the firmware builds the fault's message with
the safety module's check functions only when a bit says so (and lets ``torque_to_duty``
raise for a non-finite torque, as before).
"""

from __future__ import annotations

import math

from hil_jit import compiling_notice, jit, numba
from hil_jit.pinocchio import shim_gravity, shim_rnea
from controller_target.control.feedforward import coulomb_nm
from hil_jit.numpy_loops import np_tanh
from controller_target.control.friction import _velocity_into, compensation_nm, table_gain
from controller_target.control.pd import pd_torque
from controller_target.control.smith import (_advance_shim, _euler_into, _net_torque_into, _predict,
                                             _substep_shim)
from controller_target.reference import _lerp_into, _lerp_jerk_into, _quintic_rows
from controller_target.hal.encoder import counts_into, unwrap_into
from controller_target.hal.pwm import timer_count
from controller_target.hal.velocity import filtered_velocity
from controller_target.safety import below, torque_within, within
from controller_target.thermal import derating, winding_estimate_c

# work array rows
QPREV, V, TEMP, TAU_SENT, VC, U, TH, FF, LIMIT, TAU_UNSAT, QDD_REF, ZERO = range(12)
# law_dynamics: the computed-torque and gravity terms, g(q_ref), its contiguous inputs
CT_FF, G_FB, G_REF, IN_Q, IN_QD, IN_QDD, IN_QFB = range(12, 19)
ROWS = 19      # ZERO stays zero: the law's input for a term that is off

# parameter rows
(CPR, OFF_F, KP, KD, KF, VISCOUS, TC_POS, TC_NEG, TORQUE_LIMIT, ASSERT, SOFT_LO, SOFT_HI,
 INV_PEAK, I_PEAK, PEAK, HEAT, DECAY) = range(17)
PARAM_ROWS = 17

# law modes (bits)
CT, GRAVITY, COULOMB, FRICTION, PD = 1, 2, 4, 8, 16
# law status (bits)
TORQUE_FAULT, SOFT_LIMIT_FAULT, TEMP_FAULT, NOT_FINITE = 1, 2, 4, 8
CHECKS = TORQUE_FAULT | SOFT_LIMIT_FAULT | TEMP_FAULT

# the law's constants (the scalars array ``s``)
KF_THRESHOLD, TEMP_WARN, TEMP_LIMIT, COUNTS, DEADBAND, AMBIENT = range(6)
CONSTANTS = 6


@jit
def decode(w, p, pos, prev, offset, counts, q, qd, first_read: bool, first_vel: bool,
           dt: float, alpha: float) -> None:
    """The counter registers ``counts`` -> the unwrapped position, ``q = pos / cpr`` and the
    filtered velocity ``qd`` (0 on the first sample); the filter's state in ``w``."""
    unwrap_into(counts, prev, pos, offset, first_read)
    for j in range(q.shape[0]):
        qj = pos[j] / p[CPR, j]
        q[j] = qj
        v = 0.0 if first_vel else filtered_velocity(qj, w[QPREV, j], w[V, j], alpha, dt)
        w[V, j] = v
        qd[j] = v
        w[QPREV, j] = qj


@jit
def sense(w, p, q_frame, pos, prev, offset, counts, q, qd, first_read: bool, first_vel: bool,
          dt: float, alpha: float) -> bool:
    """The encoder registers at the frame's angles, then :func:`decode`. False (nothing
    done) for a register numpy must wrap (``counter_value``): the caller decodes those."""
    if not counts_into(q_frame, p[CPR], p[OFF_F], offset, counts):
        return False
    decode(w, p, pos, prev, offset, counts, q, qd, first_read, first_vel, dt, alpha)
    return True


@jit
def jerk_hold(q_k, qd_k, qdd_k, j_k, h: float, q_ref, qd_ref, qdd_ref) -> None:
    """The task loop's sample carried ``h`` forward with constant jerk (scheduler.py)."""
    for j in range(q_k.shape[0]):
        q_ref[j] = q_k[j] + h * (qd_k[j] + h * (0.5 * qdd_k[j] + h * j_k[j] / 6.0))
        qd_ref[j] = qd_k[j] + h * (qdd_k[j] + 0.5 * h * j_k[j])
        qdd_ref[j] = qdd_k[j] + h * j_k[j]


@jit
def clip(x: float, lo: float, hi: float) -> float:
    """``np.clip(x, lo, hi)`` for one value (numpy's rule: a NaN x or bound wins)."""
    m = x if (x != x or x > lo) else lo
    return m if (m != m or m < hi) else hi


@jit
def finish(w, p, s, q, tau_unsat, tau, duty) -> int:
    """The checks (torque assertion on ``tau_unsat``, soft limits on the measured ``q``,
    the winding estimate) and the PWM duty of ``tau``; the status bits."""
    status = 0
    if not torque_within(tau_unsat, p[ASSERT]):
        status |= TORQUE_FAULT
    if not within(q, p[SOFT_LO], p[SOFT_HI]):
        status |= SOFT_LIMIT_FAULT
    if not below(w[TEMP], s[TEMP_LIMIT]):
        status |= TEMP_FAULT
    n_counts = s[COUNTS]
    for j in range(tau.shape[0]):
        if not abs(tau[j] * p[INV_PEAK, j]) < math.inf:   # torque_to_duty's refusal
            status |= NOT_FINITE
        duty[j] = timer_count(tau[j], p[INV_PEAK, j], int(n_counts), s[DEADBAND]) / n_counts
    return status


@jit
def law(w, p, s, tp, gp, q, q_ref, qd_ref, q_fb, qd_fb, ct_ff, g_fb, tau, duty,
        mode: int) -> int:
    """Feed-forward ``w[FF]`` (``0 + ct_ff + g_fb + Kf sign(qd_ref) + friction``, the terms
    of ``mode``), the derated limit ``w[LIMIT]``; with PD the law, its saturation into
    ``tau`` and :func:`finish` (returns its status), else -1 (the caller runs its law)."""
    for j in range(q.shape[0]):
        f = 0.0
        if mode & CT:
            f = f + ct_ff[j]
        if mode & GRAVITY:
            f = f + g_fb[j]
        if mode & COULOMB:
            f = f + coulomb_nm(qd_ref[j], p[KF, j], s[KF_THRESHOLD])
        if mode & FRICTION:
            gain = table_gain(w[TEMP, j], tp, gp)
            f = f + compensation_nm(w[VC, j], w[TH, j], qd_ref[j], p[VISCOUS, j], p[TC_POS, j],
                                    p[TC_NEG, j], gain)
        w[FF, j] = f
        w[LIMIT, j] = p[TORQUE_LIMIT, j] * derating(w[TEMP, j], s[TEMP_WARN], s[TEMP_LIMIT])
    if not mode & PD:
        return -1
    for j in range(q.shape[0]):
        t = pd_torque(q_fb[j], qd_fb[j], q_ref[j], qd_ref[j], p[KP, j], p[KD, j], w[FF, j])
        w[TAU_UNSAT, j] = t
        lim = w[LIMIT, j]
        tau[j] = clip(t, -lim, lim)
    return finish(w, p, s, q, w[TAU_UNSAT], tau, duty)


@jit
def law_dynamics(w, p, s, tp, gp, q, q_ref, qd_ref, qdd_ref, q_fb, qd_fb, tau, duty,
                 mode: int, dyn, tanh, error_gain: float, smoothing: float) -> int:
    """:func:`law` with its Pinocchio terms computed here, through the shim
    (hil_jit.pinocchio: the bindings' functions, their results bit for bit): with ``CT`` the
    feed-forward ``rnea(q_ref, qd_ref, qdd_ref)`` (minus ``g(q_ref)`` with ``GRAVITY``, as
    ``rne_nominal(include_gravity=False)``), with ``GRAVITY`` ``g(q_fb)``. ``dyn``: the
    shim's table (hil_jit.pinocchio.Dynamics.table: its handle and functions). With
    ``FRICTION`` and ``tanh`` numpy's tanh loop (hil_jit.numpy_loops: its table; empty: the
    caller did this) the compensation's velocity first, as the firmware's numpy code:
    ``_velocity_into`` (``error_gain``, ``smoothing``) then ``np.tanh(U, out=TH)``."""
    n = q.shape[0]
    if mode & FRICTION and tanh.shape[0] > 0:
        _velocity_into(q_ref, q_fb, qd_ref, error_gain, smoothing, w[VC], w[U])
        np_tanh(tanh, w[U], w[TH])
    for j in range(n):   # contiguous copies: the shim reads plain arrays
        w[IN_Q, j] = q_ref[j]
        w[IN_QD, j] = qd_ref[j]
        w[IN_QDD, j] = qdd_ref[j]
        w[IN_QFB, j] = q_fb[j]
    ct = w[CT_FF]
    g_fb = w[G_FB]
    if mode & CT:
        shim_rnea(dyn, w[IN_Q], w[IN_QD], w[IN_QDD], ct)
        if mode & GRAVITY:
            g = w[G_REF]
            shim_gravity(dyn, w[IN_Q], g)
            for j in range(n):
                ct[j] = ct[j] - g[j]
    if mode & GRAVITY:
        shim_gravity(dyn, w[IN_QFB], g_fb)
    return law(w, p, s, tp, gp, q, q_ref, qd_ref, q_fb, qd_fb, ct, g_fb, tau, duty, mode)


@jit
def put_row(a, i: int, t: float, x, y) -> None:
    """Row ``i`` of ``a`` = ``(t, x, y)`` (the firmware's per-tick series)."""
    m = x.shape[0]
    a[i, 0] = t
    for j in range(m):
        a[i, 1 + j] = x[j]
        a[i, 1 + m + j] = y[j]


@jit
def any_nonzero(x) -> bool:
    """``x.any()``."""
    for j in range(x.shape[0]):
        if x[j] != 0.0:
            return True
    return False


@jit
def actuate(w, p, s, duty, enable: bool) -> None:
    """The torque the drives apply, ``w[TAU_SENT] = duty peak_torque`` (0 when disabled),
    and the winding estimate after the period at the current ``|duty| I_peak``."""
    for j in range(duty.shape[0]):
        w[TAU_SENT, j] = duty[j] * p[PEAK, j] if enable else 0.0
        w[TEMP, j] = winding_estimate_c(w[TEMP, j], abs(duty[j]) * p[I_PEAK, j], s[AMBIENT],
                                        p[HEAT, j], p[DECAY, j])


# ----------------------------------------------------------------------------- compiling
_B, _I, _F = numba.boolean, numba.int64, numba.float64
_W = numba.float64[:, ::1]
_W2 = numba.float64[:, :]
_A = numba.float64[::1]
_RA = numba.types.Array(numba.float64, 1, "C", readonly=True)   # frozen parameter arrays
_L = numba.int64[::1]
_RL = numba.types.Array(numba.int64, 1, "C", readonly=True)     # EncoderParams.offset_counts
_C32 = numba.int32[::1]
SIGNATURES = {
    sense: [(_W, _W, _RA, _L, _L, _L, _C32, _A, _A, _B, _B, _F, _F)],   # frames are read-only
    decode: [(_W, _W, _L, _L, _L, _C32, _A, _A, _B, _B, _F, _F)],
    counts_into: [(_A, _RA, _RA, _RL, _C32)],         # counter_value, when sense declines
    jerk_hold: [(_A, _A, _A, _A, _F, _A, _A, _A)],
    _velocity_into: [(_A, _A, _A, _F, _F, _A, _A)],     # v_c and v_c / v_s into w rows
    law: [(_W, _W, _A, _A, _A, _A, _A, _A, _A, _A, _A, _A, _A, _A, _I)],
    finish: [(_W, _W, _A, _A, _A, _A, _A)],
    law_dynamics: [(_W, _W, _A, _A, _A, _A, _A, _A, _A, _A, _A, _A, _A, _I, _L, _L, _F, _F)],
    put_row: [(_W, _I, _F, _A, _A)],
    any_nonzero: [(_A,), (_RA,)],                      # duties; a frame's torques
    actuate: [(_W, _W, _A, _A, _B)],
    # the Smith predictor's (control/smith.py): its model's substep, its bookkeeping
    _net_torque_into: [(_A, _A, _RA, _A, _A, _A, _A)],
    _euler_into: [(_A, _A, _A, _F, _F, _A)],
    _substep_shim: [(_A, _A, _A, _RA, _A, _A, _A, _A, _A, _F, _F, _L)],
    _advance_shim: [(_A, _A, _A, _RA, _A, _A, _A, _A, _A, _F, _F, _I, _L, _L)],
    _predict: [(_A, _A, _W, _W, _I, _I, _F, _F, _A, _A, _A, _A)],
    # the plan's samples (reference.py), jtraj's (C) and a Cartesian move's (any layout)
    _lerp_into: [(_W, _W, _W, _I, _F, _A, _A, _A), (_W2, _W2, _W2, _I, _F, _A, _A, _A)],
    _lerp_jerk_into: [(_W, _W, _W, _I, _F, _I, _F, _F, _A, _A, _A, _A),
                      (_W2, _W2, _W2, _I, _F, _I, _F, _F, _A, _A, _A, _A)],
    _quintic_rows: [(_A, _A, _A, _A, _A, _A, _A, _F, _F, _F, _I, _I, _W, _W, _W)],   # its blocks
    # the checks' fast tests, as the fault path calls them (check_soft_limits, check_torque,
    # check_temperature): compiled now, not on the tick of the first fault
    within: [(_A, _A, _A)],
    torque_within: [(_A, _RA)],
    below: [(_A, _F)],
    np_tanh: [(_L, _A, _A)],   # numpy_loops.tanh_loop's check calls it
}
COMPILE_S = 10     # cold: 13.8 s on 2 vCPUs at load 5.6; from the cache: 0.2-0.3 s (after the plant's)
_compiled = False


def compile_kernels() -> None:
    """Compile (or load from the cache) the tick's kernels for the firmware's argument
    types, once per process: the first tick then runs compiled code, not the compiler."""
    global _compiled
    if _compiled:
        return
    with compiling_notice("the firmware kernels", COMPILE_S):
        for fn, sigs in SIGNATURES.items():
            for sig in sigs:
                fn.compile(sig)
    _compiled = True


__all__ = ["PARAM_ROWS", "ROWS", "SIGNATURES", "actuate", "any_nonzero", "clip",
           "compile_kernels", "decode", "finish", "jerk_hold", "law", "sense"]
