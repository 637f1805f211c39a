"""The codec's fast paths (one precompiled ``struct`` pack / unpack per frame) give exactly
what the exact numpy paths give: the same bytes, the same frames, the same errors."""

import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import (NEED_DATA, CommandFrame, Decoder, FrameKind, LocalProtocolError,
                      RemoteProtocolError, StateFrame, encode)
from protocol.codec import CRC, HEADER, MAGIC, VERSION, _payload, plain_f32

TINY = float(np.finfo(np.float32).tiny)
# values at every edge of the float32 encoding: zeros of both signs, the denormal range and
# its rounding boundary, the largest float32 and just beyond it
EDGES = [0.0, -0.0, 1e-45, -1e-40, TINY, -TINY, TINY * (1 - 2**-25), TINY * (1 - 2**-23),
         np.nextafter(TINY, 0.0), 3.4028234e38, -3.4028235e38, 0.1, -2.5, 1e3, 1e6]


def exact(frame, wire):
    """encode() as it was before the fast path: numpy float32 payload, header, CRC."""
    payload = _payload(frame)
    if wire == "raw":
        return payload
    head = HEADER.pack(MAGIC, VERSION, int(frame.kind), len(payload), frame.flags, frame.seq,
                       frame.ack, frame.sim_time_s)
    return head + payload + CRC.pack(zlib.crc32(head + payload))


def outcome(fn):
    try:
        return fn()
    except LocalProtocolError as exc:
        return ("error", str(exc))


values = st.lists(st.one_of(st.sampled_from(EDGES), st.floats(allow_nan=False,
                                                                allow_infinity=False)),
                  min_size=6, max_size=6)


@settings(max_examples=300, deadline=None)
@given(q=values, tau=values, wire=st.sampled_from(["raw", "framed"]))
def test_encode_gives_the_exact_paths_bytes(q, tau, wire):
    state = StateFrame._trusted(np.array(q), np.array(tau), 7, 3, 0.25, 1)
    cmd = CommandFrame._trusted(np.array(q), 9, 8, 0.5, 0)
    for frame in (state, cmd):
        assert outcome(lambda: encode(frame, wire)) == outcome(lambda: exact(frame, wire))


@pytest.mark.parametrize("wire", ["raw", "framed"])
def test_negative_zero_goes_out_as_positive_zero(wire):
    data = encode(CommandFrame([-0.0, 0.5]), wire)
    assert data == exact(CommandFrame._trusted(np.array([0.0, 0.5])), wire)
    assert struct.pack("<f", -0.0) not in data[-12:]


@pytest.mark.parametrize("wire", ["raw", "framed"])
def test_non_finite_trusted_frames_are_refused_as_before(wire):
    frame = CommandFrame._trusted(np.array([0.1, np.nan]))
    with pytest.raises(LocalProtocolError, match="nan at index 1 does not fit in float32"):
        encode(frame, wire)


def decode_alone(kind, n, wire, data):
    """One whole frame buffered (the fast path)."""
    dec = Decoder(kind, n, wire)
    dec.feed(data)
    return dec_result(dec)


def decode_full(kind, n, wire, data):
    """The same frame with the first byte of the next one behind it (the full path)."""
    dec = Decoder(kind, n, wire)
    dec.feed(data[:5])
    assert dec.next_frame() is NEED_DATA
    dec.feed(data[5:] + data[:1])
    result = dec_result(dec)
    if result[0] == "error":
        return result
    return result[:3] + (result[3] - 1,)


def dec_result(dec):
    try:
        frame = dec.next_frame()
    except RemoteProtocolError as exc:
        return ("error", exc.code, str(exc))
    return (frame, dec.frames_decoded, dec.bytes_consumed, dec.pending_bytes)


raw_words = st.lists(st.integers(0, 2**32 - 1), min_size=12, max_size=12)
edge_words = st.lists(st.sampled_from([0, 0x80000000, 1, 0x807FFFFF, 0x00800000, 0x7F800000,
                                       0x7FC00000, 0x3F800000, 0x43FFFFFF, 0x44000000,
                                       0x447A0000, 0x447A0001, 0x7F000000, 0x7F7FFFFF,
                                       0x00FFFFFF, 0x01000000,
                                       0x49742400, 0xC9742401, 0x0000803F]),
                      min_size=12, max_size=12)


@settings(max_examples=300, deadline=None)
@given(words=st.one_of(raw_words, edge_words), wire=st.sampled_from(["raw", "framed"]),
       kind=st.sampled_from([FrameKind.STATE, FrameKind.COMMAND]))
def test_decode_of_one_buffered_frame_equals_the_full_path(words, wire, kind):
    n = 6
    m = 2 * n if kind is FrameKind.STATE else n
    payload = struct.pack(f"<{m}I", *words[:m])
    if wire == "framed":
        head = HEADER.pack(MAGIC, VERSION, int(kind), len(payload), 1, 5, 4, 0.125)
        data = head + payload + CRC.pack(zlib.crc32(head + payload))
    else:
        data = payload
    assert decode_alone(kind, n, wire, data) == decode_full(kind, n, wire, data)


def test_a_framed_frame_with_a_bad_crc_is_not_taken_by_the_fast_path():
    good = encode(StateFrame(np.zeros(6), np.ones(6), seq=2), "framed")
    bad = good[:-1] + bytes([good[-1] ^ 1])
    result = decode_alone(FrameKind.STATE, 6, "framed", bad)
    assert result[:2] == ("error", "crc")
    assert "CRC mismatch in state frame seq 2" in result[2]


def test_decoded_fast_path_frames_are_read_only():
    frame = decode_alone(FrameKind.STATE, 6, "raw", encode(StateFrame(np.ones(6), np.ones(6))))[0]
    with pytest.raises(ValueError):
        frame.q_rad[0] = 2.0
    with pytest.raises(ValueError):
        frame.tau_nm[0] = 2.0


@settings(max_examples=500, deadline=None)
@given(word=st.one_of(st.integers(0, 2**32 - 1), st.sampled_from([0, 0x80000000, 0x00800000,
                                                                   0x43FFFFFF, 0x44000000])),
       bound=st.sampled_from([1e3, 1e6, 512.0, 3.4028234e38, 1e-30]),
       negative_zero=st.booleans())
def test_plain_f32_matches_only_zeros_and_normals_below_the_bound(word, bound, negative_zero):
    data = struct.pack("<I", word)
    (x,) = struct.unpack("<f", data)
    matched = plain_f32((bound,), negative_zero).fullmatch(data) is not None
    if matched:
        assert x == 0.0 and (negative_zero or word == 0) or TINY <= abs(x) < bound
    if 2.0**-125 <= abs(x) < 2.0**-125 * 4 or 1.0 <= abs(x) < 2.0:
        assert matched == (abs(x) < bound)   # the common magnitudes are taken
