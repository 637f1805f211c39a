"""The reference trajectory of a scenario: quintic joint moves and holds, in one plan.

A :class:`ReferencePlan` starts at the measured pose ``q_start`` and is a sequence of
segments on one time axis (t = 0 at the start of the plan):

    hold  q_start                     for start_delay_s
    move  -> waypoint 1               for move_s[0]    (jtraj: quintic, rest to rest)
    hold  waypoint 1                  for hold_s[0]
    move  -> waypoint 2               for move_s[1]
    ...

Holds of zero length are left out. A waypoint is a joint vector (n,) [rad] or a
:class:`CartesianTarget` (a tool pose): that move is a straight line of the tool in space
(``ctraj`` + ``ctraj_to_joints`` on the firmware's model), refused with the IK report if it
passes near a singularity, beyond a joint limit, or jumps branches.

Each move is sampled on a grid of at most ``sample_period_s`` (the control period by
default) with ``robot_model.trajectory.jtraj``, a block of ``BLOCK_ROWS`` grid points at a
time when :meth:`sample` first needs it (``_quintic_rows``: jtraj's evaluation compiled, the
same values bit for bit), so
that building a plan costs no more than a few tens of microseconds: the firmware builds one
on its tick thread at every start, and a whole plan sampled at once took 1.5-5 ms, an
overrun at every repeat of the scenario. :meth:`sample` interpolates linearly between grid
points, so it costs the same every tick and is exact on the grid (the executive samples at
multiples of its period). Between grid points the
error is at most ``qdd_max h^2 / 8`` in q (1e-6 rad for 8 rad/s^2 at h = 1 ms). Both ends of
every move are exact: q equals the waypoint, qd and qdd are zero, so q and qd are
continuous across segment boundaries. Cartesian moves get qd and qdd by differentiating
the joint samples (``numpy.gradient``), with the ends set to rest.

After a stop, :meth:`remaining_from` builds a new plan from the new measured pose to the
waypoints that are left (the one being moved to, or the next one after a hold).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from hil_jit import jit

from controller_target.hal import ParameterError, joint_array


@dataclass(frozen=True, eq=False)
class CartesianTarget:
    """A waypoint given as the tool pose T (4, 4) in the base frame: reached by a straight line."""

    T: np.ndarray

    def __post_init__(self) -> None:
        T = np.array(self.T, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ParameterError(f"CartesianTarget.T must be a finite (4, 4) transform, got "
                                 f"shape {T.shape}")
        T.flags.writeable = False
        object.__setattr__(self, "T", T)


@jit
def _lerp_into(Q, QD, QDD, k: int, w: float, q, qd, qdd) -> None:
    """Rows ``k`` and ``k + 1`` of the samples, interpolated: ``a[k] + w (a[k + 1] - a[k])``."""
    for j in range(q.shape[0]):
        q[j] = Q[k, j] + w * (Q[k + 1, j] - Q[k, j])
        qd[j] = QD[k, j] + w * (QD[k + 1, j] - QD[k, j])
        qdd[j] = QDD[k, j] + w * (QDD[k + 1, j] - QDD[k, j])


@jit
def _quintic_rows(A, B, C, E, qa, qf, t, knot0: float, dur: float, T2: float, lo: int, hi: int,
                  Q, QD, QDD) -> None:
    """Rows ``lo:hi`` of a rest-to-rest quintic move into ``Q``, ``QD``, ``QDD``:
    ``robot_model.trajectory.jtraj``'s rows compiled, the same IEEE operations in its order
    (``_quintic``'s polynomials in ``s = (t - knot0) / dur`` with its coefficients ``A``..``E``,
    ``T = dur``, ``T2 = T ** 2``; the end ``s == 1`` made exact), so the same values bit for
    bit. As numpy, a block cost 40 us in a tight loop and 200-400 us on the realtime tick
    thread (cold caches), every 64 ms."""
    n = qa.shape[0]
    for i in range(lo, hi):
        s = (t[i] - knot0) / dur
        for j in range(n):
            if s == 1.0:
                Q[i, j], QD[i, j], QDD[i, j] = qf[j], 0.0, 0.0
                continue
            a, b, c, e = A[j], B[j], C[j], E[j]
            Q[i, j] = (((a * s + b) * s + c) * s * s + e) * s + qa[j]
            QD[i, j] = (((5.0 * a * s + 4.0 * b) * s + 3.0 * c) * s * s + e) / dur
            QDD[i, j] = ((20.0 * a * s + 12.0 * b) * s + 6.0 * c) * s / T2


@jit
def _lerp_jerk_into(Q, QD, QDD, k: int, w: float, k2: int, w2: float, ahead: float, q, qd, qdd,
                    jerk) -> None:
    """:func:`_lerp_into` at ``(k, w)``, and ``jerk = (qdd2 - qdd) / ahead`` with ``qdd2``
    the acceleration at ``(k2, w2)`` (the same operations as two samples and numpy's
    subtraction and division)."""
    _lerp_into(Q, QD, QDD, k, w, q, qd, qdd)
    for j in range(q.shape[0]):
        a2 = QDD[k2, j] + w2 * (QDD[k2 + 1, j] - QDD[k2, j])
        jerk[j] = (a2 - qdd[j]) / ahead


def _grid_point(seg, t_s: float) -> tuple[int, float]:
    """The grid row ``k`` of a move at or before ``t_s`` and the fraction ``w`` to the next."""
    tau = t_s - seg.t0_s
    h = seg.t_s[1]  # uniform grid
    k = min(int(tau / h), len(seg.t_s) - 2)
    return k, float((tau - seg.t_s[k]) / h)


BLOCK_ROWS = 64   # grid points a move samples at a time (64 ms at 1 kHz: ~1 us compiled)


class _Samples:
    """The (N, n) samples q, qd, qdd of one move on its grid ``t_s`` (N,): given whole
    (Cartesian lines), or a quintic joint move filled a block of rows at a time on demand."""

    def __init__(self, t_s: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
                 ends: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.t_s, self.q, self.qd, self.qdd = t_s, q, qd, qdd
        self._ends = ends   # (q0, q1) of a lazy jtraj move; None: every row is there
        blocks = -(-t_s.shape[0] // BLOCK_ROWS)
        self._filled = np.zeros(blocks, dtype=bool) if ends is not None else None
        if ends is not None:   # jtraj's coefficients (robot_model.trajectory._quintic)
            from robot_model.trajectory import quintic_coefficients

            q0, q1 = ends
            zero = np.zeros(q0.shape[0])
            self._knot0, dur = float(t_s[0]), t_s[-1] - t_s[0]
            self._dur, self._t2 = float(dur), float(dur) ** 2
            self._coef = quintic_coefficients(q0, q1, zero, zero, float(dur))
            # writable C arrays: the kernel's one compiled signature (a read-only argument
            # would compile another on the tick thread)
            self._qa, self._qf, self._t = (np.array(q0, dtype=np.float64),
                                           np.array(q1, dtype=np.float64),
                                           np.array(t_s, dtype=np.float64))

    @classmethod
    def quintic(cls, q0: np.ndarray, q1: np.ndarray, t_s: np.ndarray) -> "_Samples":
        shape = (t_s.shape[0], q0.shape[0])
        return cls(t_s, np.empty(shape), np.empty(shape), np.empty(shape), (q0, q1))

    def rows(self, k: int) -> None:
        """Make rows ``k`` and ``k + 1`` available."""
        f = self._filled
        if f is None:
            return
        for b in {k // BLOCK_ROWS, (k + 1) // BLOCK_ROWS}:
            if b < f.shape[0] and not f[b]:
                self._fill(b)

    def _fill(self, b: int) -> None:
        """Block ``b``: rows ``lo:hi`` of ``jtraj(q0, q1, t_s)`` (``_quintic_rows``, compiled)."""
        lo = b * BLOCK_ROWS
        hi = min(lo + BLOCK_ROWS, self.t_s.shape[0])
        _quintic_rows(*self._coef, self._qa, self._qf, self._t, self._knot0, self._dur,
                      self._t2, lo, hi, self.q, self.qd, self.qdd)
        self._filled[b] = True

    def whole(self) -> "_Samples":
        if self._filled is not None:
            for b in np.flatnonzero(~self._filled):
                self._fill(int(b))
        return self


@dataclass(frozen=True, eq=False)
class Segment:
    """One piece of the plan on [t0_s, t1_s].

    kind: 'hold', 'move' (jtraj) or 'line' (Cartesian); waypoint: index of the waypoint
    moved to or held at (-1 for the start hold); q0_rad, q1_rad (n,): the ends; for moves
    t_s (N,) (from t0_s) and the samples, q (N, n), qd (N, n), qdd (N, n) (a move's are
    computed when first asked for).
    """

    kind: str
    t0_s: float
    t1_s: float
    waypoint: int
    q0_rad: np.ndarray
    q1_rad: np.ndarray
    t_s: np.ndarray | None = field(default=None, repr=False)
    samples: _Samples | None = field(default=None, repr=False)

    @property
    def duration_s(self) -> float:
        return self.t1_s - self.t0_s

    @property
    def q(self) -> np.ndarray | None:
        return None if self.samples is None else self.samples.whole().q

    @property
    def qd(self) -> np.ndarray | None:
        return None if self.samples is None else self.samples.whole().qd

    @property
    def qdd(self) -> np.ndarray | None:
        return None if self.samples is None else self.samples.whole().qdd


class ReferencePlan:
    """Holds and moves from ``q_start`` through ``waypoints`` (module docstring).

    q_start_rad (n,): the measured pose at the start; waypoints: joint vectors (n,) [rad]
    or :class:`CartesianTarget`; move_s, hold_s: one duration [s] or one per waypoint
    (moves > 0, holds >= 0); start_delay_s >= 0: the first hold; sample_period_s: the grid
    of the precomputed move samples [s]; model: the firmware's ``RobotModel``, needed only
    for Cartesian targets; sigma_threshold: singularity threshold for Cartesian moves.
    """

    def __init__(self, q_start_rad: Any, waypoints: Sequence[Any], move_s: Any, hold_s: Any,
                 start_delay_s: float = 0.0, *, sample_period_s: float = 1e-3,
                 model: Any = None, sigma_threshold: float = 0.01) -> None:
        q0 = np.array(joint_array(q_start_rad, None, "q_start_rad", "rad"))
        n = q0.shape[0]
        count = len(waypoints)
        self.move_s = _per_move(move_s, count, "move_s", positive=True)
        self.hold_s = _per_move(hold_s, count, "hold_s", positive=False)
        if not (math.isfinite(start_delay_s) and start_delay_s >= 0.0):
            raise ParameterError(f"start_delay_s = {start_delay_s!r}: expected a delay >= 0 s")
        if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
            raise ParameterError(f"sample_period_s = {sample_period_s!r}: expected a period > 0 s")
        self.waypoints: tuple[Any, ...] = tuple(
            w if isinstance(w, CartesianTarget) else joint_array(w, n, f"waypoints[{i}]", "rad")
            for i, w in enumerate(waypoints))
        if model is None and any(isinstance(w, CartesianTarget) for w in self.waypoints):
            raise ParameterError("a CartesianTarget waypoint needs the robot model: pass model=")
        self.q_start_rad = q0
        self.start_delay_s = float(start_delay_s)
        self.sample_period_s = float(sample_period_s)
        self._model = model
        self._sigma = float(sigma_threshold)
        self.segments: tuple[Segment, ...] = tuple(self._build())
        self._starts = [s.t0_s for s in self.segments]
        self.total_s = self.segments[-1].t1_s if self.segments else 0.0

    # ------------------------------------------------------------------ building
    def _build(self) -> list[Segment]:
        segs: list[Segment] = []
        t, q = 0.0, self.q_start_rad
        if self.start_delay_s > 0.0:
            segs.append(Segment("hold", 0.0, self.start_delay_s, -1, q, q))
            t = self.start_delay_s
        for i, target in enumerate(self.waypoints):
            seg = self._move(i, target, q, t, float(self.move_s[i]))
            segs.append(seg)
            t, q = seg.t1_s, seg.q1_rad
            if self.hold_s[i] > 0.0:
                segs.append(Segment("hold", t, t + float(self.hold_s[i]), i, q, q))
                t += float(self.hold_s[i])
        return segs

    def _move(self, i: int, target: Any, q0: np.ndarray, t0: float, dur: float) -> Segment:
        from robot_model.trajectory import ctraj, ctraj_to_joints

        steps = max(1, math.ceil(dur / self.sample_period_s * (1.0 - 1e-12)))
        tv = np.linspace(0.0, dur, steps + 1)
        if not isinstance(target, CartesianTarget):
            return Segment("move", t0, t0 + dur, i, q0, target, tv,
                           _Samples.quintic(q0, target, tv))
        Ts = ctraj(self._model.fkine(q0), target.T, tv)
        Q, report = ctraj_to_joints(self._model, Ts, q0, sigma_threshold=self._sigma)
        if not report.ok:
            problems = "; ".join(report.summary().splitlines())
            raise ParameterError(f"Cartesian move to waypoint {i + 1} is not feasible from "
                                 f"q = {np.round(q0, 4).tolist()} rad: {problems}; "
                                 "choose another target, or a joint move")
        Q[0] = q0
        QD = np.gradient(Q, tv, axis=0)
        QDD = np.gradient(QD, tv, axis=0)
        QD[[0, -1]] = 0.0
        QDD[[0, -1]] = 0.0
        return Segment("line", t0, t0 + dur, i, q0, Q[-1].copy(), tv, _Samples(tv, Q, QD, QDD))

    # ------------------------------------------------------------------ queries
    def segment_index(self, t_s: float) -> int:
        """Index of the segment containing ``t_s`` (a boundary belongs to the later segment;
        before 0: 0; at or after the end: the last). -1 for a plan without segments."""
        if not self.segments:
            return -1
        return max(0, bisect.bisect_right(self._starts, t_s) - 1)

    def done(self, t_s: float) -> bool:
        """True once ``t_s`` has reached the end of the plan."""
        return t_s >= self.total_s

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_ref [rad], qd_ref [rad/s], qdd_ref [rad/s^2])`` at ``t_s``, each (n,).

        Before 0: the start pose; after the end: the last pose, at rest.
        """
        zero = np.zeros_like(self.q_start_rad)
        if not self.segments or t_s <= 0.0:
            q = self.q_start_rad if not self.segments else self.segments[0].q0_rad
            return q.copy(), zero, zero.copy()
        if t_s >= self.total_s:
            return self.segments[-1].q1_rad.copy(), zero, zero.copy()
        seg = self.segments[self.segment_index(t_s)]
        if seg.kind == "hold":
            return seg.q0_rad.copy(), zero, zero.copy()
        k, w = _grid_point(seg, t_s)
        n = self.q_start_rad.shape[0]
        q, qd, qdd = np.empty(n), np.empty(n), np.empty(n)
        sm = seg.samples
        sm.rows(k)
        _lerp_into(sm.q, sm.qd, sm.qdd, k, w, q, qd, qdd)
        return q, qd, qdd

    def sample_with_jerk(self, t_s: float, ahead_s: float) -> tuple[np.ndarray, ...]:
        """``sample(t_s)`` and the jerk to the acceleration ``ahead_s`` later:
        ``(q, qd, qdd, (sample(t_s + ahead_s)[2] - qdd) / ahead_s)``, the same values bit
        for bit; the firmware's task loop asks this every 10 ms. Both instants inside one
        move (the common case): one compiled call (``_lerp_jerk_into``), else two samples."""
        t2 = t_s + ahead_s
        if self.segments and 0.0 < t_s and t2 < self.total_s:
            i = self.segment_index(t_s)
            seg = self.segments[i]
            if seg.kind != "hold" and self.segment_index(t2) == i:
                k, w = _grid_point(seg, t_s)
                k2, w2 = _grid_point(seg, t2)
                n = self.q_start_rad.shape[0]
                q, qd, qdd, jerk = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
                sm = seg.samples
                sm.rows(k)
                sm.rows(k2)
                _lerp_jerk_into(sm.q, sm.qd, sm.qdd, k, w, k2, w2, ahead_s, q, qd, qdd, jerk)
                return q, qd, qdd, jerk
        q, qd, qdd = self.sample(t_s)
        return q, qd, qdd, (self.sample(t2)[2] - qdd) / ahead_s

    def remaining_from(self, index: int, q_start_rad: Any,
                       start_delay_s: float = 0.0) -> "ReferencePlan":
        """A new plan from ``q_start_rad`` to the waypoints left after segment ``index``.

        Stopped during a move: that move's waypoint and the rest; during a hold: the
        waypoints after the one held at (all of them for the start hold). Move and hold
        times are those of the remaining waypoints.
        """
        if not 0 <= index < len(self.segments):
            raise ParameterError(f"segment index {index} is out of range "
                                 f"0..{len(self.segments) - 1}")
        seg = self.segments[index]
        first = seg.waypoint if seg.kind != "hold" else seg.waypoint + 1
        return ReferencePlan(q_start_rad, self.waypoints[first:], self.move_s[first:],
                             self.hold_s[first:], start_delay_s,
                             sample_period_s=self.sample_period_s, model=self._model,
                             sigma_threshold=self._sigma)


def _per_move(value: Any, count: int, name: str, positive: bool) -> np.ndarray:
    if np.ndim(value) == 0:
        a = np.full(count, float(value))
    else:
        a = np.array(value, dtype=np.float64).reshape(-1)
    if a.shape != (count,):
        raise ParameterError(f"{name} has {a.shape[0]} values for {count} waypoints: give one "
                             f"value or one per waypoint")
    bad = ~np.isfinite(a) | ((a <= 0.0) if positive else (a < 0.0))
    if bad.any():
        j = int(np.argmax(bad))
        op = "> 0" if positive else ">= 0"
        raise ParameterError(f"{name}[{j}] = {float(a[j])!r}: expected a duration {op} s")
    return a


__all__ = ["CartesianTarget", "ReferencePlan", "Segment"]
