"""Drive-train parameters of an arm: gears, rotors, friction, motors, encoders, thermal.

Motor-side values are stored as the dataset gives them; joint-side values are derived
(gear ratio G = motor angle / joint angle, signed as in the dataset):

    armature       Ja  = Jm G^2                      [kg m^2]   (rotor inertia at the joint)
    viscous        Bj  = B G^2                       [N m s/rad]
    Coulomb        Tcj = |G| Tc                      [N m], columns [Tc+, Tc-]
    friction(qd)   tau_f = -(Bj qd + Tcj[+] if qd > 0, Tcj[-] if qd < 0, 0 if qd == 0)

This is exactly Robotics Toolbox ``Link.friction`` (roboticstoolbox-python 1.5.0,
``robot/Link.py``): ``tau = -|G| (B |G| qd + Tc[0] if qd > 0 else Tc[1] if qd < 0)``.
Sign conventions, the same as the Toolbox:

* ``coulomb_motor_nm[:, 0]`` is Tc+ (> 0), used when the *joint* velocity is positive;
  ``[:, 1]`` is Tc- (< 0), used when it is negative (the Toolbox's Puma560 file comments
  the pair as "[-, +]" but its setter and ``friction`` use it as [Tc+, Tc-]).
* ``friction(qd)`` is the torque friction applies *to the joint*: it opposes motion
  (negative for qd > 0). The motors must supply ``-friction(qd)`` on top of the rigid-body
  torque; the Toolbox's ``rne`` does ``tau = rne_rigid + Jm G^2 qdd - friction(qd)``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from robot_model.errors import RobotModelError

_VECTOR_FIELDS = ("gear_ratio", "motor_inertia_kgm2", "viscous_motor_nms_rad",
                  "peak_torque_nm", "torque_constant_nm_a", "encoder_lines",
                  "winding_resistance_ohm", "thermal_resistance_k_w", "thermal_time_constant_s")


@dataclass(frozen=True, eq=False)
class DriveParams:
    """Per-joint drive parameters; every array has shape (n,) except ``coulomb_motor_nm``.

    gear_ratio: motor/joint angle ratio G (signed, as in the dataset);
    motor_inertia_kgm2: rotor inertia Jm [kg m^2] (motor side);
    viscous_motor_nms_rad: viscous friction B [N m s/rad] (motor side);
    coulomb_motor_nm: (n, 2) Coulomb friction [Tc+, Tc-] [N m] (motor side);
    peak_torque_nm: joint torque at full drive (|duty| = 1) [N m];
    torque_constant_nm_a: motor torque constant Km [N m/A];
    encoder_lines: encoder lines per motor revolution (4x quadrature gives 4x counts);
    winding_resistance_ohm [ohm], thermal_resistance_k_w [K/W], thermal_time_constant_s [s]:
    first-order winding temperature model; notes: where assumed values came from.
    Arrays are read-only copies.
    """

    gear_ratio: np.ndarray
    motor_inertia_kgm2: np.ndarray
    viscous_motor_nms_rad: np.ndarray
    coulomb_motor_nm: np.ndarray
    peak_torque_nm: np.ndarray
    torque_constant_nm_a: np.ndarray
    encoder_lines: np.ndarray
    winding_resistance_ohm: np.ndarray
    thermal_resistance_k_w: np.ndarray
    thermal_time_constant_s: np.ndarray
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        n = np.asarray(self.gear_ratio).reshape(-1).shape[0]
        for name in _VECTOR_FIELDS:
            self._set(name, getattr(self, name), (n,))
        self._set("coulomb_motor_nm", self.coulomb_motor_nm, (n, 2))
        object.__setattr__(self, "notes", tuple(self.notes))

    def _set(self, name: str, value: object, shape: tuple[int, ...]) -> None:
        a = np.array(value, dtype=np.float64)
        if a.shape != shape:
            raise RobotModelError(f"DriveParams.{name} must have shape {shape}, got {a.shape}")
        if not np.isfinite(a).all():
            raise RobotModelError(f"DriveParams.{name} must be finite, got {a.tolist()}")
        a.flags.writeable = False
        object.__setattr__(self, name, a)

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.gear_ratio.shape[0])

    @property
    def armature_kgm2(self) -> np.ndarray:
        """Rotor inertia reflected to the joint, Jm G^2 [kg m^2], shape (n,)."""
        return self.motor_inertia_kgm2 * self.gear_ratio ** 2

    @property
    def viscous_joint_nms_rad(self) -> np.ndarray:
        """Viscous friction referred to the joint, B G^2 [N m s/rad], shape (n,)."""
        return self.viscous_motor_nms_rad * self.gear_ratio ** 2

    @property
    def coulomb_joint_nm(self) -> np.ndarray:
        """Coulomb friction referred to the joint, |G| [Tc+, Tc-] [N m], shape (n, 2).

        Column 0 (> 0) applies for positive joint velocity, column 1 (< 0) for negative.
        """
        return np.abs(self.gear_ratio)[:, None] * self.coulomb_motor_nm

    def friction(self, qd_rad_s: np.ndarray) -> np.ndarray:
        """Joint friction torque tau_f(qd) [N m], shape (n,) (see the module docstring).

        tau_f = -(Bj qd + Tcj+ [qd > 0] + Tcj- [qd < 0]); opposes motion; zero at qd = 0
        (no stiction). Same values as the Toolbox's ``Link.friction`` per joint.
        """
        qd = np.asarray(qd_rad_s, dtype=np.float64)
        tc = self.coulomb_joint_nm
        coulomb = np.where(qd > 0.0, tc[:, 0], np.where(qd < 0.0, tc[:, 1], 0.0))
        return -(self.viscous_joint_nms_rad * qd + coulomb)

    def as_dict(self) -> dict[str, object]:
        """Plain lists (for JSON, reports, ``hil config`` defaults)."""
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else list(v)
        return out
