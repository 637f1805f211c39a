"""The Unimation PUMA560: standard-DH kinematics, link inertias, drive train, poses.

Source of every number unless marked ASSUMED: roboticstoolbox-python 1.5.0,
``roboticstoolbox/models/DH/Puma560.py`` (Corke & Haviland), which takes

* kinematic and dynamic parameters from P. Corke and B. Armstrong-Helouvry, "A search for
  consensus among model parameters reported for the PUMA 560 robot", Proc. IEEE ICRA,
  San Diego, 1994, pp. 1608-1613 ("[CA94]" below), with d3 = 150.05 mm (Lee, AKB86, Tarn),
  Paul's sign of the link twists (zero angles are a "righty" arm) and d1 including the
  pedestal: 26.45 in = 0.67183 m from the mounting surface to the shoulder axis;
* joint limits from Wang & Chen, "A combined optimization method for solving the inverse
  kinematics problem", IEEE Trans. RA 7(4), 1991 ("[WC91]").

Values that are NOT in that file are assumptions, marked ASSUMED here and listed in
docs/robot_model.md and in ``DriveParams.notes``.
"""

from __future__ import annotations

from math import pi

import numpy as np

from robot_model.dh import DHLink, inertia_from_rtb
from robot_model.drive import DriveParams

NAME = "puma560"
_DEG = pi / 180.0
_INCH = 0.0254  # m

# Standard DH table [CA94]: d [m], a [m], alpha [rad]; link inertial parameters [CA94]:
# mass [kg], centre of mass r in link frame i [m], inertia about the COM in link frame i
# given as the Toolbox's [Ixx, Iyy, Izz, Ixy, Iyz, Ixz] [kg m^2]. m1 = 0: Armstrong found no
# value and it does not enter tau1 once the inertia is taken about the link frame (Toolbox
# note); I1 = [0, 0.35, 0, ...] carries link 1's inertia about its (vertical) axis.
LINKS = (
    DHLink(d_m=26.45 * _INCH, a_m=0.0, alpha_rad=pi / 2, mass_kg=0.0, com_m=(0.0, 0.0, 0.0),
           inertia_kgm2=inertia_from_rtb(0.0, 0.35, 0.0)),
    DHLink(d_m=0.0, a_m=0.4318, alpha_rad=0.0, mass_kg=17.4, com_m=(-0.3638, 0.006, 0.2275),
           inertia_kgm2=inertia_from_rtb(0.13, 0.524, 0.539)),
    DHLink(d_m=0.15005, a_m=0.0203, alpha_rad=-pi / 2, mass_kg=4.8,
           com_m=(-0.0203, -0.0141, 0.070), inertia_kgm2=inertia_from_rtb(0.066, 0.086, 0.0125)),
    DHLink(d_m=0.4318, a_m=0.0, alpha_rad=pi / 2, mass_kg=0.82, com_m=(0.0, 0.019, 0.0),
           inertia_kgm2=inertia_from_rtb(1.8e-3, 1.3e-3, 1.8e-3)),
    DHLink(d_m=0.0, a_m=0.0, alpha_rad=-pi / 2, mass_kg=0.34, com_m=(0.0, 0.0, 0.0),
           inertia_kgm2=inertia_from_rtb(0.3e-3, 0.4e-3, 0.3e-3)),
    DHLink(d_m=0.0, a_m=0.0, alpha_rad=0.0, mass_kg=0.09, com_m=(0.0, 0.0, 0.032),
           inertia_kgm2=inertia_from_rtb(0.15e-3, 0.15e-3, 0.04e-3)),
)

# Joint limits [WC91] via the Toolbox file, rad, rows (lower, upper).
QLIM_RAD = np.array([[-160.0, 160.0], [-45.0, 225.0], [-225.0, 45.0], [-110.0, 170.0],
                     [-100.0, 100.0], [-266.0, 266.0]]) * _DEG

