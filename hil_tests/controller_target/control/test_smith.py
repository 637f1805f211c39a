"""Smith predictor: pass-through, exactness with an exact model, drift correction by hand, and
closed-loop PD tracking of a jtraj on the PUMA560 with a 20-tick round-trip delay.

The closed-loop figures (1 kHz, 20 ms round trip split 10 ms sensor + 10 ms actuation, the
scenario's first move qs -> [0.6, 0.3, -1.2, 0.4, -0.6, 0.5] in 1.5 s plus a 0.5 s hold,
Kp = 16 x seed, Kd = 4 x seed; error of the plant against the reference delayed by the
actuation path, the best any controller can do) are printed by ``pytest -s``. With the
seed's own gains the loop is slow and friction-dominated, and a 20 ms delay hardly matters.
"""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller_target.control.pd import PUMA560_KD, PUMA560_KP, pd_gravity
from controller_target.control.smith import NominalDynamics, SmithParams, SmithPredictor
from controller_target.hal import ParameterError
from controller_target.hal.delay import DelayLine

EPS = 0.005  # plant.coulomb_smoothing_rad_s default
DT = 1e-3


def friction_of(model):
    """The plant's friction, written out independently: B qd + Tc(sign) tanh(qd / eps)."""
    b = model.drive.viscous_joint_nms_rad
    tc = np.abs(model.drive.coulomb_joint_nm)

    def f(qd):
        return b * qd + np.where(qd >= 0, tc[:, 0], tc[:, 1]) * np.tanh(qd / EPS)
    return f


# ---------------------------------------------------------------- a 1-DOF fake model
class FreeMass:
    """1 joint, no forces: qdd = tau / J (exposes what NominalDynamics uses)."""

    n = 1

    class drive:  # noqa: N801
        viscous_joint_nms_rad = np.zeros(1)
        coulomb_joint_nm = np.zeros((1, 2))

    def __init__(self, inertia=2.0):
        self.inertia = inertia

    def accel(self, q, qd, tau):
        return tau / self.inertia


def test_zero_delay_is_a_pass_through():
    sp = SmithPredictor(NominalDynamics.from_model(FreeMass(), EPS), SmithParams(0, DT))
    q, qd = sp.update(np.array([0.3]), np.array([0.1]), None)
    assert (q, qd) == (0.3, 0.1)
    q, qd = sp.update(np.array([0.4]), np.array([0.2]), np.array([5.0]))
    assert (q, qd) == (0.4, 0.2)


def test_first_update_initialises_from_the_measurement():
    sp = SmithPredictor(NominalDynamics.from_model(FreeMass(), EPS), SmithParams(3, DT))
    q, qd = sp.update(np.array([0.3]), np.array([0.0]))
    assert (q, qd) == (0.3, 0.0)
    assert_allclose(sp.model_state[0], [0.3])
    with pytest.raises(ParameterError, match="needs the torque sent at the previous tick"):
        sp.update(np.array([0.3]), np.array([0.0]), None)


def test_prediction_of_a_free_mass_by_hand():
    # J = 2, tau = 4 N m: the model accelerates at 2 rad/s^2; 1 substep of 1 ms semi-implicit
    # Euler gives qd_k = 2e-3 k, q_k = 2e-6 k (k + 1) / 2; the (frozen) measurement plus the
    # model's advance over the last d = 3 ticks is the feedback.
    sp = SmithPredictor(NominalDynamics.from_model(FreeMass(), EPS),
                        SmithParams(3, DT, substeps=1, drift_gain=0.0))
    sp.update(np.zeros(1), np.zeros(1))
    for k in range(1, 11):
        q_fb, qd_fb = sp.update(np.zeros(1), np.zeros(1), np.array([4.0]))
        j = max(k - 3, 0)
        assert qd_fb[0] == pytest.approx(2e-3 * (k - j))
        assert q_fb[0] == pytest.approx(1e-6 * (k * (k + 1) - j * (j + 1)))


def test_drift_correction_moves_model_and_history_together():
    # Model at rest at 0; the measurement jumps to 0.1 and stays. The shift L e per tick
    # closes e as 0.1 (1 - L)^k while y_fb = y_meas exactly (the model difference stays 0).
    L = 0.05
    sp = SmithPredictor(NominalDynamics.from_model(FreeMass(), EPS),
                        SmithParams(4, DT, substeps=1, drift_gain=L))
    sp.update(np.zeros(1), np.zeros(1))
    for k in range(1, 60):
        q_fb, qd_fb = sp.update(np.array([0.1]), np.zeros(1), np.zeros(1))
        assert q_fb[0] == pytest.approx(0.1, abs=1e-15) and qd_fb[0] == 0.0
        assert sp.model_state[0][0] == pytest.approx(0.1 - 0.1 * (1 - L) ** k, rel=1e-12)


