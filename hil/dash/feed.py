"""What the tuning page shows, polled from the controller's admin endpoint.

:class:`TraceBuffer` is pure (no socket, no clock): it merges successive ``trace`` replies
(``{first, next, t_s, q_ref_rad, q_rad, duty, ...}``, see ``controller_target.trace``) into
one window of rows with their sample index, marks a gap where the controller's ring had
already overwritten rows we never saw (a null row: the plots break the line there), and
starts a new *epoch* when the controller's stream restarts (a new session on that port: its
index or its time goes backwards). Pages ask for the rows after the index they have.

:class:`AdminFeed` is the thread that polls one admin connection: ``trace`` with ``since``
at ``trace_hz`` and ``status`` at ``status_hz``, whatever the number of pages open, so the
controller's loop does no more for ten pages than for one (its cost per request is a
snapshot copy at most once per tick, see ``controller_target.admin``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from hil.admin_client import AdminConnection
from hil.errors import UserError

TRACE_HZ = 20.0          # trace polls per second (the ring holds ~40 s at 100 Hz)
STATUS_HZ = 5.0          # status polls per second
RETRY_S = 0.5            # wait before reconnecting to a controller that is not there
WINDOW_ROWS = 6000       # rows kept for the pages: 60 s at the ring's 100 Hz
DIGITS = 6               # rad and duty rounded for the page (1 urad, 1e-6 duty)


def _vec(v, nd: int = DIGITS) -> list | None:
    return None if v is None else [round(x, nd) for x in v]


def finite(obj):
    """``obj`` with every non-finite float (NaN before the first sample) as None: JSON
    for a browser has no NaN."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [finite(v) for v in obj]
    return obj


class TraceBuffer:
    """A window of the controller's decimated trace, merged from ``trace`` replies."""

    def __init__(self, max_rows: int = WINDOW_ROWS) -> None:
        # (index, t_s, q_ref_rad (n,), q_rad (n,), duty (n,)); a gap row has t_s and values None
        self.rows: deque = deque(maxlen=max_rows)
        self.next = 0          # the index to ask the controller for next
        self.epoch = 0         # bumped when the controller's stream restarts
        self.rate_hz: float | None = None
        self.gaps = 0

    def add(self, reply: dict) -> None:
        """Merge one ``trace`` reply (``ok`` true) that answered ``since = self.next``."""
        first, nxt, t = int(reply["first"]), int(reply["next"]), reply["t_s"]
        last_t = next((r[1] for r in reversed(self.rows) if r[1] is not None), None)
        if nxt < self.next or (t and last_t is not None and t[0] < last_t):
            self.rows.clear()          # a new controller on this port: start over
            self.epoch += 1
        elif self.rows and first > self.next and t:
            self.rows.append((first, None, None, None, None))   # rows lost: break the line
            self.gaps += 1
        self.rate_hz = reply.get("rate_hz", self.rate_hz)
        for i, row in enumerate(zip(t, reply["q_ref_rad"], reply["q_rad"], reply["duty"])):
            self.rows.append((first + i, *finite(list(row))))
        self.next = nxt

    def since(self, index: int) -> dict:
        """Rows with index >= ``index`` as columns: t_s (m,), q_ref_rad/q_rad/duty (m, n);
        ``next`` is the index to ask for next time."""
        start = 0
        if self.rows and index > self.rows[0][0]:
            # rows are in index order: find the first >= index from the end (pages ask for
            # the newest few rows 20 times a second)
            start = len(self.rows)
            while start > 0 and self.rows[start - 1][0] >= index:
                start -= 1
        picked = [self.rows[i] for i in range(start, len(self.rows))]
        return {"epoch": self.epoch, "next": self.next, "rate_hz": self.rate_hz,
                "t_s": [r[1] for r in picked],
                "q_ref_rad": [_vec(r[2]) for r in picked], "q_rad": [_vec(r[3]) for r in picked],
                "duty": [_vec(r[4]) for r in picked]}


class AdminFeed:
    """A thread polling ``status`` and ``trace`` on one admin connection."""

    def __init__(self, address: tuple[str, int], *, trace_hz: float = TRACE_HZ,
                 status_hz: float = STATUS_HZ, timeout_s: float = 2.0) -> None:
        self.address = address
        self.trace_period_s = 1.0 / trace_hz
        self.status_period_s = 1.0 / status_hz
        self.timeout_s = timeout_s
        self.buffer = TraceBuffer()
        self.status: dict | None = None     # the newest ok status reply
        self.status_seq = 0                 # bumped with each new status
        self.error: str | None = None       # why the controller cannot be read now
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._kick = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "AdminFeed":
        self._thread = threading.Thread(target=self._run, name="dash-feed", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._kick.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def refresh(self) -> None:
        """Ask for a status now (after a change made from the page)."""
        self._kick.set()

    def view(self, since: int, epoch: int | None) -> dict:
        """What a page polls: the newest status and the trace rows after ``since`` (all
        rows in the window if ``epoch`` is not the current one)."""
        with self._lock:
            if epoch != self.buffer.epoch:
                since = 0
            return {"status": self.status, "status_seq": self.status_seq, "error": self.error,
                    "trace": self.buffer.since(since)}

    def joints(self) -> int | None:
        with self._lock:
            return len(self.status["gains"]["kp"]) if self.status else None

    def _run(self) -> None:
        conn = AdminConnection(self.address, self.timeout_s)
        next_status = next_trace = time.monotonic()
        try:
            while not self._stop.is_set():
                try:
                    now = time.monotonic()
                    if now >= next_status or self._kick.is_set():
                        self._kick.clear()
                        self._poll_status(conn)
                        next_status = now + self.status_period_s
                    if now >= next_trace:
                        self._poll_trace(conn)
                        next_trace = now + self.trace_period_s
                except UserError as exc:
                    conn.close()
                    with self._lock:
                        self.error = str(exc)
                    self._kick.wait(RETRY_S)
                    continue
                self._kick.wait(max(0.0, min(next_status, next_trace) - time.monotonic()))
        finally:
            conn.close()

    def _poll_status(self, conn: AdminConnection) -> None:
        reply = conn.ask({"cmd": "status"})
        with self._lock:
            if reply.get("ok"):
                self.status, self.error = finite(reply), None
                self.status_seq += 1
            else:
                self.error = f"status: {reply.get('error')}"

    def _poll_trace(self, conn: AdminConnection) -> None:
        reply = conn.ask({"cmd": "trace", "since": self.buffer.next})
        if not reply.get("ok"):
            with self._lock:
                self.error = f"trace: {reply.get('error')}"
            return
        with self._lock:
            self.buffer.add(reply)
