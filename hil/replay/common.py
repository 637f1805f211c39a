"""What the replay engines share: the recording must hold the controller's part; rows of a
stream by tick."""

from __future__ import annotations

import numpy as np

import hil_recording as REC
from hil_recording.reader import SessionRecording

from hil.errors import UserError


def need_controller(rec: SessionRecording, what: str) -> None:
    if REC.CONTROLLER not in rec.roles or rec.ticks is None or not len(rec.ticks):
        have = ", ".join(rec.roles) or "nothing"
        raise UserError(f"{rec.paths[0]} has no controller data (it holds: {have}); {what} needs "
                        "the controller's part of the session (the .controller.raw written by "
                        "controller_target --record)", exit_code=2)


def rows_at(stream_ticks: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row of ``stream_ticks`` holding each wanted tick (-1: not recorded, decimated)."""
    pos = np.searchsorted(stream_ticks, wanted)
    pos = np.minimum(pos, max(len(stream_ticks) - 1, 0))
    ok = len(stream_ticks) > 0
    hit = (stream_ticks[pos] == wanted) if ok else np.zeros(len(wanted), dtype=bool)
    return np.where(hit, pos, -1)
