"""Input checks shared by the public entry points of ``robot_model``.

Public functions coerce and check their arguments here, with messages like
``"q must have shape (6,), got (5,)"``; the hot paths (``RobotModel.rne`` and friends)
use :func:`is_vec` as a fast test and fall back to :func:`vector` only when it fails.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from robot_model.errors import RobotModelError

_F64 = np.dtype(np.float64)


def is_vec(x: Any, n: int) -> bool:
    """True if ``x`` is already a float64 ndarray of shape (n,) (no copy needed)."""
    return type(x) is np.ndarray and x.dtype is _F64 and x.shape == (n,)


def _first_bad(a: np.ndarray) -> str:
    idx = np.argwhere(~np.isfinite(a))[0]
    where = ", ".join(str(int(i)) for i in idx)
    return f"{float(a[tuple(idx)])!r} at index {where}"


def vector(x: Any, n: int, name: str, unit: str = "") -> np.ndarray:
    """``x`` as a finite float64 array of shape (n,), or a :class:`RobotModelError`."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise RobotModelError(f"{name} must be {n} numbers{_u(unit)}, got {x!r}") from None
    if a.shape != (n,):
        raise RobotModelError(f"{name} must have shape ({n},), got {a.shape}"
                              f"{_hint(a, n)}")
    if not np.isfinite(a).all():
        raise RobotModelError(f"{name} must be finite, got {_first_bad(a)}")
    return a


def matrix(x: Any, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    """``x`` as a finite float64 array of the given shape (``None`` = any length)."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise RobotModelError(f"{name} must be a numeric array of shape "
                              f"{_shape_text(shape)}, got {type(x).__name__}") from None
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        raise RobotModelError(f"{name} must have shape {_shape_text(shape)}, got {a.shape}")
    if not np.isfinite(a).all():
        raise RobotModelError(f"{name} must be finite, got {_first_bad(a)}")
    return a


def transform(x: Any, name: str = "T") -> np.ndarray:
    """``x`` as a (4, 4) homogeneous transform with an orthonormal rotation."""
    a = matrix(x, (4, 4), name)
    R = a[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6
            or np.abs(a[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-12):
        raise RobotModelError(f"{name} must be a homogeneous transform (orthonormal rotation, "
                              "last row [0, 0, 0, 1]); re-orthonormalise it or build it from "
                              "a rotation and a translation")
    return a


def positive(x: float, name: str, unit: str = "") -> float:
    """``x`` as a finite float > 0."""
    v = float(x)
    if not math.isfinite(v) or v <= 0.0:
        raise RobotModelError(f"{name} must be a finite number > 0{_u(unit)}, got {x!r}")
    return v


def check_finite_result(out: np.ndarray, inputs: dict[str, np.ndarray], what: str) -> None:
    """Raise a message naming the bad input when a result is not finite (slow path only)."""
    for name, a in inputs.items():
        if not np.isfinite(a).all():
            raise RobotModelError(f"{name} must be finite, got {_first_bad(a)}")
    raise RobotModelError(f"{what} is not finite for finite inputs (values too large?); "
                          "check the magnitudes of " + ", ".join(inputs))


def _u(unit: str) -> str:
    return f" (in {unit})" if unit else ""


def _hint(a: np.ndarray, n: int) -> str:
    if a.ndim == 2 and n in a.shape:
        return "; for a trajectory use the *_batch functions with (N, n) arrays"
    return ""


def _shape_text(shape: tuple[int | None, ...]) -> str:
    inner = ", ".join("N" if s is None else str(s) for s in shape)
    return f"({inner},)" if len(shape) == 1 else f"({inner})"
