"""Byte layouts of both wire formats, and the encoder.

v1 "raw" (the default; the seed's HIL packet, byte-compatible with a Simulink TCP/IP block
reading ``single`` values):

* state frame   = ``2n`` little-endian float32: ``q[0..n)`` in rad, then ``tau[0..n)`` in N m
* command frame = ``n`` little-endian float32: PWM duty per joint

v2 "framed" (opt-in on both sides): a 24-byte header, the payload, and a CRC32::

    offset size type  field
    0      2    bytes magic        b"HL"
    2      1    u8    version      2
    3      1    u8    kind         1 hello, 2 state, 3 command, 4 refuse
    4      2    u16   payload_len  bytes after the header, before the CRC
    6      2    u16   flags        state: bit 0 = drives enabled
    8      4    u32   seq          sender's frame counter
    12     4    u32   ack          state: seq of the last command applied;
                                   command: seq of the state it answers
    16     8    f64   sim_time_s   simulated time of the state (echoed in the command)
    24     L    ...   payload      state/command: as in v1; hello: see HELLO; refuse: UTF-8
    24+L   4    u32   crc32        zlib.crc32 of bytes [0, 24+L)

All multi-byte fields are little-endian on every platform. See docs/protocol.md for hex dumps.
"""

from __future__ import annotations

import math
import re
import struct
import zlib
from functools import lru_cache

import numpy as np

from protocol.errors import LocalProtocolError
from protocol.frames import CommandFrame, Frame, FrameKind, HelloFrame, RefuseFrame, StateFrame, Wire

F32 = np.dtype("<f4")
F32_TINY = float(np.finfo(np.float32).tiny)  # smallest normal float32, 1.1754944e-38
F32_MAX = float(np.finfo(np.float32).max)

MAGIC = b"HL"
VERSION = 2
HEADER = struct.Struct("<2sBBHHIId")
HEADER_SIZE = HEADER.size  # 24
CRC = struct.Struct("<I")
CRC_SIZE = CRC.size  # 4
# hello payload: n (u16), mode (u8), role (u8), period_s (f64)
HELLO = struct.Struct("<HBBd")
MAX_REFUSE_BYTES = RefuseFrame.MAX_REASON_BYTES


def payload_size(kind: FrameKind, n: int) -> int:
    """Payload bytes of a state or command frame for ``n`` joints (the whole raw frame)."""
    if kind is FrameKind.STATE:
        return 8 * n
    if kind is FrameKind.COMMAND:
        return 4 * n
    if kind is FrameKind.HELLO:
        return HELLO.size
    raise LocalProtocolError(f"{kind.name} frames have no fixed payload size")


def frame_size(kind: FrameKind, n: int, wire: Wire | str = Wire.RAW) -> int:
    """Bytes of one whole state or command frame on the given wire."""
    size = payload_size(kind, n)
    return size if Wire.parse(wire) is Wire.RAW else HEADER_SIZE + size + CRC_SIZE


def describe_sizes(n: int, wire: Wire | str) -> str:
    """One-line description for ready lines: ``state 48 B, command 24 B``."""
    return (f"state {frame_size(FrameKind.STATE, n, wire)} B, "
            f"command {frame_size(FrameKind.COMMAND, n, wire)} B")


def _to_f32(values: np.ndarray, what: str) -> bytes:
    """float64 -> little-endian float32 bytes; denormals flushed to zero, overflow refused.

    The decoder treats float32 denormals as a hint of a byte-swapped peer, so we never
    send them; no physical quantity here is smaller than 1.2e-38 anyway.
    """
    with np.errstate(over="ignore"):
        f = values.astype(F32)
    tiny = np.abs(f) < F32_TINY
    if tiny.any():
        f[tiny] = 0.0
    if not np.isfinite(f).all():
        i = int(np.flatnonzero(~np.isfinite(f))[0])
        raise LocalProtocolError(
            f"{what} value {float(values.flat[i])!r} at index {i} does not fit in float32 "
            f"(|x| <= {F32_MAX:.3e}); the wire carries float32"
        )
    return f.tobytes()


@lru_cache(maxsize=None)
def f32_struct(m: int) -> struct.Struct:
    """The precompiled ``struct.Struct`` of ``m`` little-endian float32 values."""
    return struct.Struct(f"<{m}f")


@lru_cache(maxsize=None)
def body_struct(m: int) -> struct.Struct:
    """The precompiled header + ``m`` float32 payload of a framed data frame."""
    return struct.Struct(HEADER.format + f"{m}f")


