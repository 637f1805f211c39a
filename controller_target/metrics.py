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

import copy
import math
import time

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


def streamed_tracking_metrics(t_s: np.ndarray, q_ref: np.ndarray, q: np.ndarray, period_s: float,
                              lag_ticks: int = 0) -> list[dict]:
    """The live report's metrics for recorded rows: the same accumulator, fed the same rows,
    gives the same numbers bit for bit (``hil replay --summary`` against ``hil up``)."""
    acc = TrackingAccumulator(q.shape[1], period_s, lag_ticks=lag_ticks)
    acc.extend(np.asarray(t_s, float), np.asarray(q_ref, float), np.asarray(q, float))
    return acc.metrics()


class TrackingAccumulator:
    """:func:`tracking_metrics` as a running computation of bounded size.

    The control thread appends one row per tick (:meth:`add`, a copy into a fixed block);
    every ``block`` rows are folded into running sums (sum of e^2, max |e|, the trapezoid
    ISE, the overshoot bookkeeping of the last motion, the lag-compensated sums) and the
    rows of the last ``ss_window_s`` are kept for the steady-state error. Nothing grows
    with the run: memory is ``O(block + ss window + lag)`` rows, :meth:`metrics` costs the
    same after a minute as after an hour, and :meth:`snapshot` (a copy, taken at a tick
    boundary) lets another thread compute them. The results equal :func:`tracking_metrics`
    over all rows up to floating-point summation order (tested); the lag-compensated RMSE
    uses the lag in force when each block was folded (``lag_ticks``, which the firmware
    updates when the Smith delay changes).
    """

    def __init__(self, n: int, period_s: float, ss_window_s: float = 0.2, block: int = 1024,
                 lag_ticks: int = 0) -> None:
        self.n, self.block, self.ss_window_s = n, block, ss_window_s
        self.lag_ticks = int(lag_ticks)
        self._w = int(math.ceil(ss_window_s / period_s)) + 2
        self._t = np.empty(block)
        self._ref = np.empty((block, n))
        self._q = np.empty((block, n))
        self.m = 0                    # rows in the current block
        self._fold_at = block         # add() folds when this many rows wait
        self.longest_fold_s = 300e-6  # maybe_fold: until measured
        self.count = 0                # rows folded
        self._prev: tuple | None = None  # last folded row (t, ref, q)
        self._sum_e2 = np.zeros(n)
        self._max_abs = np.zeros(n)
        self._ise = np.zeros(n)
        self._tail_t = np.empty(0)
        self._tail_e = np.empty((0, n))
        self._lag_hist = np.empty((0, n))   # the refs of the last lag_ticks rows folded
        self._lag_sum = np.zeros(n)
        self._lag_count = 0
        self._has_run = np.zeros(n, dtype=bool)
        self._last_moving = np.zeros(n, dtype=bool)
        self._q0 = np.zeros(n)
        self._q1 = np.zeros(n)
        self._qmax = np.full(n, -np.inf)
        self._qmin = np.full(n, np.inf)

    @property
    def samples(self) -> int:
        return self.count + self.m

    def add(self, t_s: float, q_ref: np.ndarray, q: np.ndarray) -> None:
        m = self.m
        self._t[m] = t_s
        self._ref[m] = q_ref
        self._q[m] = q
        self.m = m + 1
        if self.m == self._fold_at:
            self._fold()

    def fold_between_deadlines(self, capacity_blocks: int = 4) -> None:
        """Realtime: a full block is no longer folded by :meth:`add` (a fold of 1024 rows
        costs 0.5 ms, inside the tick that filled it: an overrun every second) but by
        :meth:`maybe_fold`, which the tick thread calls between deadlines; :meth:`add` still
        folds once ``capacity_blocks`` blocks wait (a loop that never has the slack)."""
        if self.m:
            self._fold()
        cap = self.block * max(1, int(capacity_blocks))
        for name in ("_t", "_ref", "_q"):
            a = getattr(self, name)
            setattr(self, name, np.empty((cap,) + a.shape[1:]))
        self._fold_at = cap

    def maybe_fold(self, slack_s: float) -> bool:
        """Fold the rows waiting if a block is full and ``slack_s`` (the time to the next
        deadline) exceeds the fold's expected length (``longest_fold_s``) plus 100 us; True
        if it did. The expected length is the longest fold seen, shrinking by 0.5 % at each
        refusal: one fold stretched by a preemption must not stop all later ones."""
        if self.m < self.block:
            return False
        if slack_s < self.longest_fold_s + 100e-6:
            self.longest_fold_s *= 0.995
            return False
        t = time.perf_counter()
        self._fold()
        self.longest_fold_s = max(self.longest_fold_s, time.perf_counter() - t)
        return True

    def extend(self, t_s: np.ndarray, q_ref: np.ndarray, q: np.ndarray) -> None:
        """Append many rows (same result, bit for bit, as :meth:`add` on each row)."""
        i, N = 0, len(t_s)
        while i < N:
            take = min(self._fold_at - self.m, N - i)
            m = self.m
            self._t[m:m + take] = t_s[i:i + take]
            self._ref[m:m + take] = q_ref[i:i + take]
            self._q[m:m + take] = q[i:i + take]
            self.m = m + take
            i += take
            if self.m == self._fold_at:
                self._fold()

    def snapshot(self) -> "TrackingAccumulator":
        """A frozen copy another thread may read: the running state and the rows of the
        current block, copied (a few microseconds; the block is folded by the reader)."""
        out = copy.copy(self)
        for name in ("_sum_e2", "_max_abs", "_ise", "_lag_sum", "_has_run", "_last_moving",
                     "_q0", "_q1", "_qmax", "_qmin"):
            setattr(out, name, getattr(self, name).copy())
        out._t, out._ref, out._q = self._t[:self.m].copy(), self._ref[:self.m].copy(), self._q[:self.m].copy()
        out._private = True
        return out

    def _fold(self) -> None:
        m, n = self.m, self.n
        if m == 0:
            return
        t, ref, q = self._t[:m], self._ref[:m], self._q[:m]
        e = ref - q
        self._sum_e2 += np.einsum("ij,ij->j", e, e)
        np.maximum(self._max_abs, np.abs(e).max(axis=0), out=self._max_abs)
        if self._prev is not None:
            pt, pref, pq = self._prev
            t_ext = np.concatenate(((pt,), t))
            ref_ext = np.concatenate((pref[None], ref))
            q_ext = np.concatenate((pq[None], q))
        else:
            t_ext, ref_ext, q_ext = t, ref, q
        e_ext = ref_ext - q_ext
        e2 = e_ext * e_ext
        if len(t_ext) > 1:
            self._ise += np.sum(0.5 * (e2[1:] + e2[:-1]) * np.diff(t_ext)[:, None], axis=0)
        # lag-compensated RMSE: pairs (ref[k - lag], q[k])
        lag = self.lag_ticks
        if lag > 0:
            hist = np.concatenate((self._lag_hist, ref))
            first = lag - len(self._lag_hist)       # first block row that has a partner
            if first < m:
                j0 = max(0, first)
                el = hist[j0 + len(self._lag_hist) - lag:m + len(self._lag_hist) - lag] - q[j0:]
                self._lag_sum += np.einsum("ij,ij->j", el, el)
                self._lag_count += m - j0
            self._lag_hist = hist[-lag:]
        # steady-state window tail
        self._tail_t = np.concatenate((self._tail_t, t))[-self._w:]
        self._tail_e = np.concatenate((self._tail_e, e))[-self._w:]
        # overshoot of the last motion (see _overshoot)
        if len(ref_ext) > 1:
            moving = np.abs(np.diff(ref_ext, axis=0)) > 1e-12
            for j in range(n):
                idx = np.flatnonzero(moving[:, j])
                if idx.size:
                    gaps = np.flatnonzero(np.diff(idx) > 1)
                    s = int(idx[gaps[-1] + 1]) if gaps.size else int(idx[0])
                    if s == 0 and self._prev is not None and self._last_moving[j] and self._has_run[j]:
                        self._qmax[j] = max(self._qmax[j], q_ext[:, j].max())
                        self._qmin[j] = min(self._qmin[j], q_ext[:, j].min())
                    else:
                        self._has_run[j] = True
                        self._q0[j] = ref_ext[s, j]
                        self._qmax[j] = q_ext[s:, j].max()
                        self._qmin[j] = q_ext[s:, j].min()
                    self._q1[j] = ref_ext[idx[-1] + 1, j]
                elif self._has_run[j]:
                    self._qmax[j] = max(self._qmax[j], q_ext[:, j].max())
                    self._qmin[j] = min(self._qmin[j], q_ext[:, j].min())
            self._last_moving = moving[-1].copy()
        self._prev = (float(t[-1]), ref[-1].copy(), q[-1].copy())
        self.count += m
        self.m = 0

    def rmse_and_max(self) -> tuple[list[float], list[float]]:
        """Per joint (RMSE, max |e|) so far, without folding (what ``status`` shows): two
        reductions over at most one block of rows."""
        e = self._ref[:self.m] - self._q[:self.m]
        count = self.count + self.m
        if not count:
            return [], []
        sum_e2 = self._sum_e2 + np.einsum("ij,ij->j", e, e)
        max_abs = np.maximum(self._max_abs, np.abs(e).max(axis=0)) if self.m else self._max_abs
        return np.sqrt(sum_e2 / count).tolist(), max_abs.tolist()

    def metrics(self) -> list[dict]:
        """Per-joint metrics over every row so far (same keys as :func:`tracking_metrics`)."""
        s = self
        if self.m:
            s = self if getattr(self, "_private", False) else self.snapshot()
            s._fold()
        n = self.n
        if s.count == 0:
            return tracking_metrics(np.empty(0), np.empty((0, n)), np.empty((0, n)))
        rmse = np.sqrt(s._sum_e2 / s.count)
        window = s._tail_t >= s._tail_t[-1] - s.ss_window_s
        ss = np.mean(s._tail_e[window], axis=0)
        lagged = np.sqrt(s._lag_sum / s._lag_count) if s.lag_ticks > 0 and s._lag_count else None
        out = []
        for j in range(n):
            over = None
            if s._has_run[j]:
                step = s._q1[j] - s._q0[j]
                if abs(step) >= MIN_STEP_RAD:
                    beyond = (s._qmax[j] - s._q1[j]) if step > 0 else (s._q1[j] - s._qmin[j])
                    over = float(100.0 * max(0.0, beyond) / abs(step))
            row = dict(joint=j + 1, rmse_rad=float(rmse[j]), max_abs_err_rad=float(s._max_abs[j]),
                       ss_err_rad=float(ss[j]), ise=float(s._ise[j]), overshoot_pct=over)
            if lagged is not None:
                row["rmse_lag_comp_rad"] = float(lagged[j])
            out.append(row)
        return out
