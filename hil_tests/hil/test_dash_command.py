"""``hil dash`` as a program: serves the page for a running controller (a real admin
endpoint here), prints its address, stops on Ctrl-C; a taken port is one line."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import urllib.request

from hil_tests.controller_target.test_admin import TOKEN, Rig
from hil_tests.programs import REPO


def test_hil_dash_serves_a_running_controller_until_ctrl_c(tmp_path):
    rig = Rig()
    token = tmp_path / "admin.token"
    token.write_text(TOKEN + "\n")
    token.chmod(0o600)
    p = subprocess.Popen([sys.executable, "-m", "hil", "dash", "--admin",
                          f"127.0.0.1:{rig.admin.bound_port}", "--port", "0", "--token-file",
                          str(token)], cwd=REPO, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        m = re.match(r"hil dash: dash: (http://127\.0\.0\.1:(\d+)/) \(gains, state, e-stop and "
                     rf"live plots of the controller at 127\.0\.0\.1:{rig.admin.bound_port}\)", line)
        assert m, line
        html = urllib.request.urlopen(m.group(1), timeout=10).read().decode()
        csrf = re.search(r'name="dash-csrf" content="([^"]+)"', html).group(1)
        req = urllib.request.Request(m.group(1) + "api/set", data=b'{"kd": {"3": 9.5}}',
                                     headers={"Content-Type": "application/json",
                                              "X-Dash-Token": csrf,
                                              "Origin": f"http://localhost:{m.group(2)}"})
        reply = json.loads(urllib.request.urlopen(req, timeout=10).read())
        assert reply["ok"] and rig.fw.kd[2] == 9.5
    finally:
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        rig.close()
    assert p.returncode == 0 and "stopped serving (the session goes on)" in err, err


def test_a_taken_port_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "hil", "dash", "--port", str(port)], cwd=REPO,
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.startswith(f"hil dash: error: cannot serve the dash page on 127.0.0.1:{port}")


def test_without_a_token_file_hil_dash_says_changes_will_be_refused(tmp_path, free_port):
    missing = tmp_path / "none.token"
    p = subprocess.Popen([sys.executable, "-m", "hil", "dash", "--admin", f"127.0.0.1:{free_port}",
                          "--port", "0", "--token-file", str(missing)], cwd=REPO,
                         stderr=subprocess.PIPE, text=True)
    try:
        first = p.stderr.readline()
        second = p.stderr.readline()
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=30)
    assert first.startswith(f"hil dash: warning: no token file at {missing}") and \
        "changes will be refused" in first, first
    assert second.startswith("hil dash: dash: http://127.0.0.1:"), second
