"""The compiled firmware (controller_target.kernels and the components' scalar formulas)
computes what the numpy code computed, bit for bit.

Each public function and each fused kernel against the numpy expression it replaced (the
former code, copied here as the oracle), on random inputs and edge cases: signed zeros,
values at the limits and exactly on them, NaN where it can arrive. The closed loop is held
to the committed reference traces (hil_tests/test_reference_traces.py); the last test
checks that a run compiles nothing on its ticks (a realtime tick must not wait for numba).
"""

import math

import numpy as np
import pytest

from controller_target import kernels as K
from controller_target.control.feedforward import coulomb_feedforward
from controller_target.control.friction import (FrictionCompParams, _velocity_into,
                                                friction_compensation, thermal_gain)
from controller_target.control.pd import pd_gravity
from controller_target.hal.encoder import (EncoderParams, EncoderReader, counter_value,
                                           joint_to_counts, wrap_int32)
from controller_target.hal.pwm import PwmParams, torque_to_duty
from controller_target.hal.velocity import VelocityParams, velocity_init, velocity_step
from controller_target.safety import below, check_soft_limits, torque_within, within
from controller_target.thermal import (ThermalEstimateParams, decay_factor, derating_factor,
                                       thermal_step)

N = 6
rng = np.random.default_rng(2016)


def same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind == "f" or b.dtype.kind == "f":
        a, b = a.astype(np.float64), b.astype(np.float64)
        return a.shape == b.shape and bool((a.view(np.uint64) == b.view(np.uint64)).all())
    return a.shape == b.shape and a.dtype == b.dtype and bool((a == b).all())


def samples(rows: int, scale: float) -> np.ndarray:
    """(rows, N) random values over several magnitudes, with signed zeros mixed in."""
    x = rng.normal(0.0, scale, (rows, N)) * rng.choice([1e-6, 1e-2, 1.0, 10.0], (rows, N))
    x[rng.random((rows, N)) < 0.05] = 0.0
    x[rng.random((rows, N)) < 0.05] = -0.0
    return x


# ------------------------------------------------------------------ the former numpy code
def old_counter_value(q, params):
    c = np.floor(np.asarray(q, dtype=np.float64) * params.counts_per_rad) + params._off_f
    if c.min() >= -(1 << 31) and c.max() <= (1 << 31) - 1:
        return c.astype(np.int32)
    return wrap_int32(params.offset_counts + joint_to_counts(q, params))


class OldReader:
    def __init__(self, params):
        self.params, self._prev, self._pos = params, None, np.zeros(params.n, dtype=np.int64)

    def read(self, raw_counts):
        raw = np.asarray(raw_counts, dtype=np.int64)
        if self._prev is None:
            self._pos = wrap_int32(raw - self.params.offset_counts).astype(np.int64)
        else:
            delta = raw - self._prev
            if delta.min() < -(1 << 31) or delta.max() > (1 << 31) - 1:
                delta = wrap_int32(delta)
            self._pos = self._pos + delta
        self._prev = raw
        return self._pos / self.params.counts_per_rad


def old_duty(tau, p):
    d_raw = tau * p._inv_peak
    mag = np.abs(d_raw)
    d = np.minimum(np.maximum(d_raw, -1.0), 1.0)
    if p.deadband > 0.0:
        d[mag < p.deadband] = 0.0
    scaled = d * p.counts_per_period
    c = np.trunc(scaled + np.copysign(0.5, scaled))
    return c / p.counts_per_period, c.astype(np.int64)


def old_thermal_step(temp, current, p, dt):
    decay = np.exp(-dt / p.time_constant_s)
    i = np.asarray(current, dtype=np.float64)
    t_ss = p.ambient_c + i * i * p._heat
    return t_ss + (temp - t_ss) * decay


def old_derating(t, p):
    if t.max() <= p.temp_warn_c:
        return np.ones(t.shape)
    return np.clip((p.temp_limit_c - t) / (p.temp_limit_c - p.temp_warn_c), 0.0, 1.0)


