"""A one-link pendulum as a URDF: the analytic oracle for the plant core's physics.

A point-like mass m at distance l from a revolute joint about y; at q = 0 the link is
horizontal (+x) and gravity (-z) swings it down towards q = +pi/2.
"""

from __future__ import annotations

import math
from pathlib import Path

M_KG = 2.0
L_M = 0.5
I_COM = 1e-4  # small inertia about the centre of mass (kg m^2), all axes
G = 9.81
I_PIVOT = M_KG * L_M ** 2 + I_COM


def urdf(lower: float = -10.0, upper: float = 10.0, effort: float = 50.0,
         damping: float = 0.0, friction: float = 0.0) -> str:
    return f"""<?xml version="1.0"?>
<robot name="pendulum">
  <link name="base"/>
  <link name="arm">
    <inertial>
      <origin xyz="{L_M} 0 0" rpy="0 0 0"/>
      <mass value="{M_KG}"/>
      <inertia ixx="{I_COM}" iyy="{I_COM}" izz="{I_COM}" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="{lower}" upper="{upper}" effort="{effort}" velocity="100"/>
    <dynamics damping="{damping}" friction="{friction}"/>
  </joint>
</robot>
"""


def write(tmp_path: Path, **kw) -> Path:
    p = tmp_path / "pendulum.urdf"
    p.write_text(urdf(**kw))
    return p


def speed_at_bottom_from_horizontal() -> float:
    """Energy conservation: I w^2 / 2 = m g l."""
    return math.sqrt(2 * M_KG * G * L_M / I_PIVOT)


def period(amplitude_rad: float) -> float:
    """Exact period of a physical pendulum: T = 2 pi sqrt(I / (m g l)) / AGM(1, cos(a/2))."""
    a, b = 1.0, math.cos(amplitude_rad / 2)
    for _ in range(30):
        a, b = (a + b) / 2, math.sqrt(a * b)
    return 2 * math.pi * math.sqrt(I_PIVOT / (M_KG * G * L_M)) / a
