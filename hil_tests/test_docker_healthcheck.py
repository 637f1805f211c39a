"""docker/healthcheck.py (the compose services' health checks) against real loopback
sockets: a listening port is seen without connecting to it, the controller check asks the
admin endpoint for its read-only status."""

import importlib.util
import json
import socket
import threading

import pytest

from hil_tests.programs import REPO


@pytest.fixture(scope="module")
def hc():
    spec = importlib.util.spec_from_file_location("healthcheck", REPO / "docker" / "healthcheck.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_listening_port_is_seen_without_a_connection(hc):
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(0.2)
    port = srv.getsockname()[1]
    try:
        assert hc.main(["listening", str(port)]) == 0
        with pytest.raises(socket.timeout):
            srv.accept()                      # nobody connected to find out
    finally:
        srv.close()
    assert hc.main(["listening", str(port)]) == 1


def test_the_admin_check_sends_status_and_needs_ok(hc, capsys):
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    seen = []

    def serve(replies):
        for reply in replies:
            conn, _ = srv.accept()
            with conn:
                seen.append(json.loads(conn.makefile().readline()))
                conn.sendall(json.dumps(reply).encode() + b"\n")

    t = threading.Thread(target=serve, args=([{"ok": True, "state": "RUNNING"},
                                              {"ok": False, "error": "busy"}],), daemon=True)
    t.start()
    assert hc.main(["admin", f"127.0.0.1:{port}"]) == 0
    assert hc.main(["admin", f"127.0.0.1:{port}"]) == 1
    t.join(5)
    srv.close()
    assert seen == [{"cmd": "status"}, {"cmd": "status"}]
    out, err = capsys.readouterr()
    assert out == "controller RUNNING\n" and err.startswith("unhealthy: admin 127.0.0.1:")
    assert hc.main(["admin", f"127.0.0.1:{port}"]) == 1   # nothing listens: unhealthy, one line
    assert capsys.readouterr().err.count("\n") == 1