def old_friction(q_ref, q, qd_ref, temp, p):
    v_c = qd_ref + p.error_gain_per_s * (q_ref - q)
    level = np.where(v_c >= 0.0, p.coulomb_nm[:, 0], p.coulomb_nm[:, 1])
    tau = p.viscous_nms_rad * qd_ref + level * np.tanh(v_c / p.smoothing_rad_s)
    return np.interp(temp, p.temp_points_c, p.gain_points) * tau


def old_coulomb(v, kf, threshold=1e-3):
    return np.where(np.abs(v) > threshold, np.sign(v), 0.0) * kf


# ------------------------------------------------------------------ parameters
GEAR = np.array([-62.6, 107.8, -53.7, 76.0, 71.9, 76.7])
PEAK = np.array([97.6, 186.4, 89.4, 24.2, 20.1, 21.3])


def pwm_params(deadband=0.0, counts=4000):
    return PwmParams(PEAK, GEAR, np.full(N, 0.2), counts_per_period=counts, deadband=deadband)


def thermal_params():
    return ThermalEstimateParams(rng.uniform(0.5, 2, N), rng.uniform(0.5, 3, N),
                                 rng.uniform(10, 200, N), 25.0, 80.0, 110.0)


def friction_params(points=3):
    tp = np.sort(rng.uniform(0.0, 120.0, points)) + np.arange(points)
    return FrictionCompParams(rng.uniform(0, 10, N), rng.uniform(0, 30, (N, 2)),
                              error_gain_per_s=5.0, smoothing_rad_s=0.005, temp_points_c=tp,
                              gain_points=rng.uniform(0.3, 1.5, points))


# ------------------------------------------------------------------ hal
@pytest.mark.parametrize("offset", [0, (1 << 31) - 7, -(1 << 31) + 3, 123456789012])
def test_the_counter_registers_are_the_numpy_ones_with_and_without_wrapping(offset):
    p = EncoderParams(GEAR, np.full(N, 250.0), offset)
    qs = np.vstack([samples(3000, 1.0), samples(200, 1.0) * 1e5,     # 1e5 rad: wraps
                    np.full((1, N), 2.0 ** 31 / p.counts_per_rad.min()),
                    np.full((1, N), 1e300)])                          # beyond int64: numpy
    with np.errstate(invalid="ignore"):
        for q in qs:
            assert same_bits(counter_value(q, p), old_counter_value(q, p)), q


def test_the_reader_unwraps_as_the_numpy_reader_did():
    p = EncoderParams(GEAR, np.full(N, 250.0), (1 << 31) - 100)
    new, old = EncoderReader(p), OldReader(p)
    q = np.zeros(N)
    for step in samples(3000, 0.05) * np.array([1, 1, 1, 1, 1, 3e3]):   # joint 6 wraps
        q = q + step
        raw = counter_value(q, p)
        assert same_bits(new.read(raw), old.read(raw))
        assert same_bits(new.position_counts, old._pos)
    new.reset()
    old = OldReader(p)
    raw = counter_value(q, p)
    assert same_bits(new.read(raw), old.read(raw))


def test_the_velocity_filter_is_the_numpy_formula():
    vp = VelocityParams(150.0)
    q = rng.normal(0.0, 1.0, N)
    state = velocity_init(q)
    old_prev, old_v = q.copy(), np.zeros(N)
    for dq, dt in zip(samples(2000, 1e-3), rng.choice([1e-3, 1e-3 + 1e-18, 2e-3, 7e-4], 2000)):
        q = q + dq
        state, v = velocity_step(state, q, vp, dt)
        expected = old_v + vp.alpha(dt) * ((q - old_prev) / dt - old_v)
        old_prev, old_v = q.copy(), expected
        assert same_bits(v, expected)


@pytest.mark.parametrize("deadband, counts", [(0.0, 4000), (0.01, 4000), (0.0, 1000)])
def test_the_pwm_duty_is_the_numpy_mapping(deadband, counts):
    p = pwm_params(deadband, counts)
    half = (np.arange(-counts, counts + 1) + 0.5)[:, None] / counts * PEAK   # x.5 counts
    taus = np.vstack([samples(3000, 50.0), PEAK, -PEAK, 2 * PEAK, -2 * PEAK,
                      half[rng.integers(0, len(half), 500)], deadband * PEAK * (1 - 1e-16),
                      np.full(N, -0.0)])
    for tau in taus:
        out = torque_to_duty(tau, p)
        duty, c = old_duty(tau, p)
        assert same_bits(out.duty, duty) and same_bits(out.counts, c), tau


