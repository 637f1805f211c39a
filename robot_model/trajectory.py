"""Trajectories: quintic joint-space moves (``jtraj``), straight Cartesian lines (``ctraj``)
and their conversion to joints by IK (``ctraj_to_joints``).

Quintic segment from q_a to q_b over duration T with boundary velocities v_a, v_b and zero
boundary accelerations (the Toolbox's ``jtraj`` polynomial), s = (t - t_a) / T in [0, 1]:

    q(s) = A s^5 + B s^4 + C s^3 + E s + F
    A = 6 (q_b - q_a) - 3 (v_a + v_b) T,   B = -15 (q_b - q_a) + (8 v_a + 7 v_b) T,
    C = 10 (q_b - q_a) - (6 v_a + 4 v_b) T, E = v_a T, F = q_a
    qd = dq/ds / T,  qdd = d2q/ds2 / T^2
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from robot_model.errors import RobotModelError
from robot_model.validate import matrix, transform, vector

if TYPE_CHECKING:  # pragma: no cover
    from robot_model.model import RobotModel


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Sampled joint trajectory: t (N,) [s], q (N, n) [rad], qd (N, n) [rad/s],
    qdd (N, n) [rad/s^2]."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @property
    def n(self) -> int:
        return int(self.q.shape[1])

    def __len__(self) -> int:
        return int(self.t.shape[0])


def time_vector(t: Any, name: str = "t") -> np.ndarray:
    """An int N >= 2 (-> linspace(0, 1, N), unit duration) or a strictly increasing (N,)
    time vector [s] with N >= 2."""
    if isinstance(t, (int, np.integer)) and not isinstance(t, bool):
        if t < 2:
            raise RobotModelError(f"{name} as a sample count must be >= 2, got {t}")
        return np.linspace(0.0, 1.0, int(t))
    tv = matrix(t, (None,), name)
    if tv.shape[0] < 2:
        raise RobotModelError(f"{name} must have at least 2 samples, got {tv.shape[0]}")
    if not (np.diff(tv) > 0).all():
        k = int(np.argmax(np.diff(tv) <= 0))
        raise RobotModelError(f"{name} must be strictly increasing; {name}[{k + 1}] = "
                              f"{tv[k + 1]!r} follows {tv[k]!r}")
    return tv


def quintic_coefficients(qa: np.ndarray, qb: np.ndarray, va: np.ndarray, vb: np.ndarray,
                         T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The coefficients (A, B, C, E), each (n,), of a quintic segment from ``qa`` at ``va``
    to ``qb`` at ``vb`` over ``T``, at rest in acceleration at both ends:
    ``q(s) = (((A s + B) s + C) s^2 + E) s + qa``."""
    dq = qb - qa
    A = 6.0 * dq - 3.0 * (va + vb) * T
    B = -15.0 * dq + (8.0 * va + 7.0 * vb) * T
    C = 10.0 * dq - (6.0 * va + 4.0 * vb) * T
    E = va * T
    return A, B, C, E


