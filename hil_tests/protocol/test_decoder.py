"""Decoder: golden bytes back to frames from any fragmentation, and every remote error."""

import struct

import numpy as np
import pytest

from protocol import (CLOSED, NEED_DATA, CommandFrame, Decoder, FrameKind, HelloFrame,
                      LocalProtocolError, RefuseFrame, RemoteProtocolError, StateFrame, encode)
from protocol import errors as E

from hil_tests.protocol.golden import CASES, Q6, T6, f32, framed


def decoder_for(frame, wire, n):
    kind = FrameKind.STATE if isinstance(frame, (StateFrame, HelloFrame, RefuseFrame)) else FrameKind.COMMAND
    return Decoder(kind, n, wire)


def expected_frame(frame):
    """The frame after a float32 round trip, as the decoder must return it."""
    if isinstance(frame, StateFrame):
        return StateFrame(f32(frame.q_rad), f32(frame.tau_nm), seq=frame.seq, ack=frame.ack,
                          sim_time_s=frame.sim_time_s, flags=frame.flags)
    if isinstance(frame, CommandFrame):
        return CommandFrame(f32(frame.duty), seq=frame.seq, ack=frame.ack,
                            sim_time_s=frame.sim_time_s, flags=frame.flags)
    return frame


def drain(dec):
    out = []
    while True:
        f = dec.next_frame()
        if f is NEED_DATA or f is CLOSED:
            return out, f
        out.append(f)


@pytest.mark.parametrize("name,frame,wire,n,data", CASES, ids=[c[0] for c in CASES])
def test_decode_golden_bytes(name, frame, wire, n, data):
    dec = decoder_for(frame, wire, n)
    dec.feed(data)
    assert dec.next_frame() == expected_frame(frame)
    assert dec.next_frame() is NEED_DATA
    dec.feed(b"")
    assert dec.next_frame() is CLOSED


