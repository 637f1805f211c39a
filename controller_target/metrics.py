"""Tracking metrics of a run (seed 002 section 4.7), per joint, over the whole run.

Computed from the reference and the measured joint angle the firmware saw at each tick
(start-up and braking included, as the seed asks: "必须包含启动、匀速、制动全过程"), so the
live report and ``hil replay --summary`` (which recomputes from the recording) agree.

For joint j with e = q_ref - q sampled at times t (shape (N,)):

* ``rmse_rad``        sqrt(mean(e^2))
* ``max_abs_err_rad`` max |e|
* ``ss_err_rad``      mean(e) over the last ``ss_window_s`` of the run (signed: the sag
                      direction shows), the steady-state error of the final hold
* ``ise``             integral of e^2 dt (trapezoidal), rad^2 s
* ``overshoot_pct``   of the last move: with q0, q1 the reference at the start and end of
                      the last motion, 100 * max(0, max over the rest of the run of
                      sign(q1 - q0) (q - q1)) / |q1 - q0|; ``None`` when the joint's last
                      move is shorter than 1e-4 rad (a hold, where overshoot is undefined)
"""

from __future__ import annotations

import numpy as np

MIN_STEP_RAD = 1e-4


def tracking_metrics(t_s: np.ndarray, q_ref: np.ndarray, q: np.ndarray,
                     ss_window_s: float = 0.2, lag_ticks: int = 0) -> list[dict]:
    """Per-joint metrics; ``t_s`` (N,), ``q_ref`` and ``q`` (N, n). Empty input gives NaNs.

    ``lag_ticks`` > 0 (a modelled loop delay, e.g. the Smith predictor's) adds
    ``rmse_lag_comp_rad``: the RMSE of q(k) against q_ref(k - lag), the tracking error left
    once the delay itself (which no controller can remove) is taken out.
    """
    t_s = np.asarray(t_s, dtype=float)
    q_ref = np.asarray(q_ref, dtype=float)
    q = np.asarray(q, dtype=float)
    if q_ref.ndim != 2 or q_ref.shape != q.shape or q_ref.shape[0] != t_s.shape[0]:
        raise ValueError(f"expected t (N,), q_ref and q (N, n) of equal shape; got {t_s.shape}, "
                         f"{q_ref.shape}, {q.shape}")
    n_samples, n = q.shape
    if n_samples == 0:
        nan = float("nan")
        return [dict(joint=j + 1, rmse_rad=nan, max_abs_err_rad=nan, ss_err_rad=nan, ise=nan,
                     overshoot_pct=None) for j in range(n)]
    e = q_ref - q
    rmse = np.sqrt(np.mean(e * e, axis=0))
    max_abs = np.max(np.abs(e), axis=0)
    window = t_s >= t_s[-1] - ss_window_s
    ss = np.mean(e[window], axis=0)
    ise = np.trapezoid(e * e, t_s, axis=0) if n_samples > 1 else np.zeros(n)
    lagged = None
    if 0 < lag_ticks < n_samples:
        el = q_ref[:-lag_ticks] - q[lag_ticks:]
        lagged = np.sqrt(np.mean(el * el, axis=0))
    out = []
    for j in range(n):
        row = dict(joint=j + 1, rmse_rad=float(rmse[j]), max_abs_err_rad=float(max_abs[j]),
                   ss_err_rad=float(ss[j]), ise=float(ise[j]),
                   overshoot_pct=_overshoot(q_ref[:, j], q[:, j]))
        if lagged is not None:
            row["rmse_lag_comp_rad"] = float(lagged[j])
        out.append(row)
    return out


def _overshoot(ref: np.ndarray, q: np.ndarray) -> float | None:
    moving = np.flatnonzero(np.abs(np.diff(ref)) > 1e-12)
    if moving.size == 0:
        return None
    end = moving[-1] + 1
    # walk back to the start of the last contiguous motion
    gaps = np.flatnonzero(np.diff(moving) > 1)
    start = moving[gaps[-1] + 1] if gaps.size else moving[0]
    q0, q1 = ref[start], ref[end]
    step = q1 - q0
    if abs(step) < MIN_STEP_RAD:
        return None
    beyond = np.sign(step) * (q[start:] - q1)
    return float(100.0 * max(0.0, beyond.max()) / abs(step))
