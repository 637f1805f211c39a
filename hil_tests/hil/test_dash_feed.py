"""The page's window of the decimated trace: rows from the controller's own ring
(controller_target.trace.TraceRing, written as the control thread writes it) merged in
order, a gap marked where the ring overwrote rows before they were read, a new epoch
when the controller restarts; and the poller against a controller that is not there."""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller_target.safety import State
from controller_target.trace import TraceRing
from hil.dash.feed import AdminFeed, TraceBuffer, finite

PERIOD_S = 0.001
N = 6


def fill(ring: TraceRing, k0: int, k1: int, t0_s: float = 0.0) -> None:
    """Ticks k0..k1-1 with values that name their tick: q_ref = k, q = -k, duty = k / 1e6."""
    for k in range(k0, k1):
        v = np.full(N, float(k))
        ring.maybe_add(k, t0_s + k * PERIOD_S, State.RUNNING, v, -v, v / 1e6)


def ticks_of(view: dict) -> list:
    """The tick each row came from (None for a gap row), read back from q_ref."""
    return [None if r is None else int(round(r[0])) for r in view["q_ref_rad"]]


def test_rows_arrive_in_order_once_each_whatever_the_polling():
    ring = TraceRing(N, PERIOD_S, rate_hz=100, rows=64)   # one row per 10 ticks
    buf = TraceBuffer()
    k = 0
    for k1 in (5, 10, 11, 250, 251, 251, 600):   # polls between writes, and one with nothing new
        fill(ring, k, k1)
        k = k1
        buf.add(ring.since(buf.next))
    view = buf.since(0)
    assert ticks_of(view) == list(range(0, 600, 10)) and view["next"] == 60
    assert view["t_s"] == pytest.approx([k * PERIOD_S for k in range(0, 600, 10)])
    assert view["duty"][-1] == pytest.approx([590e-6] * N)
    assert view["q_rad"][3] == [-30.0] * N
    assert view["rate_hz"] == pytest.approx(100.0)
    # a page that has rows up to index 57 gets the last two
    assert ticks_of(buf.since(58)) == [580, 590] and buf.since(60)["t_s"] == []
    assert buf.gaps == 0 and buf.epoch == 0


def test_rows_overwritten_before_a_poll_leave_a_gap_row():
    ring = TraceRing(N, PERIOD_S, rate_hz=100, rows=16)
    buf = TraceBuffer()
    fill(ring, 0, 100)                # rows 0..9
    buf.add(ring.since(buf.next))
    fill(ring, 100, 500)              # rows 10..49: the ring keeps the newest 15
    reply = ring.since(buf.next)
    assert reply["first"] == 35       # the oracle: 50 written, 16 slots, one kept free
    buf.add(reply)
    ticks = ticks_of(buf.since(0))
    assert ticks == list(range(0, 100, 10)) + [None] + list(range(350, 500, 10))
    assert buf.gaps == 1 and buf.since(0)["t_s"][10] is None
    # the gap row carries the index of the row after it: a page at index 10 sees the gap
    assert ticks_of(buf.since(10))[:2] == [None, 350]


def test_a_restarted_controller_starts_a_new_epoch():
    ring = TraceRing(N, PERIOD_S, rate_hz=100, rows=64)
    buf = TraceBuffer()
    fill(ring, 0, 300)
    buf.add(ring.since(buf.next))
    fresh = TraceRing(N, PERIOD_S, rate_hz=100, rows=64)  # a new session on the same port
    fill(fresh, 0, 50)
    buf.add(fresh.since(buf.next))    # asks since 30; the new ring has 5 rows: next goes back
    assert buf.epoch == 1 and buf.since(0)["t_s"] == [] and buf.next == 5
    buf.add(fresh.since(0))
    assert ticks_of(buf.since(0)) == [0, 10, 20, 30, 40]


def test_the_window_keeps_the_newest_rows():
    ring = TraceRing(N, PERIOD_S, rate_hz=100, rows=512)
    buf = TraceBuffer(max_rows=100)
    for k in range(0, 3000, 500):
        fill(ring, k, k + 500)
        buf.add(ring.since(buf.next))
    assert ticks_of(buf.since(0)) == list(range(2000, 3000, 10))


def test_non_finite_values_become_null():
    assert finite({"a": [1.0, float("nan")], "b": float("inf"), "c": "x", "d": 2}) == \
        {"a": [1.0, None], "b": None, "c": "x", "d": 2}


def test_the_feed_says_why_when_no_controller_listens(free_port):
    feed = AdminFeed(("127.0.0.1", free_port)).start()
    try:
        deadline = time.monotonic() + 5
        while feed.view(0, None)["error"] is None and time.monotonic() < deadline:
            time.sleep(0.02)
        view = feed.view(0, None)
    finally:
        feed.stop()
    assert view["status"] is None and view["trace"]["t_s"] == []
    assert f"nothing listens on 127.0.0.1:{free_port}" in view["error"]
