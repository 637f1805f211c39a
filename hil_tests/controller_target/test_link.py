"""The controller's TCP link (controller_target/link.py) over a socketpair, its timeouts and
connect backoff on an injected clock: framed repeats dropped and counted, gaps counted,
a closed or mis-speaking peer ends the link with its code. No sleeps."""

from __future__ import annotations

import select
import socket

import numpy as np

import pytest

from controller_target.link import LinkError, LinkLost, PlantLink
from hil_timing.clock import SimClock
from protocol import StateFrame, encode

N = 2


class SteppingClock(SimClock):
    """Every reading moves the time on by ``step`` (a deadline passes without waiting)."""

    def __init__(self, step: float) -> None:
        super().__init__()
        self.step = step

    def now(self) -> float:
        return self.advance(self.step)


def state(seq: int, q: float = 0.0) -> StateFrame:
    return StateFrame(np.full(N, q), np.zeros(N), seq=seq, ack=0, sim_time_s=seq * 1e-3)


@pytest.fixture
def pair():
    a, b = socket.socketpair()
    yield a, b
    a.close()
    b.close()


def link_on(sock, wire="framed", mode="realtime", clock=None) -> PlantLink:
    link = PlantLink("test", 0, N, wire=wire, mode=mode, clock=clock)
    link.adopt(sock)
    return link


def test_poll_keeps_the_newest_state_and_counts_repeats_and_gaps(pair):
    a, b = pair
    link = link_on(a)
    b.sendall(b"".join(encode(state(s, q=s), "framed") for s in (0, 1, 1, 2, 5)))
    newest = link.poll_state()
    assert newest.seq == 5 and newest.q_rad[0] == 5.0
    assert link.states_duplicated == 1           # the second seq 1
    assert link.states_missing == 2              # 3 and 4
    assert link.poll_state() is None             # nothing more


def test_recv_gives_each_state_once_in_order(pair):
    a, b = pair
    link = link_on(a, mode="lockstep")
    seen = []
    link.on_wire = lambda direction, frame, *data: seen.append((direction, frame.seq))
    b.sendall(b"".join(encode(state(s), "framed") for s in (7, 7, 8)))
    assert [link.recv_state(1.0).seq for _ in range(2)] == [7, 8]
    assert seen == [("downstream", 7), ("downstream", 8)] and link.states_duplicated == 1


def test_a_receive_timeout_is_read_on_the_links_clock(pair):
    a, _ = pair
    link = link_on(a, clock=SteppingClock(1.0))   # each reading: 1 s later
    assert link.recv_state(0.5) is None            # the deadline passed: no wait for data
    assert link.connected


def test_the_raw_wire_has_no_seq_to_judge(pair):
    a, b = pair
    link = link_on(a, wire="raw")
    b.sendall(encode(state(0), "raw") * 3)
    assert link.poll_state() is not None and link.states_duplicated == 0


def test_poll_counts_every_state_received_for_the_streams_rate(pair):
    a, b = pair
    link = link_on(a)
    b.sendall(b"".join(encode(state(s), "framed") for s in (0, 1, 1, 2, 5)))
    link.poll_state()
    # the rate check counts received + missing: what the plant sent (0, 1, 2, [3, 4], 5)
    assert link.states_received == 4 and link.states_received + link.states_missing == 6


def test_arrival_phase_is_the_frames_phase_whatever_some_late_ones_say(pair, monkeypatch):
    """The moment the releases are put in step with: frames due every 1 ms arrive at
    0.3 ms past each millisecond, three of them held up (0.8 ms, the last one 0.6 ms, and
    0.5 ms later); what came before the call is dropped, the median phase on the period's
    circle is the frames' (a late one is not an early one), and fewer than half the frames
    asked for is None. Simulated time: the link's blocking select moves the clock to the
    next frame's arrival (and 10 us to wake up), or by the whole timeout."""
    a, b = pair
    late = {3: 0.8e-3, 6: 0.5e-3, 10: 0.6e-3}
    due = [k * 1e-3 + 0.3e-3 + late.get(k, 0.0) for k in range(1, 11)]
    clock = SimClock()
    waits = []
    real_select = select.select

    def blocking_select(rl, wl, xl, timeout=None):
        waits.append(timeout)
        if real_select(rl, wl, xl, 0)[0]:
            return rl, [], []
        if due and due[0] <= clock.now() + timeout:
            clock.sleep_until(due.pop(0) + 10e-6)
            b.sendall(encode(state(0, q=2.0), "raw"))
            return rl, [], []
        clock.advance(timeout)
        return [], [], []

    monkeypatch.setattr("controller_target.link.select.select", blocking_select)
    link = link_on(a, wire="raw", clock=clock)
    b.sendall(encode(state(0, q=1.0), "raw") * 2)          # before the call: dropped
    t = link.arrival_phase(1e-3, frames=10, timeout_s=0.05)
    assert (t % 1e-3) == pytest.approx(0.31e-3, abs=1e-9)  # woken 10 us after it came
    assert link.states_received == 2 + 10
    # it waited by blocking (a timeout each time), never by polling with a zero timeout
    assert waits and all(w > 0 for w in waits)
    assert link.arrival_phase(1e-3, frames=10, timeout_s=0.01) is None   # no frames now
    assert clock.now() == pytest.approx(10.91e-3 + 0.01)   # waited out its whole timeout


def test_a_closed_peer_and_bad_bytes_end_the_link_with_their_code(pair):
    a, b = pair
    link = link_on(a)
    b.close()
    with pytest.raises(LinkLost) as lost:
        link.poll_state()
    assert lost.value.code == "link_lost" and not link.connected
    c, d = socket.socketpair()
    try:
        link.adopt(c)
        good = encode(state(1), "framed")
        d.sendall(good[:-1] + bytes([good[-1] ^ 0xFF]))   # the CRC no longer matches
        with pytest.raises(LinkLost) as bad:
            link.poll_state()
        assert bad.value.code == "crc" and not link.connected
    finally:
        c.close()
        d.close()


def test_connect_retries_with_doubling_backoff_until_its_deadline():
    """Nobody listens: refused at once; the waits (50, 100, 200, 400 ms) pass on the
    link's SimClock, and the next one would end after the 1 s deadline."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()                                       # a port nobody listens on
    clock = SimClock()
    link = PlantLink("127.0.0.1", port, N, clock=clock)
    with pytest.raises(LinkError, match=r"cannot reach the plant at 127.0.0.1:\d+: .*tried for 1 s"):
        link.connect(1.0, backoff_s=0.05, backoff_max_s=1.0)
    assert clock.now() == pytest.approx(0.05 + 0.1 + 0.2 + 0.4)
    assert link.connects == 0 and not link.connected
