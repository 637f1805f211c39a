"""The contract between plant_server and controller_target.

Sans-IO: frame types, the v1 "raw" and v2 "framed" byte layouts, an incremental decoder,
and the framed-mode handshake. Nothing here opens a socket or imports asyncio.
"""

from .codec import describe_sizes, encode, frame_size, payload_size
from .decoder import CLOSED, NEED_DATA, Decoder, Plausibility
from .errors import LocalProtocolError, ProtocolError, RemoteProtocolError
from .frames import (CommandFrame, FrameKind, HelloFrame, Mode, RefuseFrame, Role,
                     StateFrame, Wire)
from .handshake import check_hello

__all__ = [
    "CLOSED", "NEED_DATA", "CommandFrame", "Decoder", "FrameKind", "HelloFrame",
    "LocalProtocolError", "Mode", "Plausibility", "ProtocolError", "RefuseFrame",
    "RemoteProtocolError", "Role", "StateFrame", "Wire", "check_hello", "describe_sizes",
    "encode", "frame_size", "payload_size",
]
