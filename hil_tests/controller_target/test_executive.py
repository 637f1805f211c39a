"""The executive's connect path as a real process: the first connection (lockstep and
realtime) retries name resolution and refused connections for the whole
``link.connect_timeout_s``, as a container started before its plant needs."""

import time

import pytest

from hil_tests.programs import plant, program


@pytest.mark.parametrize("mode", ["realtime", "lockstep"])
def test_a_name_that_does_not_resolve_is_retried_for_the_whole_timeout(mode):
    t0 = time.monotonic()
    c = program("controller_target", "--connect", "plant.invalid:50001", "--admin-port", "0",
                "--mode", mode, "--connect-timeout", "1.5")
    assert c.wait(30) == 1
    assert time.monotonic() - t0 >= 1.0   # not 0.2 s (backoff stops before the deadline)
    assert "cannot reach the plant at plant.invalid:50001" in c.stderr
    assert "(looking up 'plant.invalid') (tried for 1.5 s)" in c.stderr, c.stderr
    assert "Traceback" not in c.stderr


def test_a_realtime_controller_started_before_its_plant_connects(free_port):
    c = program("controller_target", "--connect", f"127.0.0.1:{free_port}", "--admin-port", "0",
                "--mode", "realtime", "--duration", "1", "--connect-timeout", "10")
    try:
        time.sleep(1.0)
        assert c.proc.poll() is None, c.stderr   # still trying (it gave up after 0.2 s)
        with plant("--mode", "realtime", "--port", str(free_port)) as p:
            assert c.wait(30) == 0, c.stderr
            p.stop()
    finally:
        c.kill()
    assert f"connected to the plant at 127.0.0.1:{free_port}" in c.stderr, c.stderr