# ------------------------------------------------------------------ thermal, friction, law
def test_the_winding_estimate_and_the_derating_are_the_numpy_formulas():
    p = thermal_params()
    temps = np.vstack([rng.uniform(20, 130, (2000, N)), np.full(N, 80.0), np.full(N, 110.0),
                       np.array([79.0, 80.0, 95.0, 110.0, 111.0, np.nan]),
                       np.array([25.0, -np.inf, 80.0, 20.0, 30.0, 40.0])])
    currents = samples(len(temps), 20.0)
    for temp, i in zip(temps, currents):
        assert same_bits(thermal_step(temp, i, p, 1e-3), old_thermal_step(temp, i, p, 1e-3))
        assert same_bits(derating_factor(temp, p), old_derating(temp, p)), temp
    assert same_bits(decay_factor(p, 2e-3), np.exp(-2e-3 / p.time_constant_s))


@pytest.mark.parametrize("points", [1, 2, 4])
def test_the_friction_compensation_and_its_gain_table_are_the_numpy_ones(points):
    p = friction_params(points)
    tp = p.temp_points_c
    temps = np.vstack([rng.uniform(-20, 160, (1500, N)), np.resize(tp, N),     # on the points
                       np.array([tp[0] - 1, tp[-1] + 1, np.nan, np.inf, -np.inf, tp[0]])])
    for temp, (q_ref, q, qd_ref) in zip(temps, samples(3 * len(temps), 0.05).reshape(-1, 3, N)):
        assert same_bits(thermal_gain(temp, p), np.interp(temp, tp, p.gain_points)), temp
        assert same_bits(friction_compensation(q_ref, q, qd_ref, temp, p),
                         old_friction(q_ref, q, qd_ref, temp, p))


def test_pd_and_coulomb_feed_forward_are_the_numpy_expressions():
    kp, kd, kf = rng.uniform(0, 200, N), rng.uniform(0, 20, N), rng.uniform(0, 5, N)
    for q, qd, q_ref, qd_ref, g in samples(5 * 2000, 1.0).reshape(-1, 5, N):
        assert same_bits(pd_gravity(q, qd, q_ref, qd_ref, kp, kd, g),
                         kp * (q_ref - q) + kd * (qd_ref - qd) + g)
    vs = np.vstack([samples(2000, 1e-2), np.full(N, 1e-3), np.full(N, -1e-3),
                    np.array([np.nan, -0.0, 0.0, 1e-3 * (1 + 1e-15), -np.inf, np.inf])])
    for v in vs:
        assert same_bits(coulomb_feedforward(v, kf), old_coulomb(v, kf)), v


def test_clip_is_np_clip_with_its_nan_and_signed_zero_rules():
    specials = [0.0, -0.0, 1.0, -1.0, np.nan, np.inf, -np.inf, 150.0, -150.0]
    xs = np.concatenate([specials, rng.normal(0, 100, 200)])
    for x in xs:
        for lo, hi in [(-lim, lim) for lim in (0.0, -0.0, 150.0, np.nan, np.inf, abs(x))] + \
                [(a, b) for a in specials for b in specials]:
            expected = np.clip(np.array([x]), np.array([lo]), np.array([hi]))[0]
            assert same_bits(K.clip(x, lo, hi), expected), (x, lo, hi)


def test_the_checks_fast_tests_are_the_numpy_ones():
    lo, hi = np.full(N, -1.0), np.full(N, 1.0)
    limit = rng.uniform(10, 100, N)
    vals = np.vstack([samples(2000, 0.8), lo, hi, np.nextafter(hi, 2.0),
                      np.array([0.0, 0.0, np.nan, 0.0, 0.0, 0.0])])
    for x in vals:
        assert within(x, lo, hi) == bool((x >= lo).all() and (x <= hi).all())
        assert torque_within(x * 100, limit) == bool((np.abs(x * 100) <= limit).all())
        assert below(x * 120, 110.0) == bool((x * 120).max() < 110.0)
    assert check_soft_limits(np.array([0.0, np.nan]), np.array([[-1.0, 1.0]] * 2), 0.1) is None


