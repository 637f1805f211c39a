"""URDF in and out: load any fixed-base serial arm, export a model with primitive geometry.

Loading goes through Pinocchio's URDF parser (urdfdom). Its diagnostics are printed on the
process's stderr, not put in the exception, so :func:`load_urdf` captures file descriptor 2
while parsing and puts the parser's own lines into the :class:`URDFError` message.

Drive data for a URDF arm (a URDF has no drive train): peak torque from the ``<limit
effort>`` (100 N m where absent, with a note), G = 1, Jm = 0, viscous B = ``<dynamics
damping>`` and symmetric Coulomb Tc = ``<dynamics friction>`` (else 0), Km = 0.1 N m/A,
4096 encoder lines, and the PUMA560 wrist's assumed thermal data. All of it is ASSUMED.
"""

from __future__ import annotations

import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import numpy as np
import pinocchio as pin

from robot_model.drive import DriveParams
from robot_model.errors import URDFError

if TYPE_CHECKING:  # pragma: no cover
    from robot_model.model import RobotModel

DEFAULT_PEAK_TORQUE_NM = 100.0
DEFAULT_TORQUE_CONSTANT_NM_A = 0.1
DEFAULT_ENCODER_LINES = 4096.0
# the PUMA560 wrist motors' assumed thermal data (see robot_model/puma560.py)
DEFAULT_WINDING_RESISTANCE_OHM = 3.9
DEFAULT_THERMAL_RESISTANCE_K_W = 4.0
DEFAULT_THERMAL_TIME_CONSTANT_S = 20.0


@dataclass
class LoadedURDF:
    """What :func:`load_urdf` found: the Pinocchio model and the frames/drive data."""

    model: pin.Model
    name: str
    link_frames: tuple[str, ...]
    tool_frame: str
    drive: DriveParams


def _parse(path: Path) -> pin.Model:
    """``pin.buildModelFromUrdf`` with the parser's stderr lines captured for the message."""
    with tempfile.TemporaryFile(mode="w+b") as cap:
        saved = os.dup(2)
        try:
            os.dup2(cap.fileno(), 2)
            try:
                return pin.buildModelFromUrdf(str(path))
            except (ValueError, RuntimeError) as exc:
                error = str(exc)
            finally:
                os.dup2(saved, 2)
        finally:
            os.close(saved)
        cap.seek(0)
        lines = [ln.strip() for ln in cap.read().decode("utf-8", "replace").splitlines()]
    detail = "; ".join(ln.removeprefix("Error:").strip() for ln in lines
                       if ln and not ln.startswith("at line"))
    raise URDFError(f"cannot load URDF {str(path)!r}: {detail or error}; check the file "
                    "against the URDF spec (e.g. with check_urdf)")


def load_urdf(path: str | Path, tool_frame: str | None = None) -> LoadedURDF:
    """Parse ``path`` into a fixed-base Pinocchio model of a serial arm.

    Requirements (each a :class:`URDFError` saying what to change): the file exists and is
    URDF; every movable joint is revolute or prismatic with limits (one coordinate each, no
    continuous/floating joints); the joints form one chain. The tool is ``tool_frame`` or
    the last link of the chain.
    """
    p = Path(path)
    if not p.is_file():
        raise URDFError(f"URDF file {str(p)!r} does not exist; pass the path of a .urdf file "
                        "or 'puma560' for the built-in arm")
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise URDFError(f"cannot load URDF {str(p)!r}: not well-formed XML ({exc})") from None
    if root.tag != "robot":
        raise URDFError(f"cannot load URDF {str(p)!r}: the root element is <{root.tag}>, "
                        "expected <robot>")
    model = _parse(p)
    n = model.nv
    if n == 0:
        raise URDFError(f"URDF {str(p)!r} has no movable joint; an arm needs at least one "
                        "revolute or prismatic joint")
    if model.nq != n or model.njoints != n + 1:
        bad = [model.names[j] for j in range(1, model.njoints) if model.joints[j].nq != 1
               or model.joints[j].nv != 1]
        raise URDFError(f"URDF {str(p)!r}: joint(s) {', '.join(bad)} are not one-coordinate "
                        "joints (continuous or floating); give them type='revolute' with "
                        "<limit lower upper>")
    for j in range(1, model.njoints):
        if model.parents[j] != j - 1:
            raise URDFError(f"URDF {str(p)!r} is a tree, not a serial chain (joint "
                            f"{model.names[j]!r} hangs off {model.names[model.parents[j]]!r}); "
                            "only serial arms are supported")
    body = pin.FrameType.BODY
    link_frames = []
    for j in range(1, model.njoints):
        names = [f.name for f in model.frames if f.type == body and f.parentJoint == j]
        link_frames.append(names[0])
    if tool_frame is None:
        tool_frame = [f.name for f in model.frames if f.type == body
                      and f.parentJoint == model.njoints - 1][-1]
    elif not model.existFrame(tool_frame):
        known = ", ".join(f.name for f in model.frames if f.type == body)
        raise URDFError(f"URDF {str(p)!r} has no link {tool_frame!r} for the tool; links: "
                        f"{known}")
    return LoadedURDF(model, root.get("name") or model.name or p.stem, tuple(link_frames),
                      tool_frame, _drive_from_urdf(model))