# Named poses (Toolbox file): qz zero angles ("L" shape), qr vertical READY, qs stretched
# out horizontally along x, qn nominal non-singular table-top picking pose.
POSES = {
    "qz": np.zeros(6),
    "qr": np.array([0.0, pi / 2, -pi / 2, 0.0, 0.0, 0.0]),
    "qs": np.array([0.0, 0.0, -pi / 2, 0.0, 0.0, 0.0]),
    "qn": np.array([0.0, pi / 4, -pi, 0.0, pi / 4, 0.0]),
}

# Drive train [CA94] via the Toolbox file, all referred to the motor: gear ratio G (signed;
# joints 1 and 3 are negative), rotor inertia Jm [kg m^2], viscous friction B [N m s/rad],
# Coulomb friction [Tc+, Tc-] [N m].
GEAR_RATIO = (-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686)
MOTOR_INERTIA_KGM2 = (200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6)
VISCOUS_MOTOR_NMS_RAD = (1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6)
COULOMB_MOTOR_NM = ((0.395, -0.435), (0.126, -0.071), (0.132, -0.105),
                    (11.2e-3, -16.9e-3), (9.26e-3, -14.5e-3), (3.96e-3, -10.5e-3))

# ASSUMED (not in the Toolbox file): peak joint torque, attributed to P. Corke, "Visual
# Control of Robots", 1996 (PhD thesis), not verified against the original here.
PEAK_TORQUE_NM = (97.6, 186.4, 89.4, 24.2, 20.1, 21.3)
# ASSUMED: motor torque constant Km [N m/A] (large motors 1-3, small wrist motors 4-6).
TORQUE_CONSTANT_NM_A = (0.228, 0.228, 0.228, 0.0952, 0.0952, 0.0952)
# ASSUMED: 250 lines per motor revolution (1000 counts/rev with 4x quadrature).
ENCODER_LINES = (250.0,) * 6
# ASSUMED, plausible for the PUMA's DC motors: winding resistance, winding-to-ambient
# thermal resistance and thermal time constant.
WINDING_RESISTANCE_OHM = (1.6, 1.6, 1.6, 3.9, 3.9, 3.9)
THERMAL_RESISTANCE_K_W = (2.0, 2.0, 2.0, 4.0, 4.0, 4.0)
THERMAL_TIME_CONSTANT_S = (30.0, 30.0, 30.0, 20.0, 20.0, 20.0)

NOTES = (
    "kinematics, link inertias, gears, rotor inertia and friction: Corke & Armstrong-Helouvry "
    "1994 via roboticstoolbox-python 1.5.0 models/DH/Puma560.py",
    "ASSUMED peak joint torque [97.6, 186.4, 89.4, 24.2, 20.1, 21.3] N m (attributed to "
    "Corke 1996, 'Visual Control of Robots'; not verified against the original)",
    "ASSUMED motor torque constant Km [0.228 x3, 0.0952 x3] N m/A",
    "ASSUMED encoder 250 lines per motor revolution (1000 counts/rev, 4x quadrature)",
    "ASSUMED winding resistance [1.6 x3, 3.9 x3] ohm, thermal resistance [2 x3, 4 x3] K/W, "
    "thermal time constant [30 x3, 20 x3] s",
)


def drive_params() -> DriveParams:
    """The PUMA560 drive train (dataset values plus the marked assumptions)."""
    return DriveParams(
        gear_ratio=GEAR_RATIO, motor_inertia_kgm2=MOTOR_INERTIA_KGM2,
        viscous_motor_nms_rad=VISCOUS_MOTOR_NMS_RAD, coulomb_motor_nm=COULOMB_MOTOR_NM,
        peak_torque_nm=PEAK_TORQUE_NM, torque_constant_nm_a=TORQUE_CONSTANT_NM_A,
        encoder_lines=ENCODER_LINES, winding_resistance_ohm=WINDING_RESISTANCE_OHM,
        thermal_resistance_k_w=THERMAL_RESISTANCE_K_W,
        thermal_time_constant_s=THERMAL_TIME_CONSTANT_S, notes=NOTES)
