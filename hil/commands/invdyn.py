"""``hil invdyn``: joint torques along a trajectory (the seed's inverse-dynamics module).

Input: a quintic ``jtraj`` between two poses (``--q0 qz --qf qr --duration 5 --dt 0.001``;
named poses or comma-separated joint vectors), or ``--input FILE``: a CSV whose header has
columns q1..qn, qd1..qdn, qdd1..qddn (optionally t) or an NPZ with arrays q, qd, qdd (N, n)
(optionally t). Output: tau = rne(q, qd, qdd) per sample [N m] (armature included unless
``--no-armature``; ``--friction`` adds the dataset's joint friction as the Toolbox's rne
does), written to ``--out`` (.csv with columns t, tau1..taun, or .npz), a summary of the peak
|tau| per joint and when it occurs, flags for samples near a singularity (smallest singular
value of jacob0 below ``--sigma-threshold``) or above the joint peak torques, and an optional
PNG plot (``--plot``).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

import hil_config.schema as C
from robot_model import RobotModel, RobotModelError
from robot_model.trajectory import jtraj

from hil.errors import UserError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "invdyn", help="joint torques along a trajectory (inverse dynamics)",
        description=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("trajectory (a jtraj, or --input)")
    src.add_argument("--q0", metavar="POSE", help="start pose: a name (qz, qr, qs, qn) or "
                     "comma-separated joint angles [rad]")
    src.add_argument("--qf", metavar="POSE", help="final pose, as --q0")
    src.add_argument("--duration", type=float, default=5.0, metavar="S",
                     help="jtraj duration [s] (default 5)")
    src.add_argument("--dt", type=float, default=0.001, metavar="S",
                     help="sample period [s] (default 0.001); also the period of an --input "
                          "file without a t column")
    src.add_argument("--input", metavar="FILE", help="CSV (q1..qn, qd1..qdn, qdd1..qddn[, t]) "
                     "or NPZ (q, qd, qdd[, t]) instead of a jtraj")
    rob = p.add_argument_group("robot")
    rob.add_argument("--config", metavar="FILE", help="session config (robot.model, payload)")
    rob.add_argument("--robot", metavar="MODEL", help="'puma560' or a URDF path (default: "
                     "robot.model of --config, else puma560)")
    rob.add_argument("--payload-kg", type=float, metavar="KG",
                     help="payload at the tool flange [kg] (default: the config's)")
    rob.add_argument("--no-armature", action="store_true",
                     help="leave out the reflected rotor inertia Jm G^2")
    rob.add_argument("--friction", action="store_true",
                     help="add the joint friction torque (viscous + Coulomb from the dataset)")
    out = p.add_argument_group("output")
    out.add_argument("--out", metavar="FILE", help="torque table: .csv (t, tau1..taun) or .npz")
    out.add_argument("--plot", metavar="PNG", help="write a plot of tau and q")
    out.add_argument("--sigma-threshold", type=float, default=0.01, metavar="S",
                     help="flag samples with sigma_min(jacob0) below this (default 0.01)")
    p.set_defaults(func=run)


# ---------------------------------------------------------------- inputs
def _model(args: argparse.Namespace) -> RobotModel:
    cfg = C.load(args.config)
    robot = cfg.robot
    name = args.robot or robot.model
    payload = robot.payload_kg if args.payload_kg is None else args.payload_kg
    if not math.isfinite(payload) or payload < 0:
        raise UserError(f"--payload-kg must be >= 0 kg, got {payload!r}")
    try:
        m = (RobotModel.puma560(armature=not args.no_armature) if name.lower() == "puma560"
             else RobotModel.from_urdf(name, armature=not args.no_armature))
        if payload > 0:
            m = m.with_payload(payload, robot.payload_com_m)
    except RobotModelError as exc:
        raise UserError(str(exc)) from None
    return m


def _pose(m: RobotModel, text: str, flag: str) -> np.ndarray:
    text = text.strip()
    if text in m.named_poses:
        return m.pose(text)
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise UserError(f"{flag} {text!r} is neither a known pose ({', '.join(m.named_poses)}) "
                        f"nor {m.n} comma-separated joint angles in rad") from None
    if len(values) != m.n or not all(math.isfinite(v) for v in values):
        raise UserError(f"{flag} {text!r}: expected a pose name ({', '.join(m.named_poses)}) "
                        f"or {m.n} finite comma-separated joint angles in rad, got "
                        f"{len(values)} value(s)")
    return np.array(values)


def _jtraj(m: RobotModel, args: argparse.Namespace) -> tuple[np.ndarray, ...]:
    if not args.q0 or not args.qf:
        raise UserError("give a trajectory: --q0 POSE --qf POSE (with --duration, --dt), or "
                        "--input FILE")
    if not math.isfinite(args.duration) or args.duration <= 0:
        raise UserError(f"--duration must be > 0 s, got {args.duration!r}")
    steps = int(round(args.duration / args.dt))
    if steps < 1 or abs(steps * args.dt - args.duration) > 1e-9 * max(1.0, args.duration):
        raise UserError(f"--duration {args.duration:g} s is not a whole number of --dt "
                        f"{args.dt:g} s steps; pick values that divide")
    t = np.linspace(0.0, args.duration, steps + 1)
    tr = jtraj(_pose(m, args.q0, "--q0"), _pose(m, args.qf, "--qf"), t)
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


def _input(m: RobotModel, args: argparse.Namespace) -> tuple[np.ndarray, ...]:
    if args.q0 or args.qf:
        raise UserError("give either --input FILE or --q0/--qf, not both")
    path = Path(args.input)
    try:
        data = _read_npz(path, m.n) if path.suffix.lower() == ".npz" else _read_csv(path, m.n)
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
        t = np.arange(q.shape[0]) * args.dt
    elif t.shape != (q.shape[0],) or not np.isfinite(t).all():
        raise UserError(f"{path}: t must be one finite number per sample")
    return t, q, qd, qdd


# ---------------------------------------------------------------- outputs
def _write(path: Path, t: np.ndarray, tau: np.ndarray) -> None:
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


def _plot(path: Path, m: RobotModel, t: np.ndarray, q: np.ndarray, tau: np.ndarray,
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


def _sigma_min(m: RobotModel, q: np.ndarray) -> np.ndarray:
    J = np.stack([m.jacob0(qk) for qk in q])
    return np.linalg.svd(J, compute_uv=False)[:, -1]


def _spans(t: np.ndarray, mask: np.ndarray) -> str:
    idx = np.flatnonzero(mask)
    count = "every sample" if idx.size == mask.size else f"{idx.size} sample(s)"
    return f"{count}, t = {t[idx[0]]:g} .. {t[idx[-1]]:g} s"


def _lost_motion(m: RobotModel, q_rad: np.ndarray) -> str:
    """Which joints a singularity involves at one pose ``q_rad`` (n,): the large entries of
    the right singular vector of jacob0 for its smallest singular value (the joint motion
    that moves the tool least), e.g. "4, 6" at a PUMA wrist singularity (q5 = 0: the axes
    of joints 4 and 6 aligned)."""
    _, s, vt = np.linalg.svd(m.jacob0(q_rad))
    v = np.abs(vt[len(s) - 1])
    joints = ", ".join(str(j + 1) for j in np.flatnonzero(v >= 0.25 * v.max()))
    pose = ", ".join(f"{x:.3g}" for x in q_rad)
    return f"there joint(s) {joints} can turn without moving the tool (q = [{pose}] rad)"


def run(args: argparse.Namespace) -> int:
    if not math.isfinite(args.dt) or args.dt <= 0:
        raise UserError(f"--dt must be > 0 s, got {args.dt!r}")
    m = _model(args)
    t, q, qd, qdd = _input(m, args) if args.input else _jtraj(m, args)
    tau = m.rne_batch(q, qd, qdd)
    if args.friction:
        tau = tau - m.drive.friction(qd)  # (N, n): friction opposes motion
    peak = m.drive.peak_torque_nm
    what = (f"{m.name} (armature {'on' if m.armature else 'off'}, friction "
            f"{'on' if args.friction else 'off'}"
            f"{f', payload {m.payload_kg:g} kg' if m.payload_kg else ''})")
    print(f"inverse dynamics of {what}: {len(t)} samples, t = {t[0]:g} .. {t[-1]:g} s")
    print(f"{'joint':>5}  {'peak |tau| [N m]':>16}  {'at t [s]':>9}  {'limit [N m]':>11}")
    absmax = np.abs(tau)
    for j in range(m.n):
        k = int(np.argmax(absmax[:, j]))
        print(f"{j + 1:>5}  {absmax[k, j]:>16.4g}  {t[k]:>9.4g}  {peak[j]:>11.4g}")
    sig = _sigma_min(m, q)
    near = sig < args.sigma_threshold
    if near.any():
        worst = int(np.argmin(sig))
        print(f"near a singularity (sigma_min < {args.sigma_threshold:g}): {_spans(t, near)}; "
              f"lowest sigma_min {sig.min():.3g} at t = {t[worst]:g} s; "
              f"{_lost_motion(m, q[worst])}")
    else:
        print(f"near a singularity (sigma_min < {args.sigma_threshold:g}): none "
              f"(lowest {sig.min():.3g})")
    over = absmax > peak
    if over.any():
        joints = ", ".join(str(j + 1) for j in np.flatnonzero(over.any(axis=0)))
        print(f"above the joint peak torque: {_spans(t, over.any(axis=1))} (joint(s) {joints})")
    else:
        print("above the joint peak torque: none")
    if args.out:
        _write(Path(args.out), t, tau)
        print(f"wrote {args.out} ({len(t)} rows: t, tau1..tau{m.n})")
    if args.plot:
        _plot(Path(args.plot), m, t, q, tau, f"hil invdyn: {what}")
        print(f"wrote {args.plot}")
    return 0
