"""Motor-side incremental encoders with 4x quadrature decoding and a 32-bit hardware counter.

The encoder sits on the motor shaft, before the gearbox, so one joint radian is ``G`` motor
radians (G signed, as in the robot dataset; PUMA560 joints 1 and 3 have G < 0). With ``lines``
lines per motor revolution and 4x quadrature (both edges of both channels A and B) the
counter advances ``4 lines`` counts per motor revolution (seed 002 section 6.1):

    counts_per_rad = G * lines * 4 / (2 pi)                      [counts/rad, signed]
    counts(q)      = floor(q * counts_per_rad)                    (relative to q = 0)
    register(q)    = int32(offset + counts(q))                    (two's complement wrap)
    resolution_rad = 2 pi / (|G| * lines * 4)                     [rad per count]

``offset`` is the counter value at q = 0 (the power-on value plus homing; any integer, it
wraps). The register is what the MCU's timer in encoder mode holds: it wraps from
2^31 - 1 to -2^31. :class:`EncoderReader` unwraps successive readings into a continuous
64-bit position with ``delta = int32(c - c_prev)``, which is exact as long as the motor turns
less than 2^31 counts between two reads (PUMA560 joint 2 at 250 lines: 17,000 counts/rad, so
more than 100,000 rad per tick), and returns the joint angle ``position / counts_per_rad``.

Quantisation: the angle read back is the lower edge (in the counting direction) of the count
bin the true angle falls in, so ``|q_read - q|`` < ``resolution_rad`` with a mean bias of half
a count; the firmware sees that bias as a constant offset of at most one resolution step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil_jit import jit

from controller_target.hal import ParameterError, joint_array, set_frozen

_TWO_32 = 1 << 32
_TWO_31 = 1 << 31
_INT32_MIN, _INT32_MAX = -(1 << 31), (1 << 31) - 1
_INT64_SAFE = float(1 << 62)   # |floor(q cpr)| below this converts to int64 exactly


@dataclass(frozen=True, eq=False)
class EncoderParams:
    """Per-joint encoder parameters, arrays of shape (n,).

    gear_ratio: motor angle / joint angle G (signed, nonzero);
    lines: encoder lines per motor revolution (> 0; counts per revolution = 4 lines);
    offset_counts: counter value at q = 0, any integer (int64 array; wraps into int32).
    """

    gear_ratio: np.ndarray
    lines: np.ndarray
    offset_counts: np.ndarray

    def __post_init__(self) -> None:
        g = joint_array(self.gear_ratio, None, "gear_ratio", "motor rad per joint rad",
                        nonzero=True)
        n = g.shape[0]
        lines = joint_array(self.lines, n, "lines", "lines per motor revolution", min_value=0.0,
                            strict=True)
        off = np.array(np.broadcast_to(np.asarray(self.offset_counts), (n,)), dtype=np.int64)
        set_frozen(self, gear_ratio=g, lines=lines, offset_counts=off,
                   _cpr=g * lines * 4.0 / (2.0 * math.pi), _off_f=off.astype(np.float64))

    @classmethod
    def from_config(cls, encoder: Any, drive: Any, offset_counts: Any = 0) -> "EncoderParams":
        """From ``[controller.encoder]`` and the robot's drive parameters.

        ``encoder.lines`` (float, tuple or None = ``drive.encoder_lines``); the gear ratio is
        always the robot's ``drive.gear_ratio``.
        """
        from hil_config.schema import joint_vector

        g = np.asarray(drive.gear_ratio, dtype=np.float64)
        lines = joint_vector(encoder.lines, g.shape[0], "controller.encoder.lines",
                             drive.encoder_lines)
        return cls(gear_ratio=g, lines=np.array(lines), offset_counts=offset_counts)

    @property
    def n(self) -> int:
        """Number of joints."""
        return int(self.gear_ratio.shape[0])

    @property
    def counts_per_rad(self) -> np.ndarray:
        """G lines 4 / (2 pi) [counts per joint radian], signed like G, shape (n,)."""
        return self._cpr  # type: ignore[attr-defined]

    @property
    def resolution_rad(self) -> np.ndarray:
        """Joint angle of one count, 2 pi / (|G| lines 4) [rad], shape (n,)."""
        return 1.0 / np.abs(self._cpr)  # type: ignore[attr-defined]


def joint_to_counts(q_rad: np.ndarray, params: EncoderParams) -> np.ndarray:
    """Continuous count ``floor(q counts_per_rad)`` relative to q = 0, int64 shape (n,)."""
    return np.floor(np.asarray(q_rad, dtype=np.float64) * params.counts_per_rad).astype(np.int64)


def wrap_int32(counts: Any) -> np.ndarray:
    """Integers wrapped into a two's complement 32-bit register, int32 array."""
    c = np.asarray(counts, dtype=np.int64)
    return ((c + _TWO_31) % _TWO_32 - _TWO_31).astype(np.int32)


