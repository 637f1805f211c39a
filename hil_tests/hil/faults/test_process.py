"""``hil proxy`` as a child process: ready line, faults from the command line, signals."""

from __future__ import annotations

import signal

import pytest

from hil.errors import UserError
from hil.faults.process import ProxyProcess
from hil.faults.spec import FaultSpec

from hil_tests.hil.faults.conftest import connect, recv_exactly, recv_until_closed

pytestmark = pytest.mark.timeout(30)


def test_starts_with_faults_serves_and_stops_cleanly(echo):
    faults = (FaultSpec("limit_data", attributes={"bytes": 10}),
              "corrupt:upstream,probability=0,name=quiet")
    with ProxyProcess(upstream=echo.address, faults=faults, seed=3) as proxy:
        line = proxy.child.ready_line
        assert line.startswith(f"hil proxy ready: 127.0.0.1:{proxy.listen[1]} -> "
                               f"127.0.0.1:{echo.address[1]} control 127.0.0.1:{proxy.control[1]} "
                               "wire=raw n=6 state 48B command 24B seed=3 faults=2")
        assert proxy.listen[1] != 0 and proxy.control[1] != 0
        with connect(proxy.listen) as s:
            s.sendall(bytes(20))
            assert recv_until_closed(s) == bytes(10)
        assert [f["name"] for f in proxy.client.list()] == ["limit_data_downstream", "quiet"]
        assert proxy.stats()["faults"]["limit_data_downstream"] == {"closes": 1}
        proxy.remove_fault("limit_data_downstream")
        with connect(proxy.listen) as s:
            s.sendall(b"free")
            assert recv_exactly(s, 4) == b"free"
        code = proxy.stop()
    assert code == 0
    assert "SIGINT: shutting down" in proxy.stderr and "exit: 2 connection(s)" in proxy.stderr


def test_sigterm_closes_open_connections_and_exits_0(echo):
    proxy = ProxyProcess(upstream=echo.address, wire="framed")
    assert "wire=framed n=6 state 76B command 52B" in proxy.child.ready_line
    with connect(proxy.listen) as s:
        s.sendall(b"hi")
        assert recv_exactly(s, 2) == b"hi"
        proxy.child.signal(signal.SIGTERM)
        assert recv_until_closed(s) == b""
        assert proxy.child.proc.wait(10) == 0
    assert "closed: proxy shutting down (SIGTERM)" in proxy.stderr


def test_a_taken_port_is_a_clear_error(echo):
    with ProxyProcess(upstream=echo.address) as first:
        with pytest.raises(UserError, match=rf"cannot listen for controllers on 127.0.0.1:"
                                            rf"{first.listen[1]} \(Address already in use\): is "
                                            r"another proxy running\?"):
            ProxyProcess(upstream=echo.address, listen=first.listen)
