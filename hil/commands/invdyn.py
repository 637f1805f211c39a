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
import math
from pathlib import Path

import numpy as np

from robot_model import RobotModel

from hil import invdyn as E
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


# ---------------------------------------------------------------- arguments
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
    return E.jtraj_samples(_pose(m, args.q0, "--q0"), _pose(m, args.qf, "--qf"), args.duration,
                           steps)


# ---------------------------------------------------------------- printing
def _spans(t: np.ndarray, mask: np.ndarray) -> str:
    idx = np.flatnonzero(mask)
    count = "every sample" if idx.size == mask.size else f"{idx.size} sample(s)"
    return f"{count}, t = {t[idx[0]]:g} .. {t[idx[-1]]:g} s"


def _lost_motion(m: RobotModel, q_rad: np.ndarray) -> str:
    joints = ", ".join(str(j) for j in E.lost_motion(m, q_rad))
    pose = ", ".join(f"{x:.3g}" for x in q_rad)
    return f"there joint(s) {joints} can turn without moving the tool (q = [{pose}] rad)"


def run(args: argparse.Namespace) -> int:
    if not math.isfinite(args.dt) or args.dt <= 0:
        raise UserError(f"--dt must be > 0 s, got {args.dt!r}")
    m = E.load_robot(args.config, args.robot, args.payload_kg, armature=not args.no_armature)
    if args.input:
        if args.q0 or args.qf:
            raise UserError("give either --input FILE or --q0/--qf, not both")
        t, q, qd, qdd = E.read_samples(Path(args.input), m.n, args.dt)
    else:
        t, q, qd, qdd = _jtraj(m, args)
    tau = E.torques(m, q, qd, qdd, args.friction)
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
    sig = E.sigma_min(m, q)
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
        E.write_torques(Path(args.out), t, tau)
        print(f"wrote {args.out} ({len(t)} rows: t, tau1..tau{m.n})")
    if args.plot:
        E.plot_torques(Path(args.plot), m, t, q, tau, f"hil invdyn: {what}")
        print(f"wrote {args.plot}")
    return 0