@jit
def wrap32(c: int) -> int:
    """One integer wrapped into a two's complement 32-bit register (:func:`wrap_int32`)."""
    return (c + _TWO_31) % _TWO_32 - _TWO_31


@jit
def counts_into(q, cpr, off_f, offset, out) -> bool:
    """``out`` (int32) = the registers at ``q``: ``floor(q cpr) + offset`` in float64 when
    every joint fits the register unwrapped (the common case), else every joint
    ``wrap32(offset + int64(floor(q cpr)))``. False (``out`` unspecified) for a joint beyond
    2^62 counts or not finite: :func:`counter_value` wraps those with numpy."""
    n = q.shape[0]
    fits = True
    for j in range(n):
        c = np.floor(q[j] * cpr[j]) + off_f[j]
        if not (c >= _INT32_MIN and c <= _INT32_MAX):
            fits = False
    if fits:
        for j in range(n):
            out[j] = np.floor(q[j] * cpr[j]) + off_f[j]
        return True
    for j in range(n):
        f = np.floor(q[j] * cpr[j])
        if not abs(f) < _INT64_SAFE:
            return False
    for j in range(n):
        out[j] = wrap32(offset[j] + np.int64(np.floor(q[j] * cpr[j])))
    return True


def counter_value(q_rad: np.ndarray, params: EncoderParams) -> np.ndarray:
    """The 32-bit hardware counter at joint angle ``q_rad`` (n,): int32(offset + counts(q))."""
    q = np.asarray(q_rad, dtype=np.float64)
    out = np.empty(params.n, dtype=np.int32)
    if counts_into(q, params.counts_per_rad, params._off_f, params.offset_counts, out):  # type: ignore[attr-defined]
        return out
    return wrap_int32(params.offset_counts + joint_to_counts(q_rad, params))


@jit
def unwrap_into(raw, prev, pos, offset, first: bool) -> None:
    """The reader's update: ``pos`` (int64) += ``int32(raw - prev)`` per joint (the first
    reading: ``pos = int32(raw - offset)``); ``prev = raw``."""
    for j in range(raw.shape[0]):
        r = np.int64(raw[j])
        if first:
            pos[j] = wrap32(r - offset[j])
        else:
            d = r - prev[j]
            if d < _INT32_MIN or d > _INT32_MAX:   # the register wrapped
                d = wrap32(d)
            pos[j] = pos[j] + d
        prev[j] = r


class EncoderReader:
    """Unwraps successive 32-bit counter readings into a continuous joint angle.

    ``read(raw)`` takes the int32 register values (n,) and returns q in rad (n,). The first
    reading after construction or :meth:`reset` is taken relative to ``offset_counts``
    (``int32(raw - offset)``, i.e. the arm is within 2^31 counts of q = 0 at power-on); every
    later one adds ``int32(raw - raw_prev)`` to a 64-bit position.
    """

    def __init__(self, params: EncoderParams) -> None:
        self.params = params
        self._prev = np.zeros(params.n, dtype=np.int64)   # the last reading (when started)
        self._pos = np.zeros(params.n, dtype=np.int64)
        self.started = False

    def reset(self) -> None:
        """Forget the history: the next reading is referred to ``offset_counts`` again."""
        self.started = False
        self._pos[:] = 0

    @property
    def position_counts(self) -> np.ndarray:
        """Continuous 64-bit position relative to q = 0 [counts], int64 shape (n,) (a copy)."""
        return self._pos.copy()

    def read(self, raw_counts: Any) -> np.ndarray:
        """Update with the counter registers ``raw_counts`` (n,) and return q [rad], (n,)."""
        raw = np.asarray(raw_counts, dtype=np.int64)
        if raw.shape != (self.params.n,):
            raise ParameterError(f"raw_counts must have shape ({self.params.n},), got {raw.shape}")
        unwrap_into(raw, self._prev, self._pos, self.params.offset_counts, not self.started)
        self.started = True
        return self._pos / self.params.counts_per_rad


__all__ = ["EncoderParams", "EncoderReader", "counter_value", "counts_into", "joint_to_counts",
           "unwrap_into", "wrap32", "wrap_int32"]
