"""A status line on a terminal: one line rewritten in place, cleared when done.

``hil up`` shows the session's state in one, ``hil sweep`` its progress. On anything that
is not a terminal (a pipe, a log file, CI) it writes nothing.
"""

from __future__ import annotations

import sys
from typing import TextIO


class StatusLine:
    def __init__(self, stream: TextIO | None = None, *, enabled: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.width = 0

    def show(self, text: str) -> None:
        """Replace the line with ``text`` (padded over what a longer text left)."""
        if not self.enabled:
            return
        self.width = max(self.width, len(text))
        self.stream.write("\r" + text.ljust(self.width))
        self.stream.flush()

    def clear(self) -> None:
        if self.enabled and self.width:
            self.stream.write("\r" + " " * self.width + "\r")
            self.stream.flush()
            self.width = 0
