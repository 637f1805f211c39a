"""Inverse kinematics: damped least squares for any arm, analytic for the PUMA560.

Pose error (base frame), used by both solvers and in every success check:

    e = [p* - p ; log3(R* R^T)]   (6,): position error [m], rotation-vector error [rad]
    residual = sqrt(e^T W e),     W = diag(mask)

A result is ``success=True`` only if ``residual <= tol`` *and* (when asked) every joint is
inside its limits; otherwise ``success=False`` and ``reason`` says why. No solver returns a
wrong answer as a success.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from robot_model.errors import RobotModelError
from robot_model.validate import transform, vector

if TYPE_CHECKING:  # pragma: no cover
    from robot_model.model import RobotModel

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class IKResult:
    """Outcome of an inverse-kinematics solve.

    q: (n,) joint angles [rad] (the best found; NaN if there is no candidate at all);
    success: the residual is within tolerance (and limits hold, if checked);
    residual: sqrt(e^T W e) of the pose error e = [dp [m]; dtheta [rad]];
    iterations: solver iterations (0 for the analytic solution);
    reason: '' on success, else why it failed.
    """

    q: np.ndarray
    success: bool
    residual: float
    iterations: int
    reason: str = ""


def pose_error(T_target: np.ndarray, T: np.ndarray) -> np.ndarray:
    """e = [p* - p; log3(R* R^T)], shape (6,), in base-frame axes (see module docstring)."""
    e = np.empty(6)
    e[:3] = T_target[:3, 3] - T[:3, 3]
    e[3:] = pin.log3(T_target[:3, :3] @ T[:3, :3].T)
    return e


def _mask(mask: Any) -> np.ndarray:
    if mask is None:
        return np.ones(6)
    w = vector(mask, 6, "mask")
    if (w < 0).any() or not w.any():
        raise RobotModelError(f"mask must be 6 weights >= 0 for [x, y, z, rx, ry, rz] with at "
                              f"least one > 0 (e.g. [1, 1, 1, 0, 0, 0] for position only), "
                              f"got {w.tolist()}")
    return w


def revolute_mask(model: "RobotModel") -> np.ndarray:
    """(n,) bool: True for revolute joints (their angles may be shifted by 2 pi)."""
    return np.array([j.shortname().startswith(("JointModelR", "JointModelRevolute"))
                     for j in model.pin_model.joints[1:]])


def into_limits(model: "RobotModel", q: np.ndarray, near: np.ndarray | None = None
                ) -> np.ndarray | None:
    """q with revolute angles shifted by multiples of 2 pi into the joint limits (the
    representative closest to ``near``, default q itself), or None if some joint cannot be."""
    lim = model.qlim_rad
    rev = revolute_mask(model)
    ref = q if near is None else near
    out = q.copy()
    for i in range(model.n):
        lo, hi = lim[i]
        if lo <= out[i] <= hi:
            if not rev[i]:
                continue
        elif not rev[i]:
            return None
        if rev[i]:
            k_lo = math.ceil((lo - q[i]) / _TWO_PI - 1e-12)
            k_hi = math.floor((hi - q[i]) / _TWO_PI + 1e-12)
            if k_lo > k_hi:
                return None
            cands = q[i] + _TWO_PI * np.arange(k_lo, k_hi + 1)
            out[i] = float(np.clip(cands[np.argmin(np.abs(cands - ref[i]))], lo, hi))
    return out


def _limit_text(model: "RobotModel", q: np.ndarray) -> str:
    lim = model.qlim_rad
    bad = [f"joint {i + 1} at {q[i]:.4g} rad (limits {lim[i, 0]:.4g}..{lim[i, 1]:.4g})"
           for i in range(model.n) if not lim[i, 0] <= q[i] <= lim[i, 1]]
    return ", ".join(bad)


def ikine(model: "RobotModel", T: Any, q0: Any = None, mask: Any = None, tol: float = 1e-10,
          ilimit: int = 500, check_limits: bool = True, slimit: int = 10, seed: int = 0,
          lambda0: float = 1e-3) -> IKResult:
    """Numerical IK by damped least squares (Levenberg-Marquardt) with random restarts.

    T (4, 4) target tool pose in the base frame; q0 (n,) initial guess [rad] (default: the
    middle of the joint limits); mask (6,) weights on [x, y, z, rx, ry, rz] (base-frame
    axes); tol on the weighted residual; ilimit iterations per search; slimit searches (the
    first from q0, the others from random configurations inside the limits drawn from a
    generator seeded with ``seed``); check_limits: revolute angles are shifted by 2 pi into
    the limits where possible, and a solution outside them is not a success.

    Step: dq = (J^T W J + lambda I)^-1 J^T W e, lambda divided by 10 after a step that
    lowers the residual and multiplied by 10 otherwise; a search ends when lambda exceeds
    1e8 (stuck in a local minimum) or after ilimit iterations.
    """
    Tt = transform(T, "T")
    W = _mask(mask)
    tol = float(tol)
    if not tol > 0.0:
        raise RobotModelError(f"tol must be > 0, got {tol!r}")
    if int(ilimit) < 1 or int(slimit) < 1:
        raise RobotModelError(f"ilimit and slimit must be >= 1, got {ilimit!r}, {slimit!r}")
    n = model.n
    lim = model.qlim_rad
    if q0 is None:
        q = lim.mean(axis=1)
    else:
        q = model.pose(q0) if isinstance(q0, str) else vector(q0, n, "q0", "rad")
    q_start = q.copy()
    m, d = model.pin_model, model.new_data()
    fid = m.getFrameId(model.tool_frame)
    rng = np.random.default_rng(seed)
    sqrtW = np.sqrt(W)

    def err(qk: np.ndarray) -> tuple[np.ndarray, float]:
        pin.forwardKinematics(m, d, qk)
        e = pose_error(Tt, pin.updateFramePlacement(m, d, fid).homogeneous)
        r = float(np.linalg.norm(sqrtW * e))
        return e, r

    total = 0
    best_q, best_r = q.copy(), math.inf       # best non-converged search
    limit_q: np.ndarray | None = None         # a converged search outside the limits
    for search in range(int(slimit)):
        e, r = err(q)
        lam = float(lambda0)
        for _ in range(int(ilimit)):
            if r <= tol:
                break
            total += 1
            pin.computeJointJacobians(m, d, q)
            J = pin.getFrameJacobian(m, d, fid, _LWA)
            JtW = J.T * W
            dq = np.linalg.solve(JtW @ J + lam * np.eye(n), JtW @ e)
            qn = q + dq
            en, rn = err(qn)
            if rn < r:
                q, e, r = qn, en, rn
                lam = max(lam / 10.0, 1e-12)
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        if r <= tol:
            if not check_limits:
                return IKResult(q, True, r, total, "")
            ql = into_limits(model, q, near=q_start)
            if ql is not None:
                return IKResult(ql, True, float(err(ql)[1]), total, "")
            if limit_q is None:
                limit_q = q.copy()
        elif r < best_r:
            best_q, best_r = q.copy(), r
        q = rng.uniform(lim[:, 0], lim[:, 1])
    if limit_q is not None:
        return IKResult(limit_q, False, float(err(limit_q)[1]), total,
                        f"solutions found only outside the joint limits: "
                        f"{_limit_text(model, limit_q)} (check_limits=False accepts them)")
    return IKResult(best_q, False, float(best_r), total,
                    f"no solution within tol {tol:g}: best residual {best_r:.3g} after "
                    f"{int(slimit)} search(es) and {total} iterations; the target is probably "
                    "out of reach (or the mask over-constrains it)")


# ---------------------------------------------------------------- analytic PUMA560
_PUMA_ALPHAS = (math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, 0.0)


def _config(config: str) -> str:
    c = str(config).lower()
    if set(c) - set("lrudnf") or sum(x in c for x in "lr") > 1 or \
            sum(x in c for x in "ud") > 1 or sum(x in c for x in "nf") > 1:
        raise RobotModelError(f"config must pick at most one of l|r (left/right arm), u|d "
                              f"(elbow up/down), n|f (wrist not flipped/flipped), e.g. 'lun' "
                              f"or 'rdf', got {config!r}")
    return ("r" if "r" in c else "l") + ("d" if "d" in c else "u") + ("f" if "f" in c else "n")


def _dh_A(link: Any, theta: float) -> np.ndarray:
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(link.alpha_rad), math.sin(link.alpha_rad)
    return np.array([[ct, -st * ca, st * sa, link.a_m * ct],
                     [st, ct * ca, -ct * sa, link.a_m * st],
                     [0.0, sa, ca, link.d_m],
                     [0.0, 0.0, 0.0, 1.0]])


def _check_puma(model: "RobotModel") -> tuple[Any, ...]:
    dh = model.dh
    why = ""
    if dh is None:
        why = "it has no DH table (loaded from a URDF)"
    elif len(dh) != 6 or any(abs(L.alpha_rad - a) > 1e-12 for L, a in zip(dh, _PUMA_ALPHAS)):
        why = "its DH twists are not the PUMA560's (pi/2, 0, -pi/2, pi/2, -pi/2, 0)"
    elif dh[0].a_m != 0.0 or dh[1].d_m != 0.0 or any(L.a_m != 0.0 for L in dh[3:]) \
            or dh[4].d_m != 0.0 or any(L.offset_rad != 0.0 for L in dh):
        why = "its DH lengths/offsets do not form the PUMA560 arm with a spherical wrist"
    if why:
        raise RobotModelError(f"ikine_a is the analytic solution for the PUMA560 geometry "
                              f"(Paul & Zhang 1986); model {model.name!r} does not qualify: "
                              f"{why}; use ikine() (numerical) instead")
    return tuple(dh)  # type: ignore[arg-type]


def ikine_puma(model: "RobotModel", T: Any, config: str = "lun", tol: float = 1e-10,
               check_limits: bool = False) -> IKResult:
    """Analytic IK of the PUMA560 (Paul & Zhang, IJRR 5(2), 1986, pp. 32-44).

    config picks one of the 8 branches: l/r left or right arm, u/d elbow up or down, n/f
    wrist not flipped or flipped (default 'lun'; missing letters take l, u, n). Follows the
    Toolbox's ``Puma560.ikine_a`` (roboticstoolbox-python 1.5.0): joints 1-3 from the wrist
    centre, joints 4-6 as ZYZ Euler angles of the wrist rotation (q5 negated because
    alpha4 > 0). Angles are wrapped to [-pi, pi); with check_limits they are shifted by
    2 pi into the joint limits where possible, and a branch outside them is not a success.
    The answer is checked by forward kinematics: success means residual <= tol.
    """
    dh = _check_puma(model)
    cfg = _config(config)
    Tt = transform(T, "T")
    m = model.pin_model
    tool = m.frames[m.getFrameId(model.tool_frame)].placement.homogeneous  # Tz(d6)Tx(a6)Rx(a6)
    T_arm = Tt
    d1, a2, a3, d3, d4 = dh[0].d_m, dh[1].a_m, dh[2].a_m, dh[2].d_m, dh[3].d_m
    nan = np.full(6, np.nan)
    # wrist centre (the tool frame minus the link-6 translation along its own axes)
    Pw = (T_arm @ np.linalg.inv(tool))[:3, 3]
    px, py, pz = Pw[0], Pw[1], Pw[2] - d1
    r = math.hypot(px, py)
    if r < abs(d3) or r == 0.0:
        return IKResult(nan, False, math.inf, 0,
                        f"out of reach: the wrist centre is {r:.4g} m from the waist axis, "
                        f"closer than the shoulder offset {abs(d3):.4g} m")
    if cfg[0] == "r":
        t1 = math.atan2(py, px) + math.asin(d3 / r)
    else:
        t1 = math.atan2(py, px) + math.pi - math.asin(d3 / r)
    n2 = 1.0 if cfg[1] == "u" else -1.0
    if cfg[0] == "l":
        n2 = -n2
    v114 = px * math.cos(t1) + py * math.sin(t1)
    rr = math.hypot(v114, pz)
    c = (a2 ** 2 - d4 ** 2 - a3 ** 2 + v114 ** 2 + pz ** 2) / (2.0 * a2 * rr)
    if not -1.0 <= c <= 1.0:
        return IKResult(nan, False, math.inf, 0,
                        f"out of reach: the wrist centre is {rr:.4g} m from the shoulder, "
                        "outside the arm's reach")
    t2 = math.atan2(pz, v114) + n2 * math.acos(c)
    num = math.cos(t2) * v114 + math.sin(t2) * pz - a2
    den = math.cos(t2) * pz - math.sin(t2) * v114
    t3 = math.atan2(a3, d4) - math.atan2(num, den)
    theta = [_wrap(t1), _wrap(t2), _wrap(t3)]
    T13 = _dh_A(dh[0], theta[0]) @ _dh_A(dh[1], theta[1]) @ _dh_A(dh[2], theta[2])
    Td4 = np.eye(4)
    Td4[2, 3] = d4
    R = (np.linalg.inv(T13 @ Td4) @ T_arm @ np.linalg.inv(tool))[:3, :3]
    phi, th, psi = _eul_zyz(R, flip=cfg[2] == "f")
    q = np.array(theta + [phi, th, psi])
    if dh[3].alpha_rad > 0:
        q[4] = -q[4]
    q = np.array([_wrap(x) for x in q])
    reason = ""
    if check_limits:
        ql = into_limits(model, q)
        if ql is None:
            reason = f"branch {cfg!r} is outside the joint limits: {_limit_text(model, q)}"
        else:
            q = ql
    e = pose_error(Tt, model.fkine(q))
    res = float(np.linalg.norm(e))
    if res > tol and not reason:
        reason = f"solution does not reach the pose: residual {res:.3g} > tol {tol:g}"
    return IKResult(q, not reason, res, 0, reason)


def _wrap(a: float) -> float:
    """Angle in [-pi, pi)."""
    return (a + math.pi) % _TWO_PI - math.pi


def _eul_zyz(R: np.ndarray, flip: bool = False) -> tuple[float, float, float]:
    """ZYZ Euler angles (phi, theta, psi) with R = Rz(phi) Ry(theta) Rz(psi).

    theta in [0, pi] (or [-pi, 0] with flip, phi + pi); at theta = 0 the split of phi + psi
    is arbitrary and phi = 0 is taken (the Toolbox's ``tr2eul``).
    """
    eps = np.finfo(float).eps
    if abs(R[0, 2]) < 10 * eps and abs(R[1, 2]) < 10 * eps:
        phi = 0.0
        sp, cp = 0.0, 1.0
    else:
        phi = math.atan2(R[1, 2], R[0, 2])
        if flip:
            phi += math.pi
        sp, cp = math.sin(phi), math.cos(phi)
    theta = math.atan2(cp * R[0, 2] + sp * R[1, 2], R[2, 2])
    psi = math.atan2(-sp * R[0, 0] + cp * R[1, 0], -sp * R[0, 1] + cp * R[1, 1])
    return phi, theta, psi