def _quintic(qa: np.ndarray, qb: np.ndarray, va: np.ndarray, vb: np.ndarray, T: float,
             s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One quintic segment evaluated at s (M,); returns q, qd, qdd, each (M, n)."""
    A, B, C, E = quintic_coefficients(qa, qb, va, vb, T)
    s = s[:, None]
    q = (((A * s + B) * s + C) * s * s + E) * s + qa
    qd = (((5.0 * A * s + 4.0 * B) * s + 3.0 * C) * s * s + E) / T
    qdd = ((20.0 * A * s + 12.0 * B) * s + 6.0 * C) * s / T ** 2
    return q, qd, qdd


def jtraj(q0: Any, qf: Any, t: Any, qd0: Any = None, qd1: Any = None, via: Any = None,
          via_t_s: Any = None) -> Trajectory:
    """Quintic joint-space trajectory from q0 to qf sampled at t (module docstring).

    q0, qf (n,) [rad]; t a strictly increasing time vector [s] (or an int N: N samples of a
    unit-duration move); qd0, qd1 (n,) boundary velocities [rad/s] (default 0); boundary
    accelerations are 0. via (k, n): intermediate poses, passed at times via_t_s (k,)
    strictly inside (t[0], t[-1]) (default: equally spaced); the velocity at a via point is
    the mean of the adjacent segment slopes, or 0 for a joint whose slope changes sign
    (Craig's heuristic), the acceleration there is 0.
    """
    shape = np.shape(q0)
    if len(shape) != 1 or shape[0] == 0:
        raise RobotModelError(f"q0 must be a joint vector of shape (n,), got shape {shape}")
    n = shape[0]
    qa = vector(q0, n, "q0", "rad")
    qb = vector(qf, n, "qf", "rad")
    tv = time_vector(t)
    va = np.zeros(n) if qd0 is None else vector(qd0, n, "qd0", "rad/s")
    vb = np.zeros(n) if qd1 is None else vector(qd1, n, "qd1", "rad/s")
    if via is None or np.size(via) == 0:
        points = np.stack([qa, qb])
        knots = np.array([tv[0], tv[-1]])
    else:
        vias = matrix(np.atleast_2d(via), (None, n), "via")
        k = vias.shape[0]
        if via_t_s is None:
            knots = np.linspace(tv[0], tv[-1], k + 2)
        else:
            tk = matrix(np.atleast_1d(via_t_s), (k,), "via_t_s")
            knots = np.concatenate([[tv[0]], tk, [tv[-1]]])
            if not (np.diff(knots) > 0).all():
                raise RobotModelError(f"via_t_s must be strictly increasing and inside "
                                      f"({tv[0]:g}, {tv[-1]:g}) s, got {tk.tolist()}")
        points = np.vstack([qa, vias, qb])
    S = points.shape[0] - 1
    durations = np.diff(knots)
    vel = np.zeros((S + 1, n))
    vel[0], vel[-1] = va, vb
    slopes = np.diff(points, axis=0) / durations[:, None]
    for i in range(1, S):
        a, b = slopes[i - 1], slopes[i]
        vel[i] = np.where(np.sign(a) == np.sign(b), 0.5 * (a + b), 0.0)
    seg = np.clip(np.searchsorted(knots, tv, side="right") - 1, 0, S - 1)
    Q, QD, QDD = (np.empty((tv.shape[0], n)) for _ in range(3))
    for i in range(S):
        idx = np.flatnonzero(seg == i)
        if idx.size == 0:
            continue
        s = (tv[idx] - knots[i]) / durations[i]
        Q[idx], QD[idx], QDD[idx] = _quintic(points[i], points[i + 1], vel[i], vel[i + 1],
                                             float(durations[i]), s)
        end = idx[s == 1.0]  # make the segment end exact (the polynomial rounds there)
        Q[end], QD[end], QDD[end] = points[i + 1], vel[i + 1], 0.0
    return Trajectory(tv, Q, QD, QDD)


def ctraj(T0: Any, T1: Any, t: Any) -> np.ndarray:
    """Straight-line Cartesian trajectory from pose T0 to T1, (N, 4, 4).

    The tool origin moves on the segment p(s) = p0 + s (p1 - p0) and the orientation
    rotates about one fixed axis, R(s) = R0 exp(s log(R0^T R1)) (slerp); s(t) is the quintic
    0 -> 1 over t (zero velocity and acceleration at both ends). t as for :func:`jtraj`.
    """
    A = transform(T0, "T0")
    B = transform(T1, "T1")
    tv = time_vector(t)
    s = jtraj(np.zeros(1), np.ones(1), tv).q[:, 0]
    w = pin.log3(A[:3, :3].T @ B[:3, :3])
    out = np.empty((tv.shape[0], 4, 4))
    for k, sk in enumerate(s):
        out[k] = np.eye(4)
        out[k, :3, :3] = A[:3, :3] @ pin.exp3(sk * w)
        out[k, :3, 3] = A[:3, 3] + sk * (B[:3, 3] - A[:3, 3])
    return out


@dataclass(frozen=True, eq=False)
class CtrajReport:
    """What happened converting a Cartesian path to joints (indices are sample numbers).

    sigma_min (N,): smallest singular value of jacob0 at each solution (NaN if failed);
    residual (N,): IK residual; near_singular: sigma_min < sigma_threshold; beyond_limits:
    a joint outside its limits; failed: IK did not converge (that row of Q is NaN);
    jumps: some joint moved more than max_step_rad from the previous sample.
    """

    sigma_min: np.ndarray
    residual: np.ndarray
    near_singular: tuple[int, ...]
    beyond_limits: tuple[int, ...]
    failed: tuple[int, ...]
    jumps: tuple[int, ...]
    sigma_threshold: float
    max_step_rad: float

    @property
    def ok(self) -> bool:
        """No sample near a singularity, beyond a limit, failed or jumping."""
        return not (self.near_singular or self.beyond_limits or self.failed or self.jumps)

    def summary(self) -> str:
        """One line per kind of problem, or 'ok'."""
        parts = []
        for label, idx in (("near a singularity (sigma_min < "
                            f"{self.sigma_threshold:g})", self.near_singular),
                           ("beyond a joint limit", self.beyond_limits),
                           ("IK failed", self.failed),
                           (f"joint step > {self.max_step_rad:g} rad", self.jumps)):
            if idx:
                parts.append(f"{len(idx)} sample(s) {label}: first {idx[0]}, last {idx[-1]}")
        return "\n".join(parts) if parts else "ok"


def ctraj_to_joints(model: "RobotModel", Ts: Any, q0: Any, sigma_threshold: float = 0.01,
                    max_step_rad: float = 0.5, tol: float = 1e-10, ilimit: int = 200
                    ) -> tuple[np.ndarray, CtrajReport]:
    """Joint angles along a pose sequence, by IK seeded with the previous solution.

    Ts (N, 4, 4) tool poses; q0 (n,) or a pose name: the seed for the first sample. Each
    sample is one damped-least-squares search from the previous solution (no random
    restarts, no 2 pi shifts), so the arm stays on its branch; problems are reported in the
    :class:`CtrajReport` instead of being papered over. Returns Q (N, n) [rad] and the report.
    """
    from robot_model.ik import ikine

    T = matrix(Ts, (None, 4, 4), "Ts")
    q = model.pose(q0) if isinstance(q0, str) else vector(q0, model.n, "q0", "rad")
    N, n = T.shape[0], model.n
    lim = model.qlim_rad
    Q = np.full((N, n), np.nan)
    sig = np.full(N, np.nan)
    res = np.full(N, np.nan)
    near, beyond, failed, jumps = [], [], [], []
    prev = None
    for k in range(N):
        r = ikine(model, T[k], q0=q, tol=tol, ilimit=ilimit, check_limits=False, slimit=1)
        res[k] = r.residual
        if not r.success:
            failed.append(k)
            continue
        Q[k] = q = r.q
        sig[k] = model.sigma_min(q)
        if sig[k] < sigma_threshold:
            near.append(k)
        if ((q < lim[:, 0]) | (q > lim[:, 1])).any():
            beyond.append(k)
        if prev is not None and np.abs(q - prev).max() > max_step_rad:
            jumps.append(k)
        prev = q
    report = CtrajReport(sig, res, tuple(near), tuple(beyond), tuple(failed), tuple(jumps),
                         float(sigma_threshold), float(max_step_rad))
    return Q, report
