"""Standard Denavit-Hartenberg tables turned into Pinocchio models.

Convention (standard DH, Craig's "distal" form as in Corke's Robotics Toolbox): joint i
rotates about z_(i-1) and link frame i is placed relative to link frame i-1 by

    A_i(q_i) = Rz(q_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)

Construction for Pinocchio (no re-derivation, only frame bookkeeping):

* Pinocchio joint i is a revolute-z joint (``JointModelRZ``) whose frame *before* the
  rotation is link frame i-1 (rotated by the constant ``offset_i``), so its placement in the
  parent joint's frame is ``X_(i-1) Rz(offset_i)`` with ``X_k = Tz(d_k) Tx(a_k) Rx(alpha_k)``
  (``X_0`` = identity: joint 1 sits at the base frame).
* Link i's inertial parameters (mass, centre of mass ``r`` and inertia about the centre of
  mass, both in link frame i, as in the Toolbox) are attached to the body of joint i through
  the static transform ``X_i``.
* An operational frame ``link<i>`` at ``X_i`` on joint i is DH link frame i; the tool frame
  ``tool`` is link frame n followed by an optional tool transform.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin


@dataclass(frozen=True)
class DHLink:
    """One revolute link of a standard-DH table, in SI units.

    d_m, a_m in m; alpha_rad, offset_rad in rad; mass_kg in kg; com_m (3,) in m in link
    frame i; inertia_kgm2 (3, 3) about the centre of mass, in link frame i.
    """

    d_m: float
    a_m: float
    alpha_rad: float
    offset_rad: float = 0.0
    mass_kg: float = 0.0
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia_kgm2: tuple[tuple[float, ...], ...] = field(
        default=((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)))

    def static_transform(self) -> pin.SE3:
        """X_i = Tz(d) Tx(a) Rx(alpha) (the constant part of A_i), as a ``pin.SE3``."""
        return pin.SE3(_rot_x(self.alpha_rad), np.array([self.a_m, 0.0, self.d_m]))


def inertia_from_rtb(Ixx: float, Iyy: float, Izz: float, Ixy: float = 0.0, Iyz: float = 0.0,
                     Ixz: float = 0.0) -> tuple[tuple[float, ...], ...]:
    """The Toolbox's ``I = [Ixx, Iyy, Izz, Ixy, Iyz, Ixz]`` as a symmetric (3, 3) tuple."""
    return ((Ixx, Ixy, Ixz), (Ixy, Iyy, Iyz), (Ixz, Iyz, Izz))


def build_dh_model(links: list[DHLink] | tuple[DHLink, ...], name: str,
                   tool: pin.SE3 | None = None) -> pin.Model:
    """A Pinocchio model of a serial arm of revolute standard-DH links.

    Joints are named ``joint1..jointn``; operational frames ``link1..linkn`` are the DH link
    frames and ``tool`` is link frame n times ``tool`` (identity if None). Gravity is
    Pinocchio's default (0, 0, -9.81) m/s^2 in the base frame, as in the Toolbox.
    """
    model = pin.Model()
    model.name = name
    parent = 0
    placement = pin.SE3.Identity()  # X_0
    for i, link in enumerate(links, start=1):
        jplacement = placement * pin.SE3(_rot_z(link.offset_rad), np.zeros(3))
        jid = model.addJoint(parent, pin.JointModelRZ(), jplacement, f"joint{i}")
        X = link.static_transform()
        body = pin.Inertia(float(link.mass_kg), np.array(link.com_m, dtype=float),
                           np.array(link.inertia_kgm2, dtype=float))
        model.appendBodyToJoint(jid, X.act(body), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"link{i}", jid, X, pin.FrameType.OP_FRAME))
        parent, placement = jid, X
    tool_placement = placement * (tool if tool is not None else pin.SE3.Identity())
    model.addFrame(pin.Frame("tool", parent, tool_placement, pin.FrameType.OP_FRAME))
    return model


def _rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
