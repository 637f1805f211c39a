"""Sequence numbers of one framed-wire stream: repeats dropped, gaps counted.

Every framed frame carries a 32-bit ``seq`` that its sender increments by one per frame and
lets wrap (``0xFFFFFFFF`` is followed by 0). The receiver of a stream (the plant for the
commands, the controller for the states) keeps one :class:`SequenceTracker` and asks it of
every frame whether it is a repeat of the previous one (a buggy sender, or a link that
duplicates: the frame is then ignored) and how many frames went missing in between.

Rules, with ``gap = (seq - last) mod 2**32``:
* ``gap == 0``: a duplicate, counted and dropped;
* ``0 < gap < 2**31``: ``seq`` is ahead, ``gap - 1`` frames are missing (counted);
* otherwise ``seq`` is behind (reordered, or the sender restarted): not a duplicate, no gap
  counted; the tracker follows it (the next gap counts from there, as it always has).
The raw wire has no sequence numbers: nothing to track there.
"""

from __future__ import annotations

SEQ_MASK = 0xFFFFFFFF
_HALF = 0x80000000


class SequenceTracker:
    """One receiving stream's sequence state; counters survive :meth:`reset`."""

    __slots__ = ("last", "duplicated", "missing")

    def __init__(self) -> None:
        self.last: int | None = None   # seq of the previous frame of this connection
        self.duplicated = 0            # frames whose seq repeated the previous one (dropped)
        self.missing = 0               # frames skipped by forward gaps

    def reset(self) -> None:
        """A new connection: its first frame is never a duplicate nor after a gap."""
        self.last = None

    def duplicate(self, seq: int) -> bool:
        """Account for a frame with ``seq``; True if it repeats the previous one (drop it)."""
        last, self.last = self.last, seq
        if last is None:
            return False
        gap = (seq - last) & SEQ_MASK
        if gap == 0:
            self.duplicated += 1
            return True
        if gap < _HALF:
            self.missing += gap - 1
        return False