@lru_cache(maxsize=None)
def plain_f32(bounds: tuple[float, ...], negative_zero: bool = True) -> re.Pattern:
    """A compiled pattern that matches ``len(bounds)`` little-endian float32 values only if
    each is exactly zero (-0.0 too with ``negative_zero``) or a normal number of magnitude
    below a power of two no larger than its bound: no NaN, Inf or denormal, nothing
    implausible. The fast paths take what it matches as it is; what it does not match
    (rare, and sometimes legal: 2 ** -126 <= |x| < 2 ** -125, or |x| just under a bound)
    goes to the exact numpy paths, which decide.

    The test reads the top byte only: its low 7 bits ``k`` hold the exponent's top bits, so
    ``1 <= k <= K`` means ``2 ** -125 <= |x| < 2 ** (2 K - 125)``.
    """
    zero = rb"\x00\x00\x00[\x00\x80]" if negative_zero else rb"\x00\x00\x00\x00"
    parts = []
    for bound in bounds:
        k = min(126, math.floor((math.log2(bound) + 125) / 2)) if bound > 0 else 0
        parts.append(zero if k < 1 else
                     rb"(?:%s|...[\x01-\x%02x\x81-\x%02x])" % (zero, k, 0x80 + k))
    return re.compile(rb"(?s)" + b"".join(parts))


@lru_cache(maxsize=None)
def _sendable(m: int) -> re.Pattern:
    """``m`` float32 values the encoder sends as packed (zeros, normal numbers)."""
    return plain_f32((F32_MAX,) * m)


_F64 = np.dtype(np.float64)
_NEGATIVE_ZERO = struct.pack("<f", -0.0)


def _fast(frame: Frame, wire: Wire | str) -> bytes | None:
    """A state or command frame packed with one precompiled struct (the bytes of the exact
    path below), or None when the exact path must decide: a value that is not finite, in
    the float32 denormal range or beyond it, a bad header field, or arrays that are not
    float64."""
    cls = frame.__class__
    try:
        if cls is StateFrame:
            q, tau = frame[0], frame[1]
            if q.dtype is not _F64 or tau.dtype is not _F64:
                return None
            vals = q.tolist() + tau.tolist()
        elif cls is CommandFrame:
            if frame[0].dtype is not _F64:
                return None
            vals = frame[0].tolist()
        else:
            return None
        m = len(vals)
        if wire is Wire.RAW or wire == "raw":
            pack, head, at = f32_struct(m).pack, (), 0
        elif wire is Wire.FRAMED or wire == "framed":
            pack, at = body_struct(m).pack, HEADER_SIZE
            head = (MAGIC, VERSION, int(frame.kind), 4 * m, frame.flags, frame.seq, frame.ack,
                    frame.sim_time_s)
        else:
            return None
        data = pack(*head, *vals)
        if _sendable(m).fullmatch(data, at) is None:
            return None
        if data.find(_NEGATIVE_ZERO, at) >= 0:
            # -0.0 goes out as +0.0, as _to_f32 flushes it (every value is a normal float32
            # or packed to a zero here: the zeros are exactly the ones below F32_TINY)
            data = pack(*head, *[v if abs(v) >= F32_TINY else 0.0 for v in vals])
    except (AttributeError, TypeError, OverflowError, struct.error):
        return None
    return data if not at else data + CRC.pack(zlib.crc32(data))


def _payload(frame: Frame) -> bytes:
    if isinstance(frame, StateFrame):
        return _to_f32(np.concatenate((frame.q_rad, frame.tau_nm)), "state")
    if isinstance(frame, CommandFrame):
        return _to_f32(frame.duty, "command")
    if isinstance(frame, HelloFrame):
        return HELLO.pack(frame.n, int(frame.mode), int(frame.role), frame.period_s)
    if isinstance(frame, RefuseFrame):
        return frame.reason.encode("utf-8")[:MAX_REFUSE_BYTES]
    raise LocalProtocolError(f"cannot encode {type(frame).__name__}; expected a protocol frame")


def encode(frame: Frame, wire: Wire | str = Wire.RAW) -> bytes:
    """Encode one frame for the wire.

    >>> encode(CommandFrame([0.5, -1.0])).hex()
    '0000003f000080bf'
    """
    data = _fast(frame, wire)
    if data is not None:
        return data
    wire = Wire.parse(wire)
    payload = _payload(frame)
    if wire is Wire.RAW:
        if frame.kind not in (FrameKind.STATE, FrameKind.COMMAND):
            raise LocalProtocolError(
                f"{frame.kind.name.lower()} frames exist only on the framed wire; "
                "the raw wire carries state and command frames"
            )
        return payload
    seq = getattr(frame, "seq", 0)
    ack = getattr(frame, "ack", 0)
    sim_time_s = getattr(frame, "sim_time_s", 0.0)
    flags = getattr(frame, "flags", 0)
    head = HEADER.pack(MAGIC, VERSION, int(frame.kind), len(payload), flags, seq, ack, sim_time_s)
    body = head + payload
    return body + CRC.pack(zlib.crc32(body))