def test_the_jerk_hold_is_the_numpy_expression():
    out = np.empty((3, N))
    for q, qd, qdd, j in samples(4 * 2000, 1.0).reshape(-1, 4, N):
        h = float(rng.uniform(0, 0.01))
        K.jerk_hold(q, qd, qdd, j, h, out[0], out[1], out[2])
        assert same_bits(out[0], q + h * (qd + h * (0.5 * qdd + h * j / 6.0)))
        assert same_bits(out[1], qd + h * (qdd + 0.5 * h * j))
        assert same_bits(out[2], qdd + h * j)


@pytest.mark.parametrize("mode", [K.PD | K.GRAVITY | K.FRICTION | K.CT,
                                  K.PD | K.GRAVITY | K.FRICTION | K.CT | K.COULOMB,
                                  K.PD, K.PD | K.COULOMB, K.GRAVITY | K.FRICTION])
def test_the_fused_law_is_the_former_numpy_law(mode):
    """kernels.law (and finish) against the former _control: ff = 0 + terms, the derated
    limit, PD, np.clip, the three checks' fast tests and torque_to_duty's duty."""
    pwm, th, fr = pwm_params(), thermal_params(), friction_params(2)
    kp, kd, kf = rng.uniform(0, 200, N), rng.uniform(0, 20, N), rng.uniform(0, 5, N)
    torque_limit = np.full(N, 150.0)
    qlim = np.array([[-2.0, 2.0]] * N)
    w, p, s = np.zeros((K.ROWS, N)), np.zeros((K.PARAM_ROWS, N)), np.zeros(K.CONSTANTS)
    p[K.KP], p[K.KD], p[K.KF], p[K.TORQUE_LIMIT], p[K.ASSERT] = kp, kd, kf, torque_limit, PEAK
    p[K.SOFT_LO], p[K.SOFT_HI] = qlim[:, 0] + 0.05, qlim[:, 1] - 0.05
    p[K.VISCOUS], p[K.TC_POS], p[K.TC_NEG] = (fr.viscous_nms_rad, fr.coulomb_nm[:, 0],
                                              fr.coulomb_nm[:, 1])
    p[K.INV_PEAK] = pwm._inv_peak
    s[K.KF_THRESHOLD], s[K.TEMP_WARN], s[K.TEMP_LIMIT] = 1e-3, th.temp_warn_c, th.temp_limit_c
    s[K.COUNTS], s[K.DEADBAND] = pwm.counts_per_period, pwm.deadband
    rows = samples(7 * 1500, 0.5).reshape(-1, 7, N)
    temps = rng.choice([25.0, 60.0, 85.0, 100.0, 112.0], (len(rows), N))
    for (q, q_ref, qd_ref, q_fb, qd_fb, ct_ff, g), temp in zip(rows, temps):
        ct_ff, g = ct_ff * 100, g * 100
        w[K.TEMP] = temp
        _velocity_into(q_ref, q_fb, qd_ref, 5.0, 0.005, w[K.VC], w[K.U])
        np.tanh(w[K.U], out=w[K.TH])
        tau, duty = np.empty(N), np.empty(N)
        status = K.law(w, p, s, fr.temp_points_c, fr.gain_points, q, q_ref, qd_ref, q_fb, qd_fb,
                       ct_ff, g, tau, duty, mode)
        ff = np.zeros(N)
        if mode & K.CT:
            ff = ff + ct_ff
        if mode & K.GRAVITY:
            ff = ff + g
        if mode & K.COULOMB:
            ff = ff + old_coulomb(qd_ref, kf)
        if mode & K.FRICTION:
            ff = ff + old_friction(q_ref, q_fb, qd_ref, temp, fr)
        limit = torque_limit * old_derating(temp, th)
        assert same_bits(w[K.FF], ff) and same_bits(w[K.LIMIT], limit)
        if not mode & K.PD:
            assert status == -1
            status = K.finish(w, p, s, q, ff * 3, ff, duty)   # any law's output
            tau_unsat, tau_exp = ff * 3, ff
        else:
            tau_unsat = kp * (q_ref - q_fb) + kd * (qd_ref - qd_fb) + ff
            tau_exp = np.clip(tau_unsat, -limit, limit)
            assert same_bits(w[K.TAU_UNSAT], tau_unsat) and same_bits(tau, tau_exp)
        assert same_bits(duty, old_duty(tau_exp, pwm)[0])
        assert bool(status & K.TORQUE_FAULT) == (not (np.abs(tau_unsat) <= PEAK).all())
        assert bool(status & K.SOFT_LIMIT_FAULT) == (not ((q >= p[K.SOFT_LO]).all()
                                                          and (q <= p[K.SOFT_HI]).all()))
        assert bool(status & K.TEMP_FAULT) == (not temp.max() < th.temp_limit_c)
        assert not status & K.NOT_FINITE


