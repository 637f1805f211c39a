"""A decimated trace of the controller's own values for live plots (``trace`` admin request).

The control thread writes one row every ``decimation`` ticks into a fixed ring (one row
copy, no allocation); readers on other threads ask for the rows after an index they
already have. Columns: t_s, state index, q_ref (n), q (n), duty (n).
"""

from __future__ import annotations

import numpy as np

from hil_timing.ticks import to_ticks

from controller_target.safety import State

STATES = [s.value for s in State]


class TraceRing:
    def __init__(self, n: int, period_s: float, rate_hz: float = 100.0, rows: int = 4096) -> None:
        self.n = n
        self.decimation = max(1, to_ticks(1.0 / rate_hz, period_s))
        self.rate_hz = 1.0 / (self.decimation * period_s)
        self.rows = rows
        self._a = np.zeros((rows, 2 + 3 * n))
        self.written = 0

    def maybe_add(self, k: int, t_s: float, state: State, q_ref, q, duty) -> None:
        if k % self.decimation:
            return
        n = self.n
        row = self._a[self.written % self.rows]
        row[0] = t_s
        row[1] = STATES.index(state.value)
        row[2:2 + n] = q_ref
        row[2 + n:2 + 2 * n] = q
        row[2 + 2 * n:] = duty
        self.written += 1   # publish after the row is complete

    def since(self, index: int, limit: int = 100) -> dict:
        """Rows with index >= ``index`` still in the ring (at most ``limit``, oldest first:
        a reply of 100 rows is ~40 kB of JSON, about 1 ms of GIL on the admin thread; ask
        again with ``next`` for more)."""
        end = self.written
        start = max(index, end - self.rows + 1, 0)
        start = max(start, end - limit)
        idx = np.arange(start, end) % self.rows
        block = self._a[idx].copy()
        # rows overwritten while we copied are dropped
        lost = max(0, self.written - self.rows + 1 - start)
        block = block[lost:]
        start += lost
        n = self.n
        return {"first": start, "next": end, "rate_hz": self.rate_hz,
                "columns": ["t_s", "state", "q_ref_rad", "q_rad", "duty"],
                "t_s": block[:, 0].round(6).tolist(),
                "state": [STATES[int(s)] for s in block[:, 1]],
                "q_ref_rad": block[:, 2:2 + n].tolist(), "q_rad": block[:, 2 + n:2 + 2 * n].tolist(),
                "duty": block[:, 2 + 2 * n:].tolist()}
