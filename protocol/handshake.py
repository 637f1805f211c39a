"""Framed-mode hello exchange: both sides announce n, period and mode before anything moves.

The plant sends its hello as soon as a controller connects; the controller answers with
its own. Each side checks the other's with :func:`check_hello`; on a mismatch the plant
sends a :class:`~protocol.frames.RefuseFrame` carrying the message and closes, and the
controller reports the same message and stops.
"""

from __future__ import annotations

import math

from protocol import errors as E
from protocol.errors import RemoteProtocolError
from protocol.frames import HelloFrame, Role

# Periods are equal when they agree to a nanosecond (they travel as float64 seconds).
PERIOD_TOLERANCE_S = 1e-9


def check_hello(local: HelloFrame, remote: HelloFrame) -> None:
    """Raise :class:`RemoteProtocolError` naming both values if the peers disagree."""
    problems = []
    if remote.role == local.role:
        problems.append(f"both sides are {local.role.name.lower()}s")
    if remote.n != local.n:
        problems.append(f"joint count: peer n = {remote.n}, this side n = {local.n}")
    if not math.isclose(remote.period_s, local.period_s, rel_tol=0, abs_tol=PERIOD_TOLERANCE_S):
        problems.append(f"control period: peer {remote.period_s * 1e3:g} ms, "
                        f"this side {local.period_s * 1e3:g} ms")
    if remote.mode != local.mode:
        problems.append(f"mode: peer {remote.mode.name.lower()}, this side {local.mode.name.lower()}")
    if problems:
        peer = Role(remote.role).name.lower()
        raise RemoteProtocolError(
            f"hello mismatch with the {peer}: " + "; ".join(problems)
            + ". Start both programs from the same config file", code=E.MISMATCH)