def test_a_non_finite_torque_is_flagged_for_torque_to_duty_to_refuse():
    w, p, s = np.zeros((K.ROWS, N)), np.zeros((K.PARAM_ROWS, N)), np.zeros(K.CONSTANTS)
    p[K.INV_PEAK], p[K.ASSERT], s[K.COUNTS], s[K.TEMP_LIMIT] = 1.0 / PEAK, PEAK, 4000, 110.0
    p[K.SOFT_LO], p[K.SOFT_HI] = -1.0, 1.0
    for bad in (np.nan, np.inf, -np.inf):
        tau = np.zeros(N)
        tau[3] = bad
        status = K.finish(w, p, s, np.zeros(N), tau, tau, np.empty(N))
        assert status & K.NOT_FINITE and status & K.TORQUE_FAULT


def test_actuate_is_duty_to_torque_and_thermal_step():
    pwm, th = pwm_params(), thermal_params()
    w, p, s = np.zeros((K.ROWS, N)), np.zeros((K.PARAM_ROWS, N)), np.zeros(K.CONSTANTS)
    p[K.PEAK], p[K.I_PEAK], p[K.HEAT], p[K.DECAY] = (pwm.peak_torque_nm, pwm.peak_current_a,
                                                     th._heat, decay_factor(th, 1e-3))
    s[K.AMBIENT] = th.ambient_c
    temp = np.full(N, 25.0)
    w[K.TEMP] = temp
    for k, duty in enumerate(samples(2000, 0.3)):
        enable = k % 7 != 0
        K.actuate(w, p, s, duty, enable)
        temp = old_thermal_step(temp, np.abs(duty) * pwm.peak_current_a, th, 1e-3)
        assert same_bits(w[K.TEMP], temp)
        assert same_bits(w[K.TAU_SENT], duty * pwm.peak_torque_nm if enable else np.zeros(N))
        assert K.any_nonzero(duty) == bool(duty.any())
    assert not K.any_nonzero(np.array([0.0, -0.0, 0.0, 0.0, -0.0, 0.0]))


# ------------------------------------------------------------------ compiled up front
def test_a_run_compiles_nothing_on_its_ticks():
    """Every kernel the tick calls from Python is compiled before the first tick for the
    types the tick passes: a run adds no specialisation (each would cost seconds of
    compiling inside a tick)."""
    from hil_config.schema import from_dict
    from hil_tests.conftest import run_lockstep

    K.compile_kernels()
    before = {fn: set(fn.signatures) for fn in K.SIGNATURES}
    cfgs = [{}, {"controller": {"law": "pid", "ki": 5.0, "gravity_comp": False,
                                "friction": {"compensation": "none"},
                                "smith": {"enabled": True, "delay_s": 0.0025}}}]
    for cfg in cfgs:
        run_lockstep(from_dict(cfg), 0.8)
    added = {fn.__name__: set(fn.signatures) - before[fn] for fn in K.SIGNATURES}
    assert not any(added.values()), added


