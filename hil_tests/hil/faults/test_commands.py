"""``hil fault`` through ``hil.cli.main`` against a running ``hil proxy`` (a child process),
and the address helpers of ``hil proxy``."""

from __future__ import annotations

import re
import time

import pytest

from hil.cli import main
from hil.errors import UserError
from hil.faults.addresses import exposure_warning, format_address, parse_address
from hil.faults.process import ProxyProcess

from hil_tests.hil.faults.conftest import EchoServer, connect, recv_exactly

pytestmark = pytest.mark.timeout(30)


@pytest.fixture(scope="module")
def running():
    echo = EchoServer()
    with ProxyProcess(upstream=echo.address) as proxy:
        yield proxy
    echo.close()


@pytest.fixture
def ctl(running):
    running.clear_faults()
    yield ["--control", format_address(running.control)]
    running.clear_faults()


def rtt(addr) -> float:
    with connect(addr) as s:
        s.sendall(bytes(48))
        recv_exactly(s, 48)                # connected and warm
        t0 = time.perf_counter()
        s.sendall(bytes(48))
        recv_exactly(s, 48)
        return time.perf_counter() - t0


def test_the_issue_example_changes_a_live_stream(running, ctl, capsys):
    assert rtt(running.listen) < 0.015
    assert main(["fault", "add", "latency", "--ms", "20", "--stream", "downstream", *ctl]) == 0
    out = capsys.readouterr().out
    assert out == (f"added latency_downstream: latency downstream ms=20 jitter_ms=0, toxicity 1, "
                   f"from now until removed (proxy {ctl[1]})\n")
    assert 0.02 <= rtt(running.listen) < 0.2
    assert main(["fault", "update", "latency_downstream", "--ms", "40", *ctl]) == 0
    assert "updated latency_downstream: latency downstream ms=40" in capsys.readouterr().out
    assert rtt(running.listen) >= 0.04
    assert main(["fault", "remove", "latency_downstream", *ctl]) == 0
    assert capsys.readouterr().out.startswith("removed latency_downstream: latency downstream ms=40")
    assert rtt(running.listen) < 0.015


