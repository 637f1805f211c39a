"""Encoder against the golden table, sizes, and local (misuse) errors."""

import struct

import numpy as np
import pytest

from protocol import (CommandFrame, FrameKind, HelloFrame, LocalProtocolError, StateFrame,
                      encode, frame_size)

from hil_tests.protocol.golden import CASES, Q6, T6


@pytest.mark.parametrize("name,frame,wire,n,expected", CASES, ids=[c[0] for c in CASES])
def test_encode_matches_golden_bytes(name, frame, wire, n, expected):
    assert encode(frame, wire) == expected


def test_issue_example_is_struct_pack_of_the_values():
    assert encode(StateFrame(Q6, T6)) == struct.pack("<12f", *Q6, *T6)


@pytest.mark.parametrize("n", [1, 6, 7])
def test_frame_sizes(n):
    assert frame_size(FrameKind.STATE, n) == 8 * n
    assert frame_size(FrameKind.COMMAND, n) == 4 * n
    assert frame_size(FrameKind.STATE, n, "framed") == 24 + 8 * n + 4
    assert frame_size(FrameKind.COMMAND, n, "framed") == 24 + 4 * n + 4


def test_denormals_are_flushed_to_zero_on_encode():
    assert encode(CommandFrame([1e-40, -1e-42])) == struct.pack("<2f", 0.0, 0.0)


def test_value_beyond_float32_is_a_local_error():
    with pytest.raises(LocalProtocolError, match=r"1e\+40 at index 1 does not fit in float32"):
        encode(CommandFrame([0.0, 1e40]))


def test_hello_cannot_go_on_the_raw_wire():
    with pytest.raises(LocalProtocolError, match="exist only on the framed wire"):
        encode(HelloFrame(6, 0.001, "lockstep", 1), "raw")


def test_unknown_wire_is_named():
    with pytest.raises(LocalProtocolError, match=r"unknown wire format 'udp'; expected one of 'raw', 'framed'"):
        encode(CommandFrame([0.0]), "udp")


@pytest.mark.parametrize("q,tau,match", [
    ([0.1, float("nan")], [0.0, 0.0], r"q_rad\[1\] is nan"),
    ([0.1, 0.2], [0.0, float("inf")], r"tau_nm\[1\] is inf"),
    ([[0.1, 0.2]], [0.0], r"q_rad must have shape \(n,\) with n >= 1, got \(1, 2\)"),
    ([], [], r"q_rad must have shape .* got \(0,\)"),
    ("abc", [0.0], "q_rad must be a sequence of numbers"),
])
def test_state_frame_validates_on_construction(q, tau, match):
    with pytest.raises(LocalProtocolError, match=match):
        StateFrame(q, tau)


def test_state_frame_tau_must_match_q():
    with pytest.raises(LocalProtocolError, match=r"tau_nm must have shape \(2,\), got \(3,\)"):
        StateFrame([0.0, 0.0], [1.0, 2.0, 3.0])


def test_frames_are_immutable_values():
    f = StateFrame(Q6, T6)
    with pytest.raises(AttributeError):
        f.seq = 3
    with pytest.raises(ValueError):
        f.q_rad[0] = 1.0
    assert f == StateFrame(np.array(Q6), T6)
    assert f != StateFrame(Q6, T6, seq=1)


def test_header_fields_are_range_checked():
    with pytest.raises(LocalProtocolError, match=r"seq must be an integer in \[0, 4294967296\), got -1"):
        CommandFrame([0.0], seq=-1)
    with pytest.raises(LocalProtocolError, match="sim_time_s must be finite"):
        CommandFrame([0.0], sim_time_s=float("inf"))