def test_nominal_friction_by_hand():
    class M(FreeMass):
        class drive:  # noqa: N801
            viscous_joint_nms_rad = np.array([2.0])
            coulomb_joint_nm = np.array([[3.0, -5.0]])

    dyn = NominalDynamics.from_model(M(), 0.01)
    assert_allclose(dyn.friction_nm(np.array([0.02])), 2 * 0.02 + 3 * math.tanh(2.0))
    assert_allclose(dyn.friction_nm(np.array([-0.02])), -2 * 0.02 - 5 * math.tanh(2.0))
    assert_allclose(NominalDynamics.from_model(M(), 0.01, friction=False).friction_nm(
        np.array([1.0])), 0.0)


def test_from_config_delay():
    from hil_config.schema import SmithConfig

    assert SmithParams.from_config(SmithConfig(), DT, 0.02).delay_ticks == 0  # disabled
    assert SmithParams.from_config(SmithConfig(enabled=True), DT, 0.02).delay_ticks == 24
    assert SmithParams.from_config(SmithConfig(enabled=True, delay_s=0.015), DT, 0.02
                                   ).delay_ticks == 15
    with pytest.raises(ParameterError, match=r"drift_gain = 2.0: expected a gain per tick"):
        SmithParams(3, DT, drift_gain=2.0)


# ---------------------------------------------------------------- the PUMA560
Q0 = np.array([0.0, 0.0, -math.pi / 2, 0.0, 0.0, 0.0])  # qs
QF = np.array([0.6, 0.3, -1.2, 0.4, -0.6, 0.5])


def reference(n_move, n_hold):
    from robot_model.trajectory import jtraj

    tr = jtraj(Q0, QF, np.arange(n_move) * DT)
    q = np.vstack([tr.q, np.repeat(QF[None], n_hold, 0)])
    qd = np.vstack([tr.qd, np.zeros((n_hold, 6))])
    return q, qd


def closed_loop(plant_model, ctrl_model, rigid_arm, kp, kd, d_sensor, d_act, smith_d,
                drift_gain=0.05, n_move=1501, n_hold=500):
    """PD + g(q_fb) on the nominal model; returns (RMSE over all joints, per-joint RMSE,
    every (y_fb, undelayed plant q, qd) when asked)."""
    q_ref, qd_ref = reference(n_move, n_hold)
    fric = friction_of(plant_model)
    sp = SmithPredictor(NominalDynamics.from_model(ctrl_model, EPS),
                        SmithParams(smith_d, DT, substeps=5, drift_gain=drift_gain))
    q, qd = Q0.copy(), np.zeros(6)
    sensor = DelayLine(d_sensor, fill=(q, qd))
    actuation = DelayLine(d_act, fill=plant_model.gravload(Q0))  # held still before t = 0
    peak = plant_model.drive.peak_torque_nm
    tau_prev, errs, trace = None, [], []
    for k in range(n_move + n_hold):
        # the plant has applied commands up to k - 1 - d_act: the best it can do is q_ref[k - d_act]
        errs.append(q - q_ref[max(k - d_act, 0)])
        q_m, qd_m = sensor.push((q.copy(), qd.copy()))
        q_fb, qd_fb = sp.update(q_m, qd_m, tau_prev)
        trace.append((q_fb, qd_fb, q.copy(), qd.copy()))
        tau = np.clip(pd_gravity(q_fb, qd_fb, q_ref[k], qd_ref[k], kp, kd,
                                 ctrl_model.gravload(q_fb)), -peak, peak)
        tau_prev = tau
        q, qd = rigid_arm(plant_model, q, qd, actuation.push(tau), DT, 5, fric)
    e = np.array(errs)
    return math.sqrt((e ** 2).mean()), np.sqrt((e ** 2).mean(axis=0)), trace


SEED_KP, SEED_KD = np.array(PUMA560_KP), np.array(PUMA560_KD)
STIFF_KP, STIFF_KD = 16.0 * SEED_KP, 4.0 * SEED_KD


def test_exact_model_feedback_is_the_undelayed_plant_output(puma, rigid_arm):
    # Pure 12-tick measurement delay, the nominal model as the plant: y_fb == plant output.
    _, _, trace = closed_loop(puma, puma, rigid_arm, SEED_KP, SEED_KD, 12, 0, 12,
                              n_move=600, n_hold=100)
    q_fb, qd_fb, q, qd = (np.array(x) for x in zip(*trace))
    assert np.abs(q[-1] - q[0]).max() > 0.3  # the arm really moved
    assert_allclose(q_fb, q, rtol=0, atol=1e-12)
    assert_allclose(qd_fb, qd, rtol=0, atol=1e-10)


