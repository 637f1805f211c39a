"""Fault models on a simulated clock: no sockets, no sleeping; times are exact."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hil.faults.models import (Close, Framing, FrameSplitter, Pipeline, flip_bits, swap_words)
from hil.faults.spec import DOWNSTREAM, UPSTREAM, FaultSet, FaultSpec
from protocol import HelloFrame, StateFrame, Wire, encode

RAW48 = Framing(48)


def pipeline(*specs, stream=DOWNSTREAM, framing=RAW48, t0=0.0, seed=0, connection=0):
    faults = FaultSet()
    for spec in specs:
        faults.add(spec, t0)
    return faults, Pipeline(faults, stream, framing, t0=t0, seed=seed, connection=connection)


def data_of(out):
    return b"".join(item for _, item in out if isinstance(item, bytes))


def frames(count, size=48):
    """Frames whose bytes say which frame they are."""
    return [bytes([k % 256]) * size for k in range(count)]


def chunked(blob, sizes):
    pos, out = 0, []
    for n in sizes:
        if pos >= len(blob):
            break
        out.append(blob[pos:pos + n])
        pos += n
    if pos < len(blob):
        out.append(blob[pos:])
    return out


# ----------------------------------------------------------------------------- framing
def test_framing_sizes_follow_the_protocol():
    assert Framing.for_stream(DOWNSTREAM, 6, "raw") == Framing(48, 0)
    assert Framing.for_stream(UPSTREAM, 6, "raw") == Framing(24, 0)
    assert Framing.for_stream(DOWNSTREAM, 6, "framed") == Framing(76, 40)
    assert Framing.for_stream(UPSTREAM, 6, "framed") == Framing(52, 40)
    fr = Framing(76, 40)
    assert [fr.frames_in(b) for b in (0, 39, 40, 115, 116)] == [0, 0, 1, 1, 2]
    assert [fr.remaining_at(o) for o in (0, 10, 40, 41, 116)] == [40, 30, 0, 75, 0]


def test_splitter_reads_framed_headers_and_joins_mid_frame():
    hello = encode(HelloFrame(6, 0.001, "lockstep", 1), Wire.FRAMED)
    states = [encode(StateFrame(np.full(6, k * 0.1), np.zeros(6), seq=k), Wire.FRAMED)
              for k in range(3)]
    blob = hello + b"".join(states)
    sp = FrameSplitter(Framing.for_stream(DOWNSTREAM, 6, "framed"))
    got = [p for chunk in chunked(blob, [5, 1, 50, 3, 100]) for p in sp.split(chunk)]
    assert got == [(hello, False)] + [(s, True) for s in states]
    late = FrameSplitter(Framing(48), offset=50)  # joined 2 bytes into the second frame
    assert late.split(bytes(100)) == [(bytes(46), False), (bytes(48), True)]
    assert late.flush() == bytes(6)


# ----------------------------------------------------------------------------- no fault
def test_no_fault_passes_bytes_at_once_and_counts_them():
    faults, pipe = pipeline()
    assert pipe.passthrough
    assert pipe.feed(1.0, b"abc") == [(1.0, b"abc")]
    assert pipe.close(2.0, Close(False, "eof")) == [(2.0, Close(False, "eof"))]
    assert pipe.feed(3.0, b"late") == []  # nothing after the close
    assert (pipe.bytes_in, pipe.bytes_out) == (3, 3)


# ----------------------------------------------------------------------------- latency
def test_latency_delays_by_ms():
    _, pipe = pipeline(FaultSpec("latency", attributes={"ms": 20}))
    assert pipe.feed(1.0, b"a") == []
    assert pipe.next_deadline() == pytest.approx(1.02)
    assert pipe.advance(1.0199) == []
    assert pipe.advance(1.05) == [(pytest.approx(1.02), b"a")]


def test_latency_with_jitter_preserves_order_and_bounds():
    _, pipe = pipeline(FaultSpec("latency", attributes={"ms": 20, "jitter_ms": 15}))
    out = []
    for k in range(2000):
        out += pipe.feed(k * 1e-3, k.to_bytes(2, "little"))
    out += pipe.advance(math.inf)
    times = [t for t, _ in out]
    assert [int.from_bytes(b, "little") for _, b in out] == list(range(2000))
    assert all(b >= a for a, b in zip(times, times[1:]))
    delays = np.array(times) - np.arange(2000) * 1e-3
    assert delays.min() >= 0.005 - 1e-12 and delays.max() <= 0.035 + 1e-12
    assert delays.max() > 0.03 and np.median(delays) > 0.02  # jitter did act (and order held it back)


def test_latency_window_relative_to_when_added():
    faults = FaultSet()
    pipe = Pipeline(faults, DOWNSTREAM, RAW48, t0=0.0)
    faults.add(FaultSpec("latency", attributes={"ms": 100}, start_s=1.0, duration_s=1.0), 10.0)
    out = pipe.feed(10.5, b"a")                        # before the window: at once
    out += pipe.feed(11.5, b"b") + pipe.feed(11.95, b"c")
    out += pipe.feed(12.0, b"d")                       # window over, but behind c
    out += pipe.feed(12.2, b"e")
    out += pipe.advance(math.inf)
    assert out == [(10.5, b"a"), (pytest.approx(11.6), b"b"), (pytest.approx(12.05), b"c"),
                   (pytest.approx(12.05), b"d"), (12.2, b"e")]


def test_toxicity_per_chunk_for_latency():
    _, pipe = pipeline(FaultSpec("latency", attributes={"ms": 1000}, toxicity=0.25))
    immediate = sum(1 for k in range(4000) for t, _ in pipe.feed(k * 2.0, b"x") if t == k * 2.0)
    assert abs(immediate - 3000) < 5 * math.sqrt(4000 * 0.25 * 0.75)


# ----------------------------------------------------------------------------- bandwidth
def test_bandwidth_releases_at_the_rate():
    entry_spec = FaultSpec("bandwidth", attributes={"bytes_per_s": 1000})
    faults, pipe = pipeline(entry_spec)
    assert pipe.feed(0.0, bytes(100)) == []           # 10-byte pieces (10 ms worth)
    assert len(data_of(pipe.advance(0.0555))) == 50
    assert pipe.feed(0.061, bytes(50)) == [(pytest.approx(0.06), bytes(10))]  # due at 0.06
    # the 50 new bytes queue behind the first 100
    out = pipe.advance(math.inf)
    assert len(data_of(out)) == 90
    assert [t for t, _ in out] == pytest.approx([0.07, 0.08, 0.09, 0.10, 0.11, 0.12, 0.13,
                                                 0.14, 0.15])
    assert faults.get("bandwidth_downstream").counters == {"bytes_limited": 150}


# ----------------------------------------------------------------------------- slicer
def test_slicer_pieces_and_delays():
    _, pipe = pipeline(FaultSpec("slicer", attributes={"size": 3, "delay_ms": 1}))
    out = pipe.feed(0.0, b"0123456789") + pipe.advance(0.0025)
    out += pipe.feed(0.0025, b"ab") + pipe.advance(math.inf)
    assert [b for _, b in out] == [b"012", b"345", b"678", b"9", b"ab"]
    assert [t for t, _ in out] == pytest.approx([0, 0.001, 0.002, 0.003, 0.004])


def test_slicer_one_byte_keeps_the_stream():
    _, pipe = pipeline(FaultSpec("slicer", attributes={"size": 1}))
    out = pipe.feed(0.0, b"hello")
    assert [b for _, b in out] == [b"h", b"e", b"l", b"l", b"o"]


def test_slicer_size_variation_stays_in_bounds():
    _, pipe = pipeline(FaultSpec("slicer", attributes={"size": 8, "size_variation": 5}))
    blob = bytes(range(256)) * 8
    out = pipe.feed(0.0, blob)
    sizes = [len(b) for _, b in out]
    assert data_of(out) == blob
    assert min(sizes) >= 3 and max(sizes) <= 13 and len(set(sizes)) > 5


# ----------------------------------------------------------------------------- byte_swap
@given(st.lists(st.integers(1, 9), min_size=1, max_size=40))
def test_byte_swap_keeps_word_alignment_across_chunks(sizes):
    blob = bytes(range(200))
    _, pipe = pipeline(FaultSpec("byte_swap"))
    out = []
    for chunk in chunked(blob, sizes):
        out += pipe.feed(0.0, chunk)
    assert data_of(out) == swap_words(blob, 4)       # 200 = 50 words
    assert pipe.held_bytes == 0


def test_byte_swap_holds_a_partial_word_until_close_and_joins_mid_word():
    _, pipe = pipeline(FaultSpec("byte_swap", attributes={"word": 2}))
    assert data_of(pipe.feed(0.0, b"abc")) == b"ba"
    assert pipe.close(0.0, Close(False, "eof")) == [(0.0, b"c"), (0.0, Close(False, "eof"))]
    faults, pipe = pipeline()
    pipe.feed(0.0, b"012345")                         # 6 bytes gone by: mid-word
    faults.add(FaultSpec("byte_swap"), 0.0)
    assert data_of(pipe.feed(0.1, b"67" + b"89ab" + b"c")) == b"67" + b"ba98"
    assert data_of(pipe.feed(0.2, b"def")) == b"fedc"


# ----------------------------------------------------------------------------- corrupt
def test_flip_bits_maps_the_draw_to_a_bit():
    u = np.array([0.0, 0.5, 0.0999, 0.1, 0.9])
    out, flips = flip_bits(bytes(5), u, 0.1)
    assert flips == 2 and out == bytes([1, 0, 0x80, 0, 0])


def test_corrupt_flip_rate_is_binomial_and_one_bit_per_byte():
    n, p = 200_000, 0.01
    faults, pipe = pipeline(FaultSpec("corrupt", attributes={"probability": p}), seed=7)
    blob = np.random.default_rng(1).integers(0, 256, n, dtype=np.uint8).tobytes()
    out = data_of(pipe.feed(0.0, blob))
    diff = np.frombuffer(out, np.uint8) ^ np.frombuffer(blob, np.uint8)
    hit = np.flatnonzero(diff)
    sd = math.sqrt(n * p * (1 - p))
    assert abs(hit.size - n * p) < 5 * sd
    assert np.all(np.unpackbits(diff[hit][:, None], axis=1).sum(axis=1) == 1)
    per_bit = np.bincount(np.log2(diff[hit]).astype(int), minlength=8)
    assert np.all(np.abs(per_bit - hit.size / 8) < 5 * math.sqrt(hit.size / 8))
    assert faults.get("corrupt_downstream").counters["bits_flipped"] == hit.size


def test_corrupt_is_deterministic_by_seed_whatever_the_chunking():
    blob = bytes(20_000)

    def run(seed, sizes):
        _, pipe = pipeline(FaultSpec("corrupt", attributes={"probability": 0.05}), seed=seed)
        return b"".join(data_of(pipe.feed(0.0, c)) for c in chunked(blob, sizes))

    a = run(3, [20_000])
    assert a == run(3, [1, 7, 100, 3000] * 10) != run(4, [20_000])
    assert a != blob


# ----------------------------------------------------------------------------- frames
def test_drop_every_tenth_frame_exactly_in_any_chunking():
    stream = b"".join(frames(100))
    faults, pipe = pipeline(FaultSpec("drop", attributes={"every": 10}))
    out = b"".join(data_of(pipe.feed(0.0, c)) for c in chunked(stream, [1, 47, 49, 200, 13] * 40))
    kept = [out[i:i + 48] for i in range(0, len(out), 48)]
    assert len(kept) == 90 and len(out) == 90 * 48
    assert [f[0] for f in kept] == [k for k in range(100) if (k + 1) % 10]
    assert faults.get("drop_downstream").counters == {"frames_dropped": 10}


def test_duplicate_counts_match_the_output_and_the_seed():
    stream = b"".join(frames(1000, 24))
    faults, pipe = pipeline(FaultSpec("duplicate", UPSTREAM, toxicity=0.3), stream=UPSTREAM,
                            framing=Framing(24), seed=5)
    out = data_of(pipe.feed(0.0, stream))
    dup = faults.get("duplicate_upstream").counters["frames_duplicated"]
    assert len(out) == (1000 + dup) * 24
    assert abs(dup - 300) < 5 * math.sqrt(1000 * 0.3 * 0.7)
    ids = [out[i] for i in range(0, len(out), 24)]
    assert sorted(set(ids)) == sorted({k % 256 for k in range(1000)})
    _, again = pipeline(FaultSpec("duplicate", UPSTREAM, toxicity=0.3), stream=UPSTREAM,
                        framing=Framing(24), seed=5)
    assert data_of(again.feed(0.0, stream)) == out


def test_drop_leaves_framed_hello_alone():
    hello = encode(HelloFrame(6, 0.001, "lockstep", 1), Wire.FRAMED)
    state = encode(StateFrame(np.zeros(6), np.zeros(6)), Wire.FRAMED)
    _, pipe = pipeline(FaultSpec("drop"), framing=Framing.for_stream(DOWNSTREAM, 6, "framed"))
    assert data_of(pipe.feed(0.0, hello + state * 5 + state[:10])) == hello
    assert data_of(pipe.close(0.0, Close(False, "eof"))) == state[:10]  # a partial frame is flushed


# ----------------------------------------------------------------------------- closing faults
def test_limit_data_closes_after_n_bytes():
    faults, pipe = pipeline(FaultSpec("limit_data", attributes={"bytes": 100}))
    out = []
    for k in range(5):
        out += pipe.feed(k * 0.1, bytes(30))
    assert len(data_of(out)) == 100
    assert isinstance(out[-1][1], Close) and not out[-1][1].rst and out[-1][0] == pytest.approx(0.3)
    assert "after 100 bytes" in out[-1][1].reason and pipe.closed is not None
    assert faults.get("limit_data_downstream").counters == {"closes": 1}


def test_stall_at_t2_for_100ms_then_releases():
    faults = FaultSet()
    pipe = Pipeline(faults, DOWNSTREAM, RAW48, t0=0.0)
    faults.add(FaultSpec("stall", attributes={"ms": 100}, start_s=2.0), 0.0)
    assert pipe.feed(1.0, b"a") == [(1.0, b"a")]
    assert pipe.feed(2.05, b"b") == [] and pipe.feed(2.08, b"c") == []
    assert pipe.next_deadline() == pytest.approx(2.1)
    assert pipe.held_bytes == 2
    assert pipe.advance(2.3) == [(pytest.approx(2.1), b"b"), (pytest.approx(2.1), b"c")]
    assert pipe.feed(2.31, b"d") == [(2.31, b"d")]
    # a connection that arrives later gets its own 100 ms stall
    later = Pipeline(faults, DOWNSTREAM, RAW48, t0=5.0, connection=1)
    assert later.feed(5.05, b"e") == [] and later.advance(5.2) == [(pytest.approx(5.1), b"e")]


def test_stall_with_close_is_a_timeout():
    faults, pipe = pipeline(FaultSpec("stall", attributes={"ms": 250, "close": True}))
    assert pipe.feed(0.1, b"held") == []
    out = pipe.advance(10.0)                          # the caller came late; the close did not
    assert len(out) == 1 and out[0][0] == pytest.approx(0.25)
    assert isinstance(out[0][1], Close) and "stall timeout" in out[0][1].reason
    assert faults.get("stall_downstream").counters == {"timeouts": 1, "bytes_discarded": 4}


def test_stall_until_the_window_ends():
    _, pipe = pipeline(FaultSpec("stall", duration_s=0.5))
    assert pipe.feed(0.2, b"x") == []
    assert pipe.advance(1.0) == [(pytest.approx(0.5), b"x")]


def test_blackhole_swallows_and_holds_the_close_until_it_ends():
    faults, pipe = pipeline(FaultSpec("blackhole", duration_s=1.0))
    assert pipe.feed(0.1, bytes(10)) == []
    assert pipe.close(0.2, Close(False, "eof")) == []
    assert pipe.advance(0.9) == []
    assert pipe.advance(2.0) == [(pytest.approx(1.0), Close(False, "eof"))]
    assert faults.get("blackhole_downstream").counters == {"bytes_swallowed": 10}


def test_reset_peer_after_a_delay():
    _, pipe = pipeline(FaultSpec("reset_peer", attributes={"delay_ms": 50}))
    assert pipe.feed(0.01, b"before") == [(0.01, b"before")]
    out = pipe.advance(0.2)
    assert out == [(pytest.approx(0.05), Close(True, out[0][1].reason))] and out[0][1].rst
    assert pipe.feed(0.3, b"after") == []


def test_slow_close_delays_the_close_only():
    _, pipe = pipeline(FaultSpec("slow_close", attributes={"delay_ms": 200}))
    assert pipe.feed(1.0, b"x") == [(1.0, b"x")]
    assert pipe.close(1.0, Close(False, "eof")) == []
    assert pipe.advance(1.5) == [(pytest.approx(1.2), Close(False, "eof"))]


# ----------------------------------------------------------------------------- live changes
def test_faults_follow_live_add_update_and_remove():
    faults, pipe = pipeline()
    assert pipe.feed(0.0, b"a") == [(0.0, b"a")]
    faults.add(FaultSpec("latency", attributes={"ms": 100}), 1.0)
    assert not pipe.passthrough
    assert pipe.feed(1.0, b"b") == []
    faults.update("latency_downstream", {"attributes": {"ms": 10}})
    assert pipe.feed(1.01, b"c") == []
    assert pipe.advance(1.05) == []                   # c may not overtake b
    faults.remove("latency_downstream")
    assert pipe.advance(1.06) == [(1.06, b"b"), (1.06, b"c")]  # removal releases what was held
    assert pipe.passthrough


def test_removing_a_stall_releases_what_it_held():
    faults, pipe = pipeline(FaultSpec("stall"))
    assert pipe.feed(0.1, b"x") == []
    faults.clear()
    assert pipe.advance(0.2) == [(0.2, b"x")]


def test_output_does_not_depend_on_when_the_caller_advances():
    specs = (FaultSpec("latency", attributes={"ms": 3, "jitter_ms": 2}),
             FaultSpec("duplicate", toxicity=0.5),
             FaultSpec("corrupt", attributes={"probability": 0.01}),
             FaultSpec("slicer", attributes={"size": 5, "size_variation": 4, "delay_ms": 0.1}))
    stream = [(k * 1e-3, bytes([k % 256]) * 48) for k in range(200)]

    def run(tick):
        _, pipe = pipeline(*specs, seed=11)
        out = []
        for t, data in stream:
            while tick and pipe.next_deadline() <= t:
                out += pipe.advance(pipe.next_deadline())
            out += pipe.feed(t, data)
        return out + pipe.advance(math.inf)

    eager, lazy = run(True), run(False)
    assert eager == lazy and len(data_of(eager)) > 200 * 48
