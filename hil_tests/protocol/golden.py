"""Golden (frame, wire, bytes) cases shared by the encoder and decoder tests.

The expected bytes are built here with ``struct`` and ``zlib.crc32`` straight from the
layout in docs/protocol.md, independently of protocol/codec.py: they are the oracle.
"""

from __future__ import annotations

import struct
import zlib

from protocol import CommandFrame, HelloFrame, Mode, RefuseFrame, Role, StateFrame


def f32(values):
    """What a float64 value becomes after a float32 round trip (the decoder's output)."""
    return list(struct.unpack(f"<{len(values)}f", struct.pack(f"<{len(values)}f", *values)))


def framed(kind: int, payload: bytes, *, seq=0, ack=0, t=0.0, flags=0) -> bytes:
    head = b"HL" + struct.pack("<BBHHIId", 2, kind, len(payload), flags, seq, ack, t)
    return head + payload + struct.pack("<I", zlib.crc32(head + payload))


Q6 = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
T6 = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
Q7 = [-3.0, -1.5, 0.0, 0.25, 1.0, 2.5, 3.14159]
T7 = [-150.0, 75.5, 0.0, -1e-3, 12.0, 200.0, 0.5]

# (id, frame, wire, n, expected bytes)
CASES = [
    ("state-n1-raw", StateFrame([0.5], [-2.0]), "raw", 1, struct.pack("<2f", 0.5, -2.0)),
    ("state-n6-raw", StateFrame(Q6, T6), "raw", 6, struct.pack("<12f", *Q6, *T6)),
    ("state-n7-raw", StateFrame(Q7, T7), "raw", 7, struct.pack("<14f", *Q7, *T7)),
    ("cmd-n1-raw", CommandFrame([1.0]), "raw", 1, struct.pack("<f", 1.0)),
    ("cmd-n6-raw", CommandFrame([0.5, -0.25, 0.0, 1.0, -1.0, 0.125]), "raw", 6,
     struct.pack("<6f", 0.5, -0.25, 0.0, 1.0, -1.0, 0.125)),
    ("cmd-n7-raw", CommandFrame([0.1] * 7), "raw", 7, struct.pack("<7f", *[0.1] * 7)),
    ("state-n6-framed", StateFrame(Q6, T6, seq=7, ack=6, sim_time_s=0.007, flags=1), "framed", 6,
     framed(2, struct.pack("<12f", *Q6, *T6), seq=7, ack=6, t=0.007, flags=1)),
    ("state-n1-framed", StateFrame([0.5], [-2.0], seq=2**32 - 1), "framed", 1,
     framed(2, struct.pack("<2f", 0.5, -2.0), seq=2**32 - 1)),
    ("cmd-n7-framed", CommandFrame([0.1] * 7, seq=3, ack=3, sim_time_s=1.5), "framed", 7,
     framed(3, struct.pack("<7f", *[0.1] * 7), seq=3, ack=3, t=1.5)),
    ("hello-framed", HelloFrame(6, 0.001, Mode.LOCKSTEP, Role.PLANT), "framed", 6,
     framed(1, struct.pack("<HBBd", 6, 1, 1, 0.001))),
    ("refuse-framed", RefuseFrame("second controller refused"), "framed", 6,
     framed(4, b"second controller refused")),
]
