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
import struct
import zlib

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


_F32_STRUCTS: dict[int, struct.Struct] = {}
_BODY_STRUCTS: dict[int, struct.Struct] = {}


def f32_struct(m: int) -> struct.Struct:
    """The precompiled ``struct.Struct`` of ``m`` little-endian float32 values (cached)."""
    st = _F32_STRUCTS.get(m)
    if st is None:
        st = _F32_STRUCTS[m] = struct.Struct(f"<{m}f")
    return st


def body_struct(m: int) -> struct.Struct:
    """The precompiled header + ``m`` float32 payload of a framed data frame (cached)."""
    st = _BODY_STRUCTS.get(m)
    if st is None:
        st = _BODY_STRUCTS[m] = struct.Struct(HEADER.format + f"{m}f")
    return st


def _values(frame: Frame) -> list | None:
    """A state or command frame's values as Python floats ready for ``struct`` 'f' (the
    same bytes as :func:`_to_f32`), or None when :func:`_to_f32` must decide (a value that
    is not finite, in the float32 denormal range, or not a float64 array)."""
    cls = frame.__class__
    try:
        if cls is StateFrame:
            vals = frame[0].tolist() + frame[1].tolist()
        elif cls is CommandFrame:
            vals = frame[0].tolist()
        else:
            return None
        # every value finite (a NaN or Inf makes the sum so; a float64 overflow of the sum
        # only sends a finite frame to the exact path), none in the float32 denormal range
        if not math.isfinite(sum(vals)) or \
                min(filter(None, map(abs, vals)), default=1.0) < F32_TINY:
            return None
        if 0.0 in vals:   # zeros are common and legal; -0.0 goes out as +0.0 (_to_f32)
            vals = [v + 0.0 for v in vals]
    except (AttributeError, TypeError):   # not arrays of floats: the exact path says why
        return None
    return vals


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
    vals = _values(frame)
    if vals is not None:
        try:
            if wire is Wire.RAW or wire == "raw":
                return f32_struct(len(vals)).pack(*vals)
            if wire is Wire.FRAMED or wire == "framed":
                body = body_struct(len(vals)).pack(
                    MAGIC, VERSION, int(frame.kind), 4 * len(vals), frame.flags, frame.seq, frame.ack,
                    frame.sim_time_s, *vals)
                return body + CRC.pack(zlib.crc32(body))
        except (OverflowError, struct.error):   # beyond float32, or a bad header field:
            pass                                # the exact path below says which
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