def _drive_from_urdf(model: pin.Model) -> DriveParams:
    n = model.nv
    effort = np.array(model.effortLimit, dtype=float)
    notes = ["URDF drive data ASSUMED: G = 1, Jm = 0, Km = 0.1 N m/A, 4096 encoder lines, "
             "thermal data of the PUMA560 wrist; B and Tc from <dynamics damping friction>"]
    missing = ~np.isfinite(effort) | (effort <= 0.0) | (effort > 1e12)
    if missing.any():
        effort[missing] = DEFAULT_PEAK_TORQUE_NM
        names = ", ".join(model.names[int(j) + 1] for j in np.flatnonzero(missing))
        notes.append(f"no <limit effort> for {names}: peak torque "
                     f"{DEFAULT_PEAK_TORQUE_NM:g} N m ASSUMED")
    damping = np.array(model.damping, dtype=float)
    friction = np.array(model.friction, dtype=float)
    return DriveParams(
        gear_ratio=np.ones(n), motor_inertia_kgm2=np.zeros(n), viscous_motor_nms_rad=damping,
        coulomb_motor_nm=np.stack([friction, -friction], axis=1), peak_torque_nm=effort,
        torque_constant_nm_a=np.full(n, DEFAULT_TORQUE_CONSTANT_NM_A),
        encoder_lines=np.full(n, DEFAULT_ENCODER_LINES),
        winding_resistance_ohm=np.full(n, DEFAULT_WINDING_RESISTANCE_OHM),
        thermal_resistance_k_w=np.full(n, DEFAULT_THERMAL_RESISTANCE_K_W),
        thermal_time_constant_s=np.full(n, DEFAULT_THERMAL_TIME_CONSTANT_S), notes=tuple(notes))


# ---------------------------------------------------------------- export
def _f(x: float) -> str:
    return repr(float(x))


def _origin(M: pin.SE3) -> str:
    rpy = pin.rpy.matrixToRpy(M.rotation)
    xyz = " ".join(_f(v) for v in M.translation)
    return f'<origin xyz="{xyz}" rpy="{" ".join(_f(v) for v in rpy)}"/>'


def _axis(joint: pin.JointModel) -> tuple[str, np.ndarray]:
    name = joint.shortname()
    table = {"JointModelRX": ("revolute", (1, 0, 0)), "JointModelRY": ("revolute", (0, 1, 0)),
             "JointModelRZ": ("revolute", (0, 0, 1)), "JointModelPX": ("prismatic", (1, 0, 0)),
             "JointModelPY": ("prismatic", (0, 1, 0)), "JointModelPZ": ("prismatic", (0, 0, 1))}
    if name in table:
        kind, ax = table[name]
        return kind, np.array(ax, dtype=float)
    if name in ("JointModelRevoluteUnaligned", "JointModelPrismaticUnaligned"):
        kind = "revolute" if "Revolute" in name else "prismatic"
        return kind, np.array(joint.extract().axis, dtype=float)
    raise URDFError(f"cannot export joint type {name} to URDF")  # pragma: no cover


def _cylinder_between(p0: np.ndarray, p1: np.ndarray, radius: float) -> str | None:
    """A cylinder from p0 to p1 (in the link frame), or None if they coincide."""
    v = p1 - p0
    length = float(np.linalg.norm(v))
    if length < 1e-6:
        return None
    z = v / length
    # rotation taking the cylinder's z axis onto v
    R = pin.Quaternion.FromTwoVectors(np.array([0.0, 0.0, 1.0]), z).matrix()
    M = pin.SE3(R, 0.5 * (p0 + p1))
    return (f'<visual>{_origin(M)}<geometry><cylinder radius="{_f(radius)}" '
            f'length="{_f(length)}"/></geometry><material name="link"/></visual>')


