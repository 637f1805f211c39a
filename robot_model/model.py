"""``RobotModel``: one arm (the built-in PUMA560 or any URDF) on Pinocchio, with a clean API.

Pinocchio does the rigid-body algorithms (RNEA, ABA, CRBA, Coriolis, Jacobians); this
class builds the models, checks arguments and keeps the units and conventions in one place.

Conventions (all SI: rad, rad/s, rad/s^2, m, kg, N m):

* dynamics: ``tau = M(q) qdd + C(q, qd) qd + g(q)``; ``rne`` returns that ``tau``, the joint
  torque that produces the motion. ``gravload(q) = g(q) = rne(q, 0, 0)`` is the torque the
  joints must apply to hold the arm still (the Toolbox's sign). Gravity is (0, 0, -9.81)
  m/s^2 in the base frame.
* armature: with ``armature=True`` the rotor inertia reflected through the gears,
  Jm G^2, is Pinocchio's ``model.armature``: it adds to the diagonal of ``M(q)``, so
  ``rne``, ``inertia``, ``accel`` and ``fdyn`` include it. Friction is never inside
  ``rne``/``accel``: ``friction(qd)`` gives it separately (see ``robot_model.drive``).
* Jacobians are (6, n) with rows [v; w]: ``jacob0`` is the velocity of the tool origin in
  base-frame axes, ``jacobe`` the same twist in tool-frame axes (as the Toolbox's jacob0 and
  jacobe).
* models are immutable: ``nominal`` and ``with_payload`` return new models. Treat
  ``pin_model`` as read-only (the batch thread pool holds a copy of it).

Hot paths: ``rne``, ``gravload``, ``inertia``, ``coriolis`` and ``accel`` accept any array-like
input, but a float64 ndarray of shape (n,) takes a fast path (no copy, no per-input scan);
non-finite inputs are still caught, through the result, and named in the error.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import pinocchio as pin

from robot_model import puma560 as _puma
from robot_model.dh import DHLink, build_dh_model
from robot_model.drive import DriveParams
from robot_model.errors import RobotModelError
from robot_model.validate import check_finite_result, is_vec, matrix, positive, vector

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
_LOCAL = pin.ReferenceFrame.LOCAL


class RobotModel:
    """A serial arm with n one-degree-of-freedom joints: kinematics, dynamics, drive data.

    Build one with :meth:`puma560`, :meth:`from_urdf` or :meth:`from_config`; derive
    copies with :meth:`nominal` and :meth:`with_payload`. One instance keeps one
    ``pin.Data`` for its calls: use one model per thread (or ``new_data()`` with ``pin``).
    """

    def __init__(self, base_model: pin.Model, *, name: str, drive: DriveParams,
                 named_poses: dict[str, np.ndarray], link_frames: tuple[str, ...],
                 tool_frame: str, armature: bool, dh: tuple[DHLink, ...] | None = None,
                 payload_kg: float = 0.0, payload_com_m: Iterable[float] = (0.0, 0.0, 0.0),
                 source: str = "", notes: tuple[str, ...] = ()) -> None:
        """Internal: use the constructors. ``base_model`` carries no payload."""
        n = base_model.nv
        if base_model.nq != n or base_model.njoints != n + 1:
            raise RobotModelError(f"model {name!r} must have n one-degree-of-freedom joints "
                                  f"(nq == nv == njoints - 1), got nq={base_model.nq}, "
                                  f"nv={n}, njoints-1={base_model.njoints - 1}")
        if drive.n != n:
            raise RobotModelError(f"drive parameters are for {drive.n} joints, the model "
                                  f"{name!r} has {n}")
        self._base = base_model
        self._name = name
        self._drive = drive
        self._poses = {k: np.array(v, dtype=np.float64) for k, v in named_poses.items()}
        for v in self._poses.values():
            v.flags.writeable = False
        self._link_frames = tuple(link_frames)
        self._tool_frame = tool_frame
        self._armature = bool(armature)
        self._dh = dh
        self._source = source
        self._notes = tuple(notes)
        self._payload_kg = float(payload_kg)
        self._payload_com_m = vector(payload_com_m, 3, "payload_com_m", "m")
        if not math.isfinite(self._payload_kg) or self._payload_kg < 0.0:
            raise RobotModelError(f"payload mass must be a finite number >= 0 kg, got "
                                  f"{payload_kg!r}")
        self._model = self._with_payload_inertia(base_model)
        self._data = self._model.createData()
        self._n = n
        self._tool_id = self._frame_id(tool_frame)
        self._link_ids = tuple(self._frame_id(f) for f in self._link_frames)
        if len(self._link_ids) != n:
            raise RobotModelError(f"model {name!r} needs one link frame per joint ({n}), got "
                                  f"{len(self._link_ids)}")
        self._pool: Any = None
        self._pool_size = 0

    # ------------------------------------------------------------------ constructors
    @classmethod
    def puma560(cls, armature: bool = True) -> "RobotModel":
        """The built-in PUMA560 (standard DH, Corke & Armstrong-Helouvry 1994 dataset).

        armature: put the reflected rotor inertia Jm G^2 into ``model.armature`` (the plant
        uses True; False gives the bare rigid-body model).
        """
        model = build_dh_model(_puma.LINKS, _puma.NAME)
        drive = _puma.drive_params()
        _set_limits(model, _puma.QLIM_RAD, drive.peak_torque_nm)
        if armature:
            model.armature = drive.armature_kgm2.copy()
        return cls(model, name=_puma.NAME, drive=drive, named_poses=_puma.POSES,
                   link_frames=tuple(f"link{i}" for i in range(1, 7)), tool_frame="tool",
                   armature=armature, dh=_puma.LINKS, source="built-in",
                   notes=drive.notes)

    @classmethod
    def from_urdf(cls, path: str | Path, armature: bool = False,
                  tool_frame: str | None = None) -> "RobotModel":
        """Any fixed-base serial arm from a URDF file (revolute/prismatic joints with limits).

        tool_frame: the link used as the tool (default: the last link of the chain). Drive
        data: peak torque from the URDF effort limits (100 N m where absent), G = 1,
        Jm = 0, B and Tc from ``<dynamics damping friction>`` (else 0), Km = 0.1 N m/A,
        4096 encoder lines, thermal data like the PUMA wrist. A file that does not parse
        raises :class:`robot_model.errors.URDFError` naming the file and the parser message.
        """
        from robot_model.urdf import load_urdf

        loaded = load_urdf(path, tool_frame)
        model = loaded.model
        if armature:
            model.armature = loaded.drive.armature_kgm2.copy()
        return cls(model, name=loaded.name, drive=loaded.drive,
                   named_poses={"qz": np.zeros(model.nv)}, link_frames=loaded.link_frames,
                   tool_frame=loaded.tool_frame, armature=armature, source=str(path),
                   notes=loaded.drive.notes)

    @classmethod
    def from_config(cls, robot_cfg: Any, armature: bool = True) -> "RobotModel":
        """From a ``hil_config.schema.RobotConfig``: model name or URDF path, and payload.

        ``robot_cfg.model`` is ``'puma560'`` or a path to a URDF file; ``payload_kg`` at
        ``payload_com_m`` (tool frame) is attached at the tool flange.
        """
        name = str(robot_cfg.model).strip()
        if name.lower() == _puma.NAME:
            m = cls.puma560(armature=armature)
        else:
            m = cls.from_urdf(name, armature=armature)
        added = getattr(robot_cfg, "link_mass_add_kg", None)
        if added is not None:
            m = m.with_link_mass(np.broadcast_to(np.asarray(added, dtype=float), (m.n,)))
        payload = float(robot_cfg.payload_kg or 0.0)
        if payload > 0.0:
            m = m.with_payload(payload, robot_cfg.payload_com_m)
        return m

    def with_link_mass(self, added_kg: Iterable[float]) -> "RobotModel":
        """A copy with ``added_kg[i]`` of point mass at link i's centre of mass (seed 000
        section 4.4: ``puma560.links(2).m = 18.4`` for a 1 kg tool on link 2). The added mass
        has no rotational inertia of its own; the centre of mass stays where it is."""
        add = vector(added_kg, self._n, "link_mass_add_kg")
        if (add < 0.0).any():
            raise RobotModelError(f"link_mass_add_kg must be >= 0 for every link, got {add.tolist()}")
        base = self._base.copy()
        for j in range(1, self._n + 1):
            if add[j - 1] > 0.0:
                Y = base.inertias[j]
                base.inertias[j] = Y + pin.Inertia(float(add[j - 1]), Y.lever.copy(), np.zeros((3, 3)))
        return self._derive(base, self._payload_kg, self._payload_com_m)

    # ------------------------------------------------------------------ derived copies
    def with_payload(self, mass_kg: float, com_m: Iterable[float] = (0.0, 0.0, 0.0)
                     ) -> "RobotModel":
        """A copy carrying a point-mass payload rigidly attached at the tool flange.

        mass_kg >= 0 [kg]; com_m (3,) [m] its centre of mass in the tool frame. Replaces any
        payload already set (like the Toolbox's ``payload()``).
        """
        return self._derive(self._base, mass_kg, com_m)

    def nominal(self, mass_scale: float = 1.0, link_mass_scale: Iterable[float] | None = None,
                payload_kg: float = 0.0, payload_com_m: Iterable[float] = (0.0, 0.0, 0.0)
                ) -> "RobotModel":
        """A copy with deliberate parameter errors: the firmware's belief about the arm.

        Each link's spatial inertia (mass and rotational inertia about its fixed centre of
        mass, i.e. a density error) is multiplied by ``mass_scale * link_mass_scale[i]``;
        the payload is replaced by ``payload_kg`` at ``payload_com_m`` (tool frame). Seed
        000: the link 3 mass is known to +-15% -> ``nominal(link_mass_scale=[1,1,1.15,1,1,1])``.
        Kinematics, armature and drive data are unchanged.
        """
        s = positive(mass_scale, "mass_scale")
        scales = np.full(self._n, s)
        if link_mass_scale is not None:
            per = vector(link_mass_scale, self._n, "link_mass_scale")
            if (per <= 0.0).any():
                raise RobotModelError(f"link_mass_scale must be > 0 for every link, got "
                                      f"{per.tolist()}")
            scales = scales * per
        base = self._base.copy()
        for j in range(1, self._n + 1):
            Y = base.inertias[j]
            k = float(scales[j - 1])
            base.inertias[j] = pin.Inertia(Y.mass * k, Y.lever.copy(), Y.inertia * k)
        return self._derive(base, payload_kg, payload_com_m)

    def _derive(self, base: pin.Model, payload_kg: float, com_m: Iterable[float]
                ) -> "RobotModel":
        return RobotModel(base, name=self._name, drive=self._drive, named_poses=self._poses,
                          link_frames=self._link_frames, tool_frame=self._tool_frame,
                          armature=self._armature, dh=self._dh, payload_kg=payload_kg,
                          payload_com_m=com_m, source=self._source, notes=self._notes)

    def _with_payload_inertia(self, base: pin.Model) -> pin.Model:
        model = base.copy()
        if self._payload_kg > 0.0:
            frame = model.frames[model.getFrameId(self._tool_frame)]
            point = pin.Inertia(self._payload_kg, self._payload_com_m.copy(), np.zeros((3, 3)))
            j = frame.parentJoint
            model.inertias[j] = model.inertias[j] + frame.placement.act(point)
        return model

    def _frame_id(self, name: str) -> int:
        if not self._base.existFrame(name):
            raise RobotModelError(f"model {self._name!r} has no frame {name!r}")
        return int(self._base.getFrameId(name))

    # ------------------------------------------------------------------ description
    @property
    def n(self) -> int:
        """Number of joints."""
        return self._n

    @property
    def name(self) -> str:
        return self._name

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(self._model.names[1:])

    @property
    def qlim_rad(self) -> np.ndarray:
        """Joint limits [rad] (or m for prismatic joints), shape (n, 2): (lower, upper)."""
        return np.stack([self._model.lowerPositionLimit, self._model.upperPositionLimit], 1)

    @property
    def named_poses(self) -> dict[str, np.ndarray]:
        """Named joint configurations, name -> (n,) float64 (PUMA560: qz, qr, qs, qn)."""
        return {k: v.copy() for k, v in self._poses.items()}

    def pose(self, value: str | Iterable[float]) -> np.ndarray:
        """A named pose (``"qr"``) or a joint vector, as a (n,) float64 array [rad]."""
        if isinstance(value, str):
            key = value.strip()
            if key not in self._poses:
                raise RobotModelError(f"unknown pose {key!r}; known poses: "
                                      f"{', '.join(self._poses)}")
            return self._poses[key].copy()
        return vector(value, self._n, "pose", "rad")

    @property
    def drive(self) -> DriveParams:
        """Drive-train parameters (gears, rotors, friction, motors, encoders, thermal)."""
        return self._drive

    @property
    def armature(self) -> bool:
        """True if the reflected rotor inertia Jm G^2 is in the dynamics."""
        return self._armature

    @property
    def payload_kg(self) -> float:
        return self._payload_kg

    @property
    def payload_com_m(self) -> np.ndarray:
        return self._payload_com_m.copy()

    @property
    def dh(self) -> tuple[DHLink, ...] | None:
        """The standard-DH table the model was built from (None for a URDF model)."""
        return self._dh

    @property
    def source(self) -> str:
        """``"built-in"`` or the URDF path."""
        return self._source

    @property
    def notes(self) -> tuple[str, ...]:
        """Where the numbers come from and which are assumed."""
        return self._notes

    @property
    def tool_frame(self) -> str:
        return self._tool_frame

    @property
    def link_frames(self) -> tuple[str, ...]:
        return self._link_frames

    @property
    def pin_model(self) -> pin.Model:
        """The Pinocchio model (payload and armature included); treat it as read-only."""
        return self._model

    def new_data(self) -> pin.Data:
        """A fresh ``pin.Data`` for ``pin_model`` (one per thread / hot loop)."""
        return self._model.createData()

    def __repr__(self) -> str:
        extra = f", payload {self._payload_kg:g} kg" if self._payload_kg else ""
        return (f"RobotModel({self._name!r}, n={self._n}, armature={self._armature}"
                f"{extra}, source={self._source!r})")

    def to_urdf(self) -> str:
        """The model as URDF text with primitive geometry (for a 3D view).

        Exact for the rigid-body part: ``RobotModel.from_urdf`` of it gives the same
        kinematics and ``rne`` as this model without armature (URDF has no rotor inertia).
        """
        from robot_model.urdf import model_to_urdf

        return model_to_urdf(self)

    # ------------------------------------------------------------------ input checks
    def _q(self, q: Any, name: str = "q") -> np.ndarray:
        return q if is_vec(q, self._n) and np.isfinite(q).all() else vector(q, self._n, name)

    def _vecs(self, names: tuple[str, ...], values: tuple[Any, ...]) -> tuple[np.ndarray, ...]:
        return tuple(vector(v, self._n, k) for k, v in zip(names, values))

    # ------------------------------------------------------------------ kinematics
    def fkine(self, q: Any) -> np.ndarray:
        """Tool pose in the base frame, (4, 4) homogeneous transform. q (n,) [rad]."""
        q = self._q(q)
        m, d = self._model, self._data
        pin.forwardKinematics(m, d, q)
        return pin.updateFramePlacement(m, d, self._tool_id).homogeneous

    def fkine_all(self, q: Any) -> np.ndarray:
        """Base frame and every link frame, (n + 1, 4, 4); index i is link frame i."""
        q = self._q(q)
        m, d = self._model, self._data
        pin.forwardKinematics(m, d, q)
        out = np.empty((self._n + 1, 4, 4))
        out[0] = np.eye(4)
        for i, fid in enumerate(self._link_ids, start=1):
            out[i] = pin.updateFramePlacement(m, d, fid).homogeneous
        return out

    def jacob0(self, q: Any) -> np.ndarray:
        """Jacobian (6, n), rows [v; w] of the tool origin in base-frame axes."""
        return pin.computeFrameJacobian(self._model, self._data, self._q(q), self._tool_id,
                                        _LWA)

    def jacobe(self, q: Any) -> np.ndarray:
        """Jacobian (6, n), rows [v; w] of the tool origin in tool-frame axes."""
        return pin.computeFrameJacobian(self._model, self._data, self._q(q), self._tool_id,
                                        _LOCAL)

    def manipulability(self, q: Any) -> float:
        """Yoshikawa manipulability sqrt(det(J J^T)) of jacob0 (product of its singular values).

        Mixes units (m/rad and rad/rad rows); 0 at a singularity.
        """
        return float(np.prod(np.linalg.svd(self.jacob0(q), compute_uv=False)))

    def sigma_min(self, q: Any) -> float:
        """Smallest singular value of jacob0 (seed 001 section 3.3: < 0.01 = near singular)."""
        return float(np.linalg.svd(self.jacob0(q), compute_uv=False)[-1])

    def ikine(self, T: Any, q0: Any = None, mask: Any = None, tol: float = 1e-10,
              ilimit: int = 500, check_limits: bool = True, **kwargs: Any) -> "IKResult":
        """Numerical inverse kinematics (damped least squares); see ``robot_model.ik.ikine``."""
        from robot_model.ik import ikine

        return ikine(self, T, q0=q0, mask=mask, tol=tol, ilimit=ilimit,
                     check_limits=check_limits, **kwargs)

    def ikine_a(self, T: Any, config: str = "lun", **kwargs: Any) -> "IKResult":
        """Analytic PUMA560 inverse kinematics (Paul & Zhang 1986); see ``robot_model.ik``."""
        from robot_model.ik import ikine_puma

        return ikine_puma(self, T, config=config, **kwargs)

    # ------------------------------------------------------------------ dynamics
    def rne(self, q: Any, qd: Any, qdd: Any) -> np.ndarray:
        """Inverse dynamics tau = M(q) qdd + C(q, qd) qd + g(q) [N m], shape (n,).

        q (n,) [rad], qd (n,) [rad/s], qdd (n,) [rad/s^2]. Includes the armature when the
        model has it; no friction (add ``-friction(qd)`` for the motor torque with friction).
        """
        n = self._n
        if not (is_vec(q, n) and is_vec(qd, n) and is_vec(qdd, n)):
            q, qd, qdd = self._vecs(("q", "qd", "qdd"), (q, qd, qdd))
        tau = pin.rnea(self._model, self._data, q, qd, qdd)
        if not math.isfinite(tau @ tau):
            check_finite_result(tau, {"q": q, "qd": qd, "qdd": qdd}, "rne")
        return tau

    def gravload(self, q: Any) -> np.ndarray:
        """Gravity torque g(q) = rne(q, 0, 0) [N m], shape (n,): holds the arm still."""
        n = self._n
        if not is_vec(q, n):
            q = vector(q, n, "q")
        g = pin.computeGeneralizedGravity(self._model, self._data, q)
        if not math.isfinite(g @ g):
            check_finite_result(g, {"q": q}, "gravload")
        return g

    def inertia(self, q: Any) -> np.ndarray:
        """Joint-space mass matrix M(q) [kg m^2], (n, n), symmetric positive definite."""
        n = self._n
        if not is_vec(q, n):
            q = vector(q, n, "q")
        M = pin.crba(self._model, self._data, q)
        flat = M.ravel()
        if not math.isfinite(flat @ flat):
            check_finite_result(M, {"q": q}, "inertia")
        return M

    def coriolis(self, q: Any, qd: Any) -> np.ndarray:
        """Coriolis/centrifugal matrix C(q, qd) [N m s/rad], (n, n): C qd = rne(q, qd, 0) - g(q).

        Pinocchio's matrix, built from the Christoffel symbols of M (as the Toolbox's), so
        dM/dt - 2 C is skew-symmetric.
        """
        n = self._n
        if not (is_vec(q, n) and is_vec(qd, n)):
            q, qd = self._vecs(("q", "qd"), (q, qd))
        C = pin.computeCoriolisMatrix(self._model, self._data, q, qd)
        flat = C.ravel()
        if not math.isfinite(flat @ flat):
            check_finite_result(C, {"q": q, "qd": qd}, "coriolis")
        return C

    def accel(self, q: Any, qd: Any, tau: Any) -> np.ndarray:
        """Forward dynamics qdd = M(q)^-1 (tau - C(q, qd) qd - g(q)) [rad/s^2], shape (n,).

        tau (n,) [N m] is the joint torque (friction not modelled here: pass
        ``tau + friction(qd)`` to include it).
        """
        n = self._n
        if not (is_vec(q, n) and is_vec(qd, n) and is_vec(tau, n)):
            q, qd, tau = self._vecs(("q", "qd", "tau"), (q, qd, tau))
        qdd = pin.aba(self._model, self._data, q, qd, tau)
        if not math.isfinite(qdd @ qdd):
            check_finite_result(qdd, {"q": q, "qd": qd, "tau": tau}, "accel")
        return qdd

    def friction(self, qd: Any) -> np.ndarray:
        """Joint friction torque from the dataset [N m], shape (n,) (see ``robot_model.drive``).

        Viscous B G^2 qd plus Coulomb |G| Tc, as the torque acting on the joint: it opposes
        the motion (negative for qd > 0), like the Toolbox's ``Link.friction``.
        """
        return self._drive.friction(vector(qd, self._n, "qd", "rad/s"))

    def rne_batch(self, Q: Any, QD: Any, QDD: Any, num_threads: int | None = None
                  ) -> np.ndarray:
        """Inverse dynamics of a whole trajectory: (N, n) arrays in, (N, n) torques out [N m].

        Uses Pinocchio's ``rneaInParallel`` on ``num_threads`` threads (default: the CPUs
        available, at most 8). Row k equals ``rne(Q[k], QD[k], QDD[k])``.
        """
        n = self._n
        Q = matrix(Q, (None, n), "Q")
        QD = matrix(QD, (None, n), "QD")
        QDD = matrix(QDD, (None, n), "QDD")
        if not Q.shape[0] == QD.shape[0] == QDD.shape[0]:
            raise RobotModelError(f"Q, QD and QDD must have the same number of rows, got "
                                  f"{Q.shape[0]}, {QD.shape[0]}, {QDD.shape[0]}")
        N = Q.shape[0]
        if N == 0:
            return np.empty((0, n))
        threads = _threads(num_threads)
        pool = self._thread_pool(threads)
        tau_T = pin.rneaInParallel(threads, pool, np.asfortranarray(Q.T),
                                   np.asfortranarray(QD.T), np.asfortranarray(QDD.T))
        return np.ascontiguousarray(tau_T.T)

    def _thread_pool(self, threads: int) -> Any:
        if self._pool is None or self._pool_size < threads:
            self._pool = pin.ModelPool(self._model, threads)
            self._pool_size = threads
        return self._pool

    def fdyn(self, t_end_s: float, torque_fn: Callable[[float, np.ndarray, np.ndarray], Any],
             q0: Any, qd0: Any, dt_s: float = 0.001
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integrate qdd = accel(q, qd, torque_fn(t, q, qd)) from t = 0 to t_end_s (RK4).

        torque_fn(t [s], q (n,), qd (n,)) -> tau (n,) [N m] (e.g. a PD law, seed 001
        section 4). The step is dt_s, shortened so t_end_s is a whole number of steps.
        Returns t (K+1,) [s], q (K+1, n) [rad], qd (K+1, n) [rad/s].
        """
        t_end = positive(t_end_s, "t_end_s", "s")
        dt = positive(dt_s, "dt_s", "s")
        q = self.pose(q0) if isinstance(q0, str) else vector(q0, self._n, "q0", "rad")
        qd = vector(qd0, self._n, "qd0", "rad/s")
        steps = max(1, int(math.ceil(t_end / dt - 1e-9)))
        h = t_end / steps
        t = np.linspace(0.0, t_end, steps + 1)
        Q = np.empty((steps + 1, self._n))
        QD = np.empty((steps + 1, self._n))
        Q[0], QD[0] = q, qd
        m, d = self._model, self._data

        def f(tk: float, qk: np.ndarray, vk: np.ndarray) -> np.ndarray:
            tau = np.asarray(torque_fn(tk, qk, vk), dtype=np.float64)
            if tau.shape != (self._n,):
                raise RobotModelError(f"torque_fn must return shape ({self._n},), got "
                                      f"{tau.shape} at t = {tk:g} s")
            return pin.aba(m, d, qk, vk, tau)

        for k in range(steps):
            tk = t[k]
            a1 = f(tk, q, qd)
            q2, v2 = q + 0.5 * h * qd, qd + 0.5 * h * a1
            a2 = f(tk + 0.5 * h, q2, v2)
            q3, v3 = q + 0.5 * h * v2, qd + 0.5 * h * a2
            a3 = f(tk + 0.5 * h, q3, v3)
            q4, v4 = q + h * v3, qd + h * a3
            a4 = f(tk + h, q4, v4)
            q = q + h / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4)
            qd = qd + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
            if not (np.isfinite(q).all() and np.isfinite(qd).all()):
                raise RobotModelError(f"fdyn diverged at t = {t[k + 1]:g} s (state not "
                                      f"finite); reduce dt_s (now {h:g} s) or check torque_fn")
            Q[k + 1], QD[k + 1] = q, qd
        return t, Q, QD


def _set_limits(model: pin.Model, qlim_rad: np.ndarray, peak_torque_nm: np.ndarray) -> None:
    model.lowerPositionLimit = np.asarray(qlim_rad[:, 0], dtype=float).copy()
    model.upperPositionLimit = np.asarray(qlim_rad[:, 1], dtype=float).copy()
    model.effortLimit = np.asarray(peak_torque_nm, dtype=float).copy()


def _threads(num_threads: int | None) -> int:
    if num_threads is None:
        try:
            avail = len(os.sched_getaffinity(0))
        except AttributeError:  # pragma: no cover - not Linux
            avail = os.cpu_count() or 1
        return max(1, min(avail, 8))
    if int(num_threads) < 1:
        raise RobotModelError(f"num_threads must be >= 1, got {num_threads!r}")
    return int(num_threads)



