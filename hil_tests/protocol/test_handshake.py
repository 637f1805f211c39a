import pytest

from protocol import HelloFrame, LocalProtocolError, RemoteProtocolError, check_hello
from protocol import errors as E


def test_matching_hellos_pass():
    check_hello(HelloFrame(6, 0.001, "lockstep", 2), HelloFrame(6, 0.001, "lockstep", 1))


def test_mismatch_names_both_values():
    with pytest.raises(RemoteProtocolError) as ei:
        check_hello(HelloFrame(6, 0.001, "lockstep", 2), HelloFrame(7, 0.01, "realtime", 1))
    msg = str(ei.value)
    assert ei.value.code == E.MISMATCH
    assert "peer n = 7, this side n = 6" in msg
    assert "peer 10 ms, this side 1 ms" in msg
    assert "mode: peer realtime, this side lockstep" in msg


def test_two_controllers_are_a_mismatch():
    with pytest.raises(RemoteProtocolError, match="both sides are controllers"):
        check_hello(HelloFrame(6, 0.001, "lockstep", 2), HelloFrame(6, 0.001, "lockstep", 2))


@pytest.mark.parametrize("args,match", [
    ((0, 0.001, "lockstep", 1), r"joint count in \[1, 255\], got 0"),
    ((6, -1, "lockstep", 1), "positive number of seconds"),
    ((6, 0.001, "fast", 1), "unknown mode 'fast'"),
    ((6, 0.001, "lockstep", 9), "role must be 1"),
])
def test_hello_validates(args, match):
    with pytest.raises(LocalProtocolError, match=match):
        HelloFrame(*args)