# ------------------------------------------------------------------ Smith predictor
class OldSmith:
    """SmithPredictor.update and NominalDynamics.advance as numpy (the former code)."""

    def __init__(self, dyn, params):
        self.dyn, self.p = dyn, params
        d = params.delay_ticks
        self.whole, self.frac = int(math.floor(d)), d - int(math.floor(d))
        self.hq, self.hqd = np.zeros((self.whole + 1, N)), np.zeros((self.whole + 1, N))
        self.i, self.started = 0, False

    def friction(self, qd):
        level = np.where(qd >= 0.0, self.dyn.coulomb_pos_nm, self.dyn.coulomb_neg_nm)
        return self.dyn.viscous_nms_rad * qd + level * np.tanh(qd * self.dyn._inv_eps)

    def update(self, q_m, qd_m, tau):
        p = self.p
        if not self.started:
            self.q, self.qd = q_m.copy(), qd_m.copy()
            self.hq[:], self.hqd[:] = q_m, qd_m
            self.started = True
        else:
            h = p.period_s / p.substeps
            q, qd = self.q.copy(), self.qd.copy()
            for _ in range(p.substeps):
                qd += h * self.dyn._accel(q, qd, tau - self.friction(qd))
                q += h * qd
            self.q, self.qd = q, qd
        i, m, f = self.i, self.whole + 1, self.frac
        qa, qda = (self.q, self.qd) if self.whole == 0 else (self.hq[(i + 1) % m],
                                                            self.hqd[(i + 1) % m])
        q_old = (1.0 - f) * qa + f * self.hq[i]
        qd_old = (1.0 - f) * qda + f * self.hqd[i]
        self.hq[i], self.hqd[i] = self.q, self.qd
        self.i = (i + 1) % m
        q_fb, qd_fb = q_m + (self.q - q_old), qd_m + (self.qd - qd_old)
        if p.drift_gain > 0.0:
            dq, dqd = p.drift_gain * (q_m - q_old), p.drift_gain * (qd_m - qd_old)
            self.q, self.qd = self.q + dq, self.qd + dqd
            self.hq += dq
            self.hqd += dqd
        return q_fb, qd_fb


@pytest.mark.parametrize("delay, drift", [(0.15, 0.05), (1, 0.0), (2.5, 0.05), (10, 0.2)])
def test_the_smith_predictor_is_the_former_numpy_predictor(delay, drift):
    from controller_target.control.smith import NominalDynamics, SmithParams, SmithPredictor
    from robot_model import RobotModel

    dyn = NominalDynamics.from_model(RobotModel.puma560(), 0.005)
    params = SmithParams(delay, 1e-3, substeps=3, drift_gain=drift)
    new, old = SmithPredictor(dyn, params), OldSmith(dyn, params)
    q = np.array([0.1, 0.7, -1.4, 0.2, -0.3, 0.4])
    for k, (dq, tau) in enumerate(zip(samples(400, 1e-3), samples(400, 20.0))):
        q = q + dq
        qd = dq / 1e-3
        a, b = new.update(q, qd, tau), old.update(q, qd, tau)
        assert same_bits(a[0], b[0]) and same_bits(a[1], b[1]), k
    for qd in samples(500, 0.01):
        assert same_bits(dyn.friction_nm(qd), old.friction(qd))


def test_the_plan_samples_are_the_numpy_interpolation():
    from controller_target.reference import CartesianTarget, ReferencePlan
    from robot_model import RobotModel

    model = RobotModel.puma560()
    q0 = np.array([0.0, 0.785, -1.571, 0.0, 0.3, 0.0])
    line = CartesianTarget(model.fkine(np.array([0.5, 0.35, -1.25, 0.35, -0.5, 0.45])))
    plan = ReferencePlan(q0, [np.array([0.6, 0.3, -1.2, 0.4, -0.6, 0.5]), line], 0.7, 0.2,
                         0.1, sample_period_s=1e-3, model=model)
    times = np.concatenate([rng.uniform(-0.1, plan.total_s + 0.1, 3000),
                            np.arange(0.0, plan.total_s, 1e-3)[::7]])
    for t in times:
        q, qd, qdd = plan.sample(t)
        seg = plan.segments[plan.segment_index(t)]
        if seg.kind == "hold" or t <= 0.0 or t >= plan.total_s:
            continue
        tau = t - seg.t0_s
        h = seg.t_s[1]
        k = min(int(tau / h), len(seg.t_s) - 2)
        w = (tau - seg.t_s[k]) / h
        for got, a in ((q, seg.q), (qd, seg.qd), (qdd, seg.qdd)):
            assert same_bits(got, a[k] + w * (a[k + 1] - a[k])), (t, seg.kind)
    assert {s.kind for s in plan.segments} == {"hold", "move", "line"}