def test_predictor_restores_the_no_delay_tracking_with_a_20_tick_round_trip(puma, rigid_arm):
    rmse_0, _, _ = closed_loop(puma, puma, rigid_arm, STIFF_KP, STIFF_KD, 0, 0, 0)
    rmse_d, _, _ = closed_loop(puma, puma, rigid_arm, STIFF_KP, STIFF_KD, 10, 10, 0)
    rmse_s, _, _ = closed_loop(puma, puma, rigid_arm, STIFF_KP, STIFF_KD, 10, 10, 20)
    print(f"\nexact model: RMSE no delay {rmse_0 * 1e3:.2f} mrad, 20-tick delay "
          f"{rmse_d * 1e3:.2f} mrad, with Smith predictor {rmse_s * 1e3:.2f} mrad")
    assert rmse_d > 2.5 * rmse_0
    assert rmse_s < 0.5 * rmse_d
    assert rmse_s == pytest.approx(rmse_0, rel=0.02)


def test_drift_correction_keeps_a_mismatched_predictor_useful(puma, rigid_arm):
    # The plant carries 1 kg the firmware does not know about.
    plant = puma.with_payload(1.0)
    rmse_0, _, _ = closed_loop(plant, puma, rigid_arm, STIFF_KP, STIFF_KD, 0, 0, 0)
    rmse_d, _, _ = closed_loop(plant, puma, rigid_arm, STIFF_KP, STIFF_KD, 10, 10, 0)
    rmse_l0, _, _ = closed_loop(plant, puma, rigid_arm, STIFF_KP, STIFF_KD, 10, 10, 20, 0.0)
    rmse_s, _, _ = closed_loop(plant, puma, rigid_arm, STIFF_KP, STIFF_KD, 10, 10, 20, 0.05)
    print(f"\n1 kg unmodelled payload: RMSE no delay {rmse_0 * 1e3:.2f} mrad, 20-tick delay "
          f"{rmse_d * 1e3:.2f} mrad, Smith L = 0 {rmse_l0 * 1e3:.2f} mrad, "
          f"Smith L = 0.05 {rmse_s * 1e3:.2f} mrad")
    assert rmse_s < 0.5 * rmse_d
    assert rmse_s < 1.25 * rmse_0
    assert rmse_s < 0.5 * rmse_l0  # the open-loop model drifts without the correction


def test_a_fractional_delay_interpolates_the_model_history():
    # free mass, tau = 4 N m, J = 2: qd_model[k] = 2e-3 k (1 substep). With d = 2.25 ticks the
    # fed-back velocity is qd_model[k] - (0.75 qd_model[k - 2] + 0.25 qd_model[k - 3]).
    sp = SmithPredictor(NominalDynamics.from_model(FreeMass(), EPS),
                        SmithParams(2.25, DT, substeps=1, drift_gain=0.0))
    sp.update(np.zeros(1), np.zeros(1))
    for k in range(1, 11):
        _, qd_fb = sp.update(np.zeros(1), np.zeros(1), np.array([4.0]))
        model = lambda i: 2e-3 * max(i, 0)  # noqa: E731
        assert qd_fb[0] == pytest.approx(model(k) - (0.75 * model(k - 2) + 0.25 * model(k - 3)))
    # a whole delay is the old predictor bit for bit, a fraction below one tick is not zero
    assert SmithParams(3.0, DT).delay_ticks == 3 and isinstance(SmithParams(3.0, DT).delay_ticks, int)
    sub = SmithPredictor(NominalDynamics.from_model(FreeMass(), EPS),
                         SmithParams(0.15, DT, substeps=1, drift_gain=0.0))
    sub.update(np.zeros(1), np.zeros(1))
    _, qd_fb = sub.update(np.zeros(1), np.zeros(1), np.array([4.0]))
    assert qd_fb[0] == pytest.approx(0.15 * 2e-3)


def test_auto_delay_is_1_2_x_the_loop_delay_in_fractional_ticks():
    from hil_config.schema import Config
    sm = Config().controller.smith
    on = type(sm)(enabled=True)
    assert SmithParams.from_config(on, DT, 125e-6).delay_ticks == pytest.approx(0.15)
    assert SmithParams.from_config(on, DT, 16.125e-3).delay_ticks == pytest.approx(19.35)
    assert SmithParams.from_config(sm, DT, 16.125e-3).delay_ticks == 0   # disabled
