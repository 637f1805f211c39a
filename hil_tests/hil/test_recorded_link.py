"""``hil replay --check``'s recorded plant decodes the raw wire's state frames in batches:
the same frames as one by one, and a bad recorded frame fails at its own tick row with the
same error."""

import numpy as np
import pytest

from protocol import Decoder, FrameKind, RemoteProtocolError, StateFrame, encode

from hil.replay.recorded_link import RecordedLockstepLink


def link(frames, batch_rows=4):
    rows = len(frames)
    rx_at = {i: [b"junk that is not the last one", f] for i, f in enumerate(frames)}
    out = RecordedLockstepLink(None, 6, "raw", rows, rx_at, {}, {}, source="test",
                               on_divergence=None, stop=None)
    out.BATCH_ROWS = batch_rows
    return out


def one_by_one(frames):
    dec = Decoder(FrameKind.STATE, 6)
    out = []
    for f in frames:
        dec.feed(f)
        try:
            out.append(dec.next_frame())
        except RemoteProtocolError as exc:
            out.append(("error", exc.code, str(exc)))
            break
    return out


def replayed(frames, batch_rows=4):
    lk = link(frames, batch_rows)
    out = []
    for row in range(len(frames)):
        lk.row = row
        try:
            out.append(lk.recv_state(1.0))
        except RemoteProtocolError as exc:
            out.append(("error", exc.code, str(exc)))
            break
    return out


def states(k):
    rng = np.random.default_rng(3)
    return [encode(StateFrame(rng.uniform(-3, 3, 6), rng.uniform(-50, 50, 6) * (i % 3)))
            for i in range(k)]


@pytest.mark.parametrize("batch_rows", [1, 4, 100])
def test_batches_give_the_frames_of_one_by_one_decoding(batch_rows):
    frames = states(11)
    got = replayed(frames, batch_rows)
    assert got == one_by_one(frames)
    assert all(f.__class__ is StateFrame and not f.q_rad.flags.writeable for f in got)


@pytest.mark.parametrize("bad_row", [0, 3, 4, 9])
@pytest.mark.parametrize("bad", [np.float32(np.nan), np.float32(1e5)])
def test_a_bad_recorded_frame_fails_at_its_row_with_the_same_error(bad_row, bad):
    frames = states(11)
    values = np.frombuffer(frames[bad_row], "<f4").copy()
    values[2] = bad
    frames[bad_row] = values.tobytes()
    got = replayed(frames)
    assert got == one_by_one(frames)
    assert len(got) == bad_row + 1 and got[-1][0] == "error"
    assert f"state frame {bad_row}:" in got[-1][2]


def test_a_recorded_frame_of_another_size_is_decoded_row_by_row():
    frames = states(6)
    frames[2] = frames[2][:40]   # (the decoder waits for the rest: NEED_DATA at row 2, ...)
    assert replayed(frames) == one_by_one(frames)
