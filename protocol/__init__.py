"""The contract between plant_server and controller_target.

Only the wire, sans-IO: frame types, the v1 "raw" and v2 "framed" byte layouts, an
incremental decoder, the framed-mode handshake, sequence-gap tracking and the error codes.
Nothing here opens a socket, starts a thread or imports asyncio. Configuration, clocks and
statistics, and recording live in ``hil_config``, ``hil_timing`` and ``hil_recording``.
"""

from protocol.codec import describe_sizes, encode, frame_size, payload_size
from protocol.decoder import CLOSED, NEED_DATA, Decoder, Plausibility
from protocol.errors import LocalProtocolError, ProtocolError, RemoteProtocolError
from protocol.frames import (CommandFrame, FrameKind, HelloFrame, Mode, RefuseFrame, Role,
                     StateFrame, Wire)
from protocol.handshake import check_hello
from protocol.sequence import SequenceTracker

__all__ = [
    "CLOSED", "NEED_DATA", "CommandFrame", "Decoder", "FrameKind", "HelloFrame",
    "LocalProtocolError", "Mode", "Plausibility", "ProtocolError", "RefuseFrame",
    "RemoteProtocolError", "Role", "SequenceTracker", "StateFrame", "Wire", "check_hello", "describe_sizes",
    "encode", "frame_size", "payload_size",
]