@pytest.mark.parametrize("name,frame,wire,n,data", CASES, ids=[c[0] for c in CASES])
def test_every_split_point_of_three_frames_decodes_the_same(name, frame, wire, n, data):
    stream = data * 3
    want = [expected_frame(frame)] * 3
    for a in range(len(stream) + 1):
        for b in (a, min(len(stream), a + 1), min(len(stream), a + len(data) // 2 + 1)):
            dec = decoder_for(frame, wire, n)
            got = []
            for chunk in (stream[:a], stream[a:b], stream[b:]):
                dec.feed(chunk) if chunk else None
                got += drain(dec)[0]
            assert got == want, (a, b)


def test_one_byte_at_a_time_and_all_at_once_agree():
    frames = [StateFrame(np.array(Q6) * k, np.array(T6) * -k) for k in range(1, 50)]
    stream = b"".join(encode(f) for f in frames)
    one = Decoder(FrameKind.STATE, 6)
    got_one = []
    for i in range(len(stream)):
        one.feed(stream[i:i + 1])
        got_one += drain(one)[0]
    whole = Decoder(FrameKind.STATE, 6)
    whole.feed(stream)
    got_whole, end = drain(whole)
    assert got_one == got_whole == [expected_frame(f) for f in frames]
    assert end is NEED_DATA


def test_next_batch_returns_every_complete_frame_as_rows():
    stream = encode(StateFrame(Q6, T6)) * 5 + b"\x00" * 7
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(stream)
    rows = dec.next_batch()
    assert rows.shape == (5, 12)
    np.testing.assert_array_equal(rows[3], f32(Q6 + T6))
    assert dec.pending_bytes == 7


def test_partial_frame_at_eof_is_reported_with_counts():
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(encode(StateFrame(Q6, T6)) + b"\x00" * 20)
    dec.feed(b"")
    assert isinstance(dec.next_frame(), StateFrame)
    with pytest.raises(RemoteProtocolError, match="stream ended inside a state frame: 20 of 48 bytes") as ei:
        dec.next_frame()
    assert ei.value.code == E.TRUNCATED


def test_partial_framed_frame_at_eof_counts_the_whole_frame():
    data = encode(CommandFrame([0.5] * 6), "framed")
    dec = Decoder(FrameKind.COMMAND, 6, "framed")
    dec.feed(data[:30])
    dec.feed(b"")
    with pytest.raises(RemoteProtocolError, match="30 of 52 bytes"):
        dec.next_frame()


def test_feed_after_eof_is_a_local_error():
    dec = Decoder(FrameKind.COMMAND, 6)
    dec.feed(b"")
    with pytest.raises(LocalProtocolError, match="after end of stream"):
        dec.feed(b"\x00")


def test_non_finite_value_names_field_and_index():
    data = struct.pack("<12f", *Q6, 1.0, 2.0, float("nan"), 4.0, 5.0, 6.0)
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(data)
    with pytest.raises(RemoteProtocolError, match=r"state frame 0: tau_nm\[2\] is nan") as ei:
        dec.next_frame()
    assert ei.value.code == E.NON_FINITE


def test_good_frames_before_a_bad_one_are_delivered_first():
    good = encode(CommandFrame([0.5] * 6))
    bad = struct.pack("<6f", 0.5, 0.5, float("inf"), 0.5, 0.5, 0.5)
    dec = Decoder(FrameKind.COMMAND, 6)
    dec.feed(good * 2 + bad + good)
    assert len([dec.next_frame(), dec.next_frame()]) == 2
    with pytest.raises(RemoteProtocolError, match=r"command frame 2: duty\[2\] is inf"):
        dec.next_frame()
    # the decoder stays in the error state
    with pytest.raises(RemoteProtocolError, match=r"duty\[2\] is inf"):
        dec.next_frame()


@pytest.mark.parametrize("kind,values", [
    (FrameKind.STATE, Q6 + T6),
    (FrameKind.STATE, [0.0, 0.7853982, -1.5707964, 0.0, 0.0, 0.0, 0.0, 31.6, 6.04, 0.0, 0.028, 0.0]),
    (FrameKind.COMMAND, [0.5, -0.25, 0.0, 1.0, -1.0, 0.125]),
    (FrameKind.COMMAND, [0.0, 0.0, 0.0, 0.0, 0.0, 0.5]),
])
def test_big_endian_peer_is_diagnosed(kind, values):
    data = struct.pack(f">{len(values)}f", *values)
    dec = Decoder(kind, 6)
    dec.feed(data)
    with pytest.raises(RemoteProtocolError, match="peer seems to send big-endian") as ei:
        dec.next_frame()
    assert ei.value.code == E.BYTE_ORDER


def test_implausible_value_names_the_limit():
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(struct.pack("<12f", 0.1, 5000.0, 0.1, 0.1, 0.1, 0.1, *T6))
    with pytest.raises(RemoteProtocolError, match=r"q_rad\[1\] = 5000 is implausible \(\|x\| <= 1000 expected\)"):
        dec.next_frame()


def test_denormals_alone_are_legal_numbers():
    values = [1e-40, 0.2, 0.3, 0.4, 0.5, 0.6] + T6
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(struct.pack("<12f", *values))
    frame = dec.next_frame()
    assert frame.q_rad[0] == pytest.approx(1e-40, rel=1e-3)


# ---------------------------------------------------------------- framed wire
def test_crc_mismatch_is_detected():
    data = bytearray(encode(StateFrame(Q6, T6, seq=9), "framed"))
    data[30] ^= 0x10
    dec = Decoder(FrameKind.STATE, 6, "framed")
    dec.feed(bytes(data))
    with pytest.raises(RemoteProtocolError, match="CRC mismatch in state frame seq 9") as ei:
        dec.next_frame()
    assert ei.value.code == E.CRC


def test_raw_peer_on_framed_decoder_says_which_wire():
    dec = Decoder(FrameKind.COMMAND, 6, "framed")
    dec.feed(encode(CommandFrame([0.5] * 6)))
    with pytest.raises(RemoteProtocolError, match="is the peer configured for --wire framed") as ei:
        dec.next_frame()
    assert ei.value.code == E.BAD_MAGIC


def test_word_swapped_framed_stream_is_a_byte_order_error():
    data = encode(StateFrame(Q6, T6), "framed")
    swapped = b"".join(data[i:i + 4][::-1] for i in range(0, len(data), 4))
    dec = Decoder(FrameKind.STATE, 6, "framed")
    dec.feed(swapped)
    with pytest.raises(RemoteProtocolError, match="peer byte order") as ei:
        dec.next_frame()
    assert ei.value.code == E.BYTE_ORDER


def test_wrong_joint_count_in_framed_header_names_both():
    data = encode(StateFrame(Q6[:5], T6[:5]), "framed")
    dec = Decoder(FrameKind.STATE, 6, "framed")
    dec.feed(data)
    with pytest.raises(RemoteProtocolError,
                       match=r"payload has 40 bytes, expected 48 .*n = 6.*configured for 5 joints"):
        dec.next_frame()


def test_unknown_version_and_kind():
    dec = Decoder(FrameKind.STATE, 6, "framed")
    dec.feed(b"HL" + struct.pack("<BBHHIId", 3, 2, 48, 0, 0, 0, 0.0))
    with pytest.raises(RemoteProtocolError, match="version 3, this program speaks 2"):
        dec.next_frame()
    dec = Decoder(FrameKind.COMMAND, 6, "framed")
    dec.feed(framed(2, struct.pack("<12f", *Q6, *T6)))
    with pytest.raises(RemoteProtocolError, match=r"kind byte 2 is not valid on this stream \(expected one of command, hello\)"):
        dec.next_frame()


def test_oversized_refuse_frame_is_rejected_before_buffering():
    dec = Decoder(FrameKind.STATE, 6, "framed")
    dec.feed(b"HL" + struct.pack("<BBHHIId", 2, 4, 60000, 0, 0, 0, 0.0))
    with pytest.raises(RemoteProtocolError, match="exceeds the 1024-byte limit"):
        dec.next_frame()


def test_decoder_rejects_bad_arguments():
    with pytest.raises(LocalProtocolError, match="reads STATE or COMMAND"):
        Decoder(FrameKind.HELLO, 6)
    with pytest.raises(LocalProtocolError, match=r"joint count in \[1, 255\], got 0"):
        Decoder(FrameKind.STATE, 0)


@pytest.mark.parametrize("wire", ["raw", "framed"])
def test_a_non_finite_frame_can_be_skipped_and_the_stream_goes_on(wire):
    good = encode(CommandFrame([0.5] * 6), wire)
    bad = CommandFrame._trusted(np.array([0.5, 0.5, float("nan"), 0.5, 0.5, 0.5]))
    if wire == "raw":
        bad_bytes = struct.pack("<6f", *bad.duty)
    else:
        bad_bytes = framed(3, struct.pack("<6f", *bad.duty), seq=1)
    dec = Decoder(FrameKind.COMMAND, 6, wire)
    dec.feed(good + bad_bytes + good)
    assert isinstance(dec.next_frame(), CommandFrame)
    with pytest.raises(RemoteProtocolError, match=r"duty\[2\] is nan"):
        dec.next_frame()
    assert dec.skip_bad_frame()
    assert dec.next_frame() == expected_frame(CommandFrame([0.5] * 6))
    assert dec.next_frame() is NEED_DATA


def test_other_errors_cannot_be_skipped():
    dec = Decoder(FrameKind.STATE, 6)
    dec.feed(struct.pack(">12f", *Q6, *T6))
    with pytest.raises(RemoteProtocolError):
        dec.next_frame()
    assert not dec.skip_bad_frame()
    with pytest.raises(RemoteProtocolError, match="big-endian"):
        dec.next_frame()
