"""The engine of ``hil invdyn`` (the verb is :mod:`hil.commands.invdyn`): joint torques
along a trajectory, tau = rne(q, qd, qdd) per sample, from a quintic jtraj or a CSV/NPZ file;
the smallest singular value of jacob0 per sample and the joints a singularity involves;
the torque table (.csv or .npz) and its plot."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

import hil_config.schema as C
from robot_model import RobotModel, RobotModelError
from robot_model.trajectory import jtraj

from hil.errors import UserError


# ---------------------------------------------------------------- inputs
def load_robot(config: str | None, robot: str | None, payload_kg: float | None,
               armature: bool) -> RobotModel:
    """The arm: ``robot`` ('puma560' or a URDF path; default the config's ``robot.model``)
    with the config's payload unless ``payload_kg`` is given, armature on or off."""
    cfg = C.load(config)
    name = robot or cfg.robot.model
    payload = cfg.robot.payload_kg if payload_kg is None else payload_kg
    if not math.isfinite(payload) or payload < 0:
        raise UserError(f"--payload-kg must be >= 0 kg, got {payload!r}")
    try:
        m = (RobotModel.puma560(armature=armature) if name.lower() == "puma560"
             else RobotModel.from_urdf(name, armature=armature))
        if payload > 0:
            m = m.with_payload(payload, cfg.robot.payload_com_m)
    except RobotModelError as exc:
        raise UserError(str(exc)) from None
    return m


def jtraj_samples(q0: np.ndarray, qf: np.ndarray, duration_s: float,
                  steps: int) -> tuple[np.ndarray, ...]:
    """(t, q, qd, qdd) of a quintic jtraj from ``q0`` to ``qf`` in ``steps`` equal steps."""
    tr = jtraj(q0, qf, np.linspace(0.0, duration_s, steps + 1))
    return tr.t, tr.q, tr.qd, tr.qdd


def _read_csv(path: Path, n: int) -> dict[str, np.ndarray]:
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader, [])]
        rows = [r for r in reader if r and any(c.strip() for c in r)]
    need = [f"{p}{j}" for p in ("q", "qd", "qdd") for j in range(1, n + 1)]
    missing = [c for c in need if c not in header]
    if missing:
        raise UserError(f"{path}: missing column(s) {', '.join(missing)}; expected a header "
                        f"with q1..q{n}, qd1..qd{n}, qdd1..qdd{n} (and optionally t), got "
                        f"{','.join(header) or 'an empty file'}")
    data = np.empty((len(rows), len(header)))
    for i, r in enumerate(rows, start=2):
        if len(r) != len(header):
            raise UserError(f"{path} line {i}: {len(r)} fields, the header has {len(header)}")
        for j, cell in enumerate(r):
            try:
                data[i - 2, j] = float(cell)
            except ValueError:
                raise UserError(f"{path} line {i}, column {header[j]}: {cell!r} is not a "
                                "number") from None
    col = {h: k for k, h in enumerate(header)}
    out = {p: data[:, [col[f"{p}{j}"] for j in range(1, n + 1)]] for p in ("q", "qd", "qdd")}
    if "t" in col:
        out["t"] = data[:, col["t"]]
    return out


def _read_npz(path: Path, n: int) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k], dtype=float) for k in z.files}
    except (ValueError, OSError) as exc:
        raise UserError(f"cannot read {path} as NPZ: {exc}") from None
    missing = [k for k in ("q", "qd", "qdd") if k not in arrays]
    if missing:
        raise UserError(f"{path}: missing array(s) {', '.join(missing)}; expected q, qd, qdd "
                        f"of shape (N, {n}) (and optionally t), got {', '.join(arrays) or 'none'}")
    for k in ("q", "qd", "qdd"):
        if arrays[k].ndim != 2 or arrays[k].shape[1] != n:
            raise UserError(f"{path}: array {k} must have shape (N, {n}), got {arrays[k].shape}")
    return arrays


