"""Fuzz: random and mutated byte streams only ever give frames, NEED_DATA/CLOSED, or a
protocol error, and the decoder never holds more than one partial frame."""

import struct

from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (CLOSED, NEED_DATA, CommandFrame, Decoder, FrameKind, HelloFrame,
                      ProtocolError, RefuseFrame, StateFrame, encode)

FRAME_TYPES = (StateFrame, CommandFrame, HelloFrame, RefuseFrame)
MAX_FRAME = 24 + 1024 + 4


def run(dec, chunks, eof):
    try:
        for chunk in chunks:
            dec.feed(chunk)
            while True:
                f = dec.next_frame()
                if f is NEED_DATA:
                    assert dec.pending_bytes < MAX_FRAME
                    break
                assert f is not CLOSED
                assert isinstance(f, FRAME_TYPES)
        if eof:
            dec.feed(b"")
            while (f := dec.next_frame()) is not CLOSED:
                assert isinstance(f, FRAME_TYPES)
    except ProtocolError:
        pass


decoders = st.sampled_from([
    (FrameKind.STATE, 6, "raw"), (FrameKind.COMMAND, 6, "raw"), (FrameKind.STATE, 1, "raw"),
    (FrameKind.STATE, 6, "framed"), (FrameKind.COMMAND, 7, "framed"),
])


@settings(max_examples=400, deadline=None)
@given(decoders, st.lists(st.binary(min_size=1, max_size=200), max_size=12), st.booleans())
def test_random_bytes(spec, chunks, eof):
    run(Decoder(*spec), chunks, eof)


def valid_stream(kind, n, wire, count):
    out = []
    if wire == "framed":
        out.append(encode(HelloFrame(n, 0.001, "lockstep", 1 if kind is FrameKind.STATE else 2), wire))
    for k in range(count):
        if kind is FrameKind.STATE:
            out.append(encode(StateFrame([0.1 * k] * n, [1.0 + k] * n, seq=k), wire))
        else:
            out.append(encode(CommandFrame([0.01 * k] * n, seq=k), wire))
    return b"".join(out)


@settings(max_examples=400, deadline=None)
@given(decoders, st.integers(1, 8),
       st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=6),
       st.lists(st.integers(0, 10_000), max_size=6), st.booleans(), st.integers(1, 64))
def test_mutated_valid_streams(spec, count, flips, cuts, eof, chunk):
    data = bytearray(valid_stream(*spec, count))
    for pos, val in flips:
        data[pos % len(data)] = val
    for c in sorted(cuts, reverse=True):
        del data[c % max(1, len(data))]
    chunks = [bytes(data[i:i + chunk]) for i in range(0, len(data), chunk)]
    run(Decoder(*spec), chunks, eof)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(width=32, allow_nan=True, allow_infinity=True), min_size=12, max_size=12))
def test_any_float32_payload(values):
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(struct.pack("<12f", *values))
    try:
        f = dec.next_frame()
        assert isinstance(f, StateFrame)
    except ProtocolError:
        pass
