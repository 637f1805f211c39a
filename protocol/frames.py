"""Frame types exchanged between plant and controller.

Frames are immutable value objects (named tuples). Public constructors coerce and validate (shape, dtype,
finiteness) and raise :class:`~protocol.errors.LocalProtocolError` with the offending
value; the decoder builds frames through the private ``_trusted`` constructors after it
has validated whole batches at once.

Arrays are float64 of shape ``(n,)`` inside the program; float32 exists only in the codec.
The header fields (``seq``, ``ack``, ``sim_time_s``, ``flags``) travel only on the framed
wire (v2); on the raw wire (v1) they are zero after decoding.
"""

from __future__ import annotations

import enum
import math
from collections import namedtuple
from typing import Any

import numpy as np

from protocol.errors import LocalProtocolError


class Wire(str, enum.Enum):
    """Wire format: ``raw`` (v1, the seed's headerless float32 packets) or ``framed`` (v2)."""

    RAW = "raw"
    FRAMED = "framed"

    @classmethod
    def parse(cls, value: "Wire | str") -> "Wire":
        try:
            return cls(value)
        except ValueError:
            raise LocalProtocolError(
                f"unknown wire format {value!r}; expected one of 'raw', 'framed'"
            ) from None


class FrameKind(enum.IntEnum):
    """Frame kinds; the numeric values are the framed-mode ``kind`` byte."""

    HELLO = 1
    STATE = 2
    COMMAND = 3
    REFUSE = 4


class Mode(enum.IntEnum):
    """Pacing mode, carried in the hello frame."""

    REALTIME = 0
    LOCKSTEP = 1

    @classmethod
    def parse(cls, value: "Mode | str | int") -> "Mode":
        if isinstance(value, Mode):
            return value
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                pass
        raise LocalProtocolError(
            f"unknown mode {value!r}; expected 'realtime' or 'lockstep'"
        )


class Role(enum.IntEnum):
    """Which program sent a hello frame."""

    PLANT = 1
    CONTROLLER = 2


# State-frame flag bits (framed wire only).
FLAG_DRIVES_ENABLED = 0x0001


