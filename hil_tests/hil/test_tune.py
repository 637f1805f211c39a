"""``hil tune`` / ``hil estop`` against a live session: the token is found, or its absence
is one clear line; an e-stop needs no token."""

import json
import signal
import subprocess
import sys
import time

from hil_tests.programs import REPO


def hil(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def test_tune_uses_the_session_token_and_estop_needs_none(tmp_path, free_port):
    p = subprocess.Popen([sys.executable, "-m", "hil", "up", "--mode", "lockstep", "--port", "0",
                          "--admin-port", str(free_port), "--duration", "3000", "--workdir",
                          str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    admin = f"127.0.0.1:{free_port}"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            r = hil("tune", "--show", "--json", "--admin", admin)
            if r.returncode == 0 and json.loads(r.stdout)["state"] == "RUNNING":
                break
            time.sleep(0.2)
        r = hil("tune", "--kp", "2=120", "--admin", admin)
        assert r.returncode == 0, r.stderr
        assert "-> [100.0, 120.0" in r.stdout
        # the session directory alone (hil up --workdir): address and token from its log
        r = hil("tune", "--kp", "2=125", "--session", str(tmp_path))
        assert r.returncode == 0 and "-> [100.0, 125.0" in r.stdout, r.stderr
        r = hil("tune", "--show", "--session", str(tmp_path / "nope"))
        assert r.returncode == 2 and "cannot read" in r.stderr and "Traceback" not in r.stderr
        missing = tmp_path / "no.token"
        r = hil("tune", "--kp", "2=130", "--admin", admin, "--token-file", str(missing))
        assert r.returncode == 1 and "Traceback" not in r.stderr
        assert f"no token file at {missing}" in r.stderr, r.stderr
        wrong = tmp_path / "wrong.token"
        wrong.write_text("not-the-token\n")
        wrong.chmod(0o600)
        r = hil("start", "--admin", admin, "--token-file", str(wrong))
        assert r.returncode == 1 and "wrong session token" in r.stderr, r.stderr
        r = hil("estop", "--admin", admin, "--token-file", str(missing))
        assert r.returncode == 0 and ("ESTOP" in r.stdout or "SAFE_STOP" in r.stdout), r.stderr
    finally:
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    assert f"session ready: admin {admin}; changes need the token in" in err