def test_add_with_window_and_toxicity_list_and_clear(ctl, capsys):
    assert main(["fault", "add", "stall", "--stream", "upstream", "--ms", "100", "--close",
                 "--start", "2", "--duration", "0.5", "--toxicity", "0.5", "--name", "s", *ctl]) == 0
    assert main(["fault", "add", "drop", "--every", "10", *ctl]) == 0
    capsys.readouterr()
    assert main(["fault", "list", *ctl]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("s: stall upstream ms=100 close=true, toxicity 0.5, from +2 s for "
                               "0.5 s; pending, added at +")
    assert lines[1].startswith("drop_downstream: drop downstream every=10, toxicity 1, from now "
                               "until removed; active")
    assert main(["fault", "list", "--json", *ctl]) == 0
    assert '"name": "drop_downstream"' in capsys.readouterr().out
    assert main(["fault", "clear", *ctl]) == 0
    assert capsys.readouterr().out.startswith("removed 2 fault(s): s, drop_downstream (proxy ")
    assert main(["fault", "list", *ctl]) == 0
    assert capsys.readouterr().out.startswith("no faults (proxy ")
    assert main(["fault", "stats", *ctl]) == 0
    assert '"upstream_failures": 0' in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["add", "slicer", "--ms", "5"], "--ms does not apply to slicer; slicer accepts --size, "
                                     "--size-variation, --delay-ms"),
    (["add", "latency", "--ms", "-1"], "latency attribute ms = '-1' is out of range: expected a "
                                       "number in [0, 60000] ms"),
    (["add", "latency"], "latency needs attribute ms (delay: a number in [0, 60000] ms)"),
    (["add", "blackhole", "--toxicity", "2"], "toxicity = 2.0 is out of range"),
    (["remove", "nope"], "the proxy refused DELETE /faults/nope (404): no fault named 'nope'; the "
                         "faults are: none"),
    (["update", "nope"], "nothing to change: give attribute flags"),
])
def test_refusals_are_one_line_and_non_zero(ctl, capsys, argv, message):
    assert main(["fault", *argv, *ctl]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("hil fault: error: ") and message in err


def test_update_flags_are_sent_as_the_fault_types_json_types(ctl, capsys):
    """The flags are text; the API takes only JSON numbers and booleans: the client converts
    them by the type of the fault it updates, and a bad value is one line."""
    assert main(["fault", "add", "stall", "--ms", "5", *ctl]) == 0
    assert main(["fault", "update", "stall_downstream", "--ms", "7.5", "--close", *ctl]) == 0
    assert "updated stall_downstream: stall downstream ms=7.5 close=true" in capsys.readouterr().out
    assert main(["fault", "update", "stall_downstream", "--ms", "soon", *ctl]) == 2
    err = capsys.readouterr().err
    assert err == ("hil fault: error: stall attribute ms = 'soon' is not a number: expected a "
                   "number in [0, 60000] ms\n")
    assert main(["fault", "update", "stall_downstream", "--size", "3", *ctl]) == 2
    assert "stall has no attribute 'size'; accepted: ms, close" in capsys.readouterr().err


def test_a_second_fault_of_the_same_name_is_refused(ctl, capsys):
    assert main(["fault", "add", "blackhole", *ctl]) == 0
    assert main(["fault", "add", "blackhole", *ctl]) == 2
    assert "(409): a fault named 'blackhole_downstream' exists already" in capsys.readouterr().err


def test_nothing_listening_is_exit_1_with_what_to_do(free_port, capsys):
    assert main(["fault", "list", "--control", f"127.0.0.1:{free_port}"]) == 1
    err = capsys.readouterr().err
    assert err == (f"hil fault: error: nothing listens on 127.0.0.1:{free_port} (connection "
                   "refused): is `hil proxy` running? start it, or pass --control HOST:PORT\n")


def test_types_need_no_proxy(capsys):
    assert main(["fault", "types"]) == 0
    out = capsys.readouterr().out
    for name in ("latency", "bandwidth", "stall", "blackhole", "reset_peer", "slicer",
                 "limit_data", "slow_close", "corrupt", "byte_swap", "duplicate", "drop"):
        assert re.search(rf"^{name}: ", out, re.M)
    assert re.search(r"^  --jitter-ms +half-width of the uniform jitter: a number in "
                     r"\[0, 60000\] ms, default 0$", out, re.M)


def test_bad_proxy_flags_fail_before_listening(capsys):
    assert main(["proxy", "--fault", "latency:sideways,ms=1"]) == 2
    assert "--fault 'latency:sideways,ms=1': stream 'sideways' is not a stream" in capsys.readouterr().err
    assert main(["proxy", "--listen", "nowhere"]) == 2
    assert "--listen 'nowhere' is not an address: expected HOST:PORT" in capsys.readouterr().err
    assert main(["proxy", "--seed", "-3"]) == 2
    assert "seed = -3: expected an integer >= 0" in capsys.readouterr().err


def test_addresses():
    assert parse_address("127.0.0.1:8474", "--control") == ("127.0.0.1", 8474)
    assert parse_address("[::1]:0", "--listen") == ("::1", 0)
    assert parse_address("50011", "--listen") == ("127.0.0.1", 50011)
    with pytest.raises(UserError, match=r"--upstream 'plant:http' is not an address"):
        parse_address("plant:http", "--upstream")
    with pytest.raises(UserError, match=r"is not an address"):
        parse_address("127.0.0.1:70000", "--listen")
    assert format_address(("::1", 5)) == "[::1]:5" and format_address(("127.0.0.1", 5)) == "127.0.0.1:5"
    assert exposure_warning("data", "127.0.0.1") is None and exposure_warning("data", "::1") is None
    assert exposure_warning("control", "localhost") is None
    assert "0.0.0.0: other machines can reach it and drive the plant" in exposure_warning("data", "0.0.0.0")
    assert "and change the faults" in exposure_warning("control", "192.168.1.4")