def read_samples(path: Path, n: int, dt: float) -> tuple[np.ndarray, ...]:
    """(t, q, qd, qdd) from a CSV or NPZ file of ``n`` joints; t from the file's t column,
    else one sample per ``dt``."""
    try:
        data = _read_npz(path, n) if path.suffix.lower() == ".npz" else _read_csv(path, n)
    except OSError as exc:
        raise UserError(f"cannot read input file {str(path)!r}: {exc.strerror or exc}") from None
    q, qd, qdd = data["q"], data["qd"], data["qdd"]
    if not q.shape == qd.shape == qdd.shape or q.shape[0] == 0:
        raise UserError(f"{path}: q, qd and qdd must have the same number (>= 1) of samples, "
                        f"got {q.shape[0]}, {qd.shape[0]}, {qdd.shape[0]}")
    for k, a in (("q", q), ("qd", qd), ("qdd", qdd)):
        if not np.isfinite(a).all():
            r, c = np.argwhere(~np.isfinite(a))[0]
            raise UserError(f"{path}: {k}{c + 1} of sample {r} is {a[r, c]!r}; every value "
                            "must be a finite number")
    t = data.get("t")
    if t is None:
        t = np.arange(q.shape[0]) * dt
    elif t.shape != (q.shape[0],) or not np.isfinite(t).all():
        raise UserError(f"{path}: t must be one finite number per sample")
    return t, q, qd, qdd


# ---------------------------------------------------------------- torques
def torques(m: RobotModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray,
            friction: bool) -> np.ndarray:
    """tau = rne(q, qd, qdd) per sample (N, n) [N m]; ``friction`` adds the dataset's joint
    friction as the Toolbox's rne does (it opposes motion)."""
    tau = m.rne_batch(q, qd, qdd)
    if friction:
        tau = tau - m.drive.friction(qd)  # (N, n): friction opposes motion
    return tau


def sigma_min(m: RobotModel, q: np.ndarray) -> np.ndarray:
    J = np.stack([m.jacob0(qk) for qk in q])
    return np.linalg.svd(J, compute_uv=False)[:, -1]


def lost_motion(m: RobotModel, q_rad: np.ndarray) -> list[int]:
    """Which joints (1-based) a singularity involves at one pose ``q_rad`` (n,): the large
    entries of the right singular vector of jacob0 for its smallest singular value (the
    joint motion that moves the tool least), e.g. [4, 6] at a PUMA wrist singularity
    (q5 = 0: the axes of joints 4 and 6 aligned)."""
    _, s, vt = np.linalg.svd(m.jacob0(q_rad))
    v = np.abs(vt[len(s) - 1])
    return [int(j) + 1 for j in np.flatnonzero(v >= 0.25 * v.max())]


# ---------------------------------------------------------------- outputs
def write_torques(path: Path, t: np.ndarray, tau: np.ndarray) -> None:
    n = tau.shape[1]
    try:
        if path.suffix.lower() == ".npz":
            np.savez(path, t=t, tau=tau)
        else:
            header = ",".join(["t"] + [f"tau{j}" for j in range(1, n + 1)])
            np.savetxt(path, np.column_stack([t, tau]), delimiter=",", header=header,
                       comments="", fmt="%.12g")
    except OSError as exc:
        raise UserError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None


def plot_torques(path: Path, m: RobotModel, t: np.ndarray, q: np.ndarray, tau: np.ndarray,
          title: str) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7.5), dpi=110)
    FigureCanvasAgg(fig)
    ax_tau, ax_q = fig.subplots(2, 1, sharex=True, height_ratios=[3, 2])
    for j in range(m.n):
        ax_tau.plot(t, tau[:, j], lw=1.4, label=f"joint {j + 1}")
        ax_q.plot(t, q[:, j], lw=1.4, label=f"q{j + 1}")
    ax_tau.set_ylabel("joint torque tau [N m]")
    ax_tau.set_title(title, fontsize=10)
    ax_tau.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax_q.set_ylabel("joint angle q [rad]")
    ax_q.set_xlabel("time t [s]")
    ax_q.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    for ax in (ax_tau, ax_q):
        ax.grid(True, alpha=0.35)
    fig.tight_layout()
    try:
        fig.savefig(path, format="png")
    except OSError as exc:
        raise UserError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None