def _vector(value: Any, name: str, n: int | None = None) -> np.ndarray:
    """Coerce ``value`` to a finite float64 array of shape ``(n,)``."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LocalProtocolError(f"{name} must be a sequence of numbers, got {value!r}: {exc}") from None
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n) or arr.shape[0] == 0:
        want = f"({n},)" if n is not None else "(n,) with n >= 1"
        raise LocalProtocolError(f"{name} must have shape {want}, got {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise LocalProtocolError(f"{name}[{i}] is {float(arr[i])!r}; frames carry finite numbers only")
    arr.setflags(write=False)
    return arr


def _header(seq: int, ack: int, sim_time_s: float, flags: int) -> tuple[int, int, float, int]:
    for name, value, limit in (("seq", seq, 2**32), ("ack", ack, 2**32), ("flags", flags, 2**16)):
        if not isinstance(value, (int, np.integer)) or not 0 <= value < limit:
            raise LocalProtocolError(f"{name} must be an integer in [0, {limit}), got {value!r}")
    sim_time_s = float(sim_time_s)
    if not math.isfinite(sim_time_s):
        raise LocalProtocolError(f"sim_time_s must be finite, got {sim_time_s!r}")
    return int(seq), int(ack), sim_time_s, int(flags)


class _FrameBase:
    """Shared behaviour of the frame tuples: array-aware equality and a readable repr."""

    __slots__ = ()
    kind: FrameKind

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for a, b in zip(self, other):  # type: ignore[call-overload]
            if isinstance(a, np.ndarray):
                if not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    def __ne__(self, other: object) -> bool:
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        parts = []
        for name, v in zip(self._fields, self):  # type: ignore[attr-defined]
            parts.append(f"{name}={v.tolist() if isinstance(v, np.ndarray) else v!r}")
        return f"{type(self).__name__}({', '.join(parts)})"


class StateFrame(_FrameBase, namedtuple("StateFrame", "q_rad tau_nm seq ack sim_time_s flags")):
    """Plant -> controller: joint angles and the torque the actuators applied.

    ``q_rad`` and ``tau_nm`` have shape ``(n,)``; ``tau_nm`` is the actuator torque applied
    over the last step (after saturation), as a joint torque sensor would read it.
    """

    __slots__ = ()
    kind = FrameKind.STATE

    def __new__(cls, q_rad: Any, tau_nm: Any, *, seq: int = 0, ack: int = 0,
                sim_time_s: float = 0.0, flags: int = 0) -> "StateFrame":
        q = _vector(q_rad, "q_rad")
        tau = _vector(tau_nm, "tau_nm", q.shape[0])
        return tuple.__new__(cls, (q, tau, *_header(seq, ack, sim_time_s, flags)))

    @classmethod
    def _trusted(cls, q: np.ndarray, tau: np.ndarray, seq: int = 0, ack: int = 0,
                 sim_time_s: float = 0.0, flags: int = 0) -> "StateFrame":
        return tuple.__new__(cls, (q, tau, seq, ack, sim_time_s, flags))

    @property
    def n(self) -> int:
        return self[0].shape[0]

    @property
    def drives_enabled(self) -> bool:
        return bool(self[5] & FLAG_DRIVES_ENABLED)


class CommandFrame(_FrameBase, namedtuple("CommandFrame", "duty seq ack sim_time_s flags")):
    """Controller -> plant: PWM duty per joint, nominally in [-1, 1].

    The frame itself only requires finite values: a duty outside [-1, 1] is representable
    (a buggy controller can send it) and is rejected by the plant, not by the codec.
    """

    __slots__ = ()
    kind = FrameKind.COMMAND

    def __new__(cls, duty: Any, *, seq: int = 0, ack: int = 0, sim_time_s: float = 0.0,
                flags: int = 0) -> "CommandFrame":
        return tuple.__new__(cls, (_vector(duty, "duty"), *_header(seq, ack, sim_time_s, flags)))

    @classmethod
    def _trusted(cls, duty: np.ndarray, seq: int = 0, ack: int = 0, sim_time_s: float = 0.0,
                 flags: int = 0) -> "CommandFrame":
        return tuple.__new__(cls, (duty, seq, ack, sim_time_s, flags))

    @property
    def n(self) -> int:
        return self[0].shape[0]


class HelloFrame(_FrameBase, namedtuple("HelloFrame", "n period_s mode role")):
    """Framed mode only: what each side announces before anything moves.

    ``n`` joints, control ``period_s``, pacing ``mode`` and the sender's ``role``. Two peers
    whose hellos disagree refuse to start (see :func:`protocol.handshake.check_hello`).
    """

    __slots__ = ()
    kind = FrameKind.HELLO

    def __new__(cls, n: int, period_s: float, mode: "Mode | str", role: "Role | int") -> "HelloFrame":
        if not isinstance(n, (int, np.integer)) or not 1 <= n <= 255:
            raise LocalProtocolError(f"n must be an integer joint count in [1, 255], got {n!r}")
        period_s = float(period_s)
        if not (math.isfinite(period_s) and period_s > 0):
            raise LocalProtocolError(f"period_s must be a positive number of seconds, got {period_s!r}")
        try:
            role = Role(role)
        except ValueError:
            raise LocalProtocolError(f"role must be 1 (plant) or 2 (controller), got {role!r}") from None
        return tuple.__new__(cls, (int(n), period_s, Mode.parse(mode), role))


class RefuseFrame(_FrameBase, namedtuple("RefuseFrame", "reason")):
    """Framed mode only: the plant refuses or ends a connection and says why (UTF-8 text)."""

    __slots__ = ()
    kind = FrameKind.REFUSE

    MAX_REASON_BYTES = 1024

    def __new__(cls, reason: str) -> "RefuseFrame":
        if not isinstance(reason, str) or not reason:
            raise LocalProtocolError(f"reason must be a non-empty string, got {reason!r}")
        raw = reason.encode("utf-8")
        if len(raw) > cls.MAX_REASON_BYTES:
            reason = raw[: cls.MAX_REASON_BYTES].decode("utf-8", "ignore")
        return tuple.__new__(cls, (reason,))


Frame = StateFrame | CommandFrame | HelloFrame | RefuseFrame