def model_to_urdf(robot: "RobotModel") -> str:
    """URDF text for ``robot``: exact kinematics and link inertias (payload included), and
    primitive geometry sized from the link lengths (a cylinder per joint housing along its
    axis, a cylinder from each joint to the next, a small box at the tool).

    URDF cannot hold rotor inertia: re-loading gives the model without armature. Effort
    limits are the drive peak torques; ``<dynamics damping>`` is the joint-side viscous
    friction and ``friction`` the mean of |Tc+| and |Tc-| at the joint (URDF Coulomb
    friction is symmetric). The velocity limit is a placeholder (not in the dataset).
    """
    m = robot.pin_model
    n = robot.n
    drive = robot.drive
    lengths = [float(np.linalg.norm(m.jointPlacements[j].translation)) for j in range(2, n + 1)]
    reach = max(sum(lengths), 0.1)
    radius = max(0.02, 0.04 * reach)
    lines = [f'<?xml version="1.0"?>',
             f'<!-- {robot.name}: exported by robot_model.to_urdf (primitive geometry; '
             f'velocity limits are placeholders, not data) -->',
             f'<robot name={quoteattr(robot.name)}>',
             '  <material name="link"><color rgba="0.85 0.55 0.2 1"/></material>',
             '  <material name="joint"><color rgba="0.3 0.3 0.35 1"/></material>',
             '  <link name="base_link"><visual><origin xyz="0 0 -0.02" rpy="0 0 0"/><geometry>'
             f'<cylinder radius="{_f(2 * radius)}" length="0.04"/></geometry>'
             '<material name="joint"/></visual></link>']
    tool = m.frames[m.getFrameId(robot.tool_frame)]
    visc = drive.viscous_joint_nms_rad
    coul = np.abs(drive.coulomb_joint_nm).mean(axis=1)
    parent = "base_link"
    for j in range(1, n + 1):
        link = f"link{j}"
        kind, axis = _axis(m.joints[j])
        Y = m.inertias[j]
        I = Y.inertia
        inertial = (f'<inertial><origin xyz="{" ".join(_f(v) for v in Y.lever)}" rpy="0 0 0"/>'
                    f'<mass value="{_f(Y.mass)}"/><inertia ixx="{_f(I[0, 0])}" '
                    f'ixy="{_f(I[0, 1])}" ixz="{_f(I[0, 2])}" iyy="{_f(I[1, 1])}" '
                    f'iyz="{_f(I[1, 2])}" izz="{_f(I[2, 2])}"/></inertial>')
        visuals = []
        h = _cylinder_between(-radius * axis, radius * axis, 0.8 * radius)
        if h:
            visuals.append(h.replace('material name="link"', 'material name="joint"'))
        children = [m.jointPlacements[j + 1].translation] if j < n else []
        if j == n:
            children.append(tool.placement.translation)
        for c in children:
            # along z first, then x (the DH order d, then a), so elbows read right
            corner = np.array([0.0, 0.0, c[2]])
            for a, b in ((np.zeros(3), corner), (corner, np.array(c))):
                cyl = _cylinder_between(a, b, 0.5 * radius)
                if cyl:
                    visuals.append(cyl)
        lo, hi = m.lowerPositionLimit[j - 1], m.upperPositionLimit[j - 1]
        lines += [f'  <link name="{link}">{inertial}{"".join(visuals)}</link>',
                  f'  <joint name={quoteattr(m.names[j])} type="{kind}">'
                  f'<parent link="{parent}"/><child link="{link}"/>'
                  f'{_origin(m.jointPlacements[j])}<axis xyz="{" ".join(_f(v) for v in axis)}"/>'
                  f'<limit lower="{_f(lo)}" upper="{_f(hi)}" '
                  f'effort="{_f(drive.peak_torque_nm[j - 1])}" velocity="10.0"/>'
                  f'<dynamics damping="{_f(visc[j - 1])}" friction="{_f(coul[j - 1])}"/>'
                  '</joint>']
        parent = link
    box = 0.8 * radius
    lines += [f'  <link name="tool"><visual><origin xyz="0 0 {_f(box / 2)}" rpy="0 0 0"/>'
              f'<geometry><box size="{_f(box)} {_f(box)} {_f(box)}"/></geometry>'
              '<material name="joint"/></visual></link>',
              f'  <joint name="tool_fixed" type="fixed"><parent link="link{n}"/>'
              f'<child link="tool"/>{_origin(tool.placement)}</joint>',
              '</robot>', '']
    return "\n".join(lines)
