"""docker/smoke.sh on a real Docker engine: build, start the stack, RUNNING, frames, hil
tune --show from the host, the viewer's HTTP port, tear down (docs/containers.md).

Marked ``docker``: not in the default run (pyproject's addopts deselect it; it takes
minutes). ``pytest -m docker`` runs it when an engine answers and skips it, with the
reason, when none does. HIL_SMOKE_ARGS passes flags to the script, e.g. ``--local-base``
on a machine that reaches no image registry."""

import os
import shlex
import shutil
import subprocess

import pytest

from hil_tests.programs import REPO

pytestmark = pytest.mark.docker


def no_engine_reason() -> str | None:
    if shutil.which("docker") is None:
        return "no docker command on PATH (apt-get install docker.io docker-compose)"
    try:
        r = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"],
                           capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        return "docker info did not answer within 30 s"
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["?"])[-1]
        return f"no Docker engine answers (docker info: {last})"
    v2 = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
    if v2.returncode != 0 and shutil.which("docker-compose") is None:
        return "neither docker compose (v2) nor docker-compose (v1) is installed"
    return None


@pytest.mark.timeout(3600)
def test_the_smoke_script_passes_on_a_real_engine():
    reason = no_engine_reason()
    if reason:
        pytest.skip(reason)
    args = shlex.split(os.environ.get("HIL_SMOKE_ARGS", ""))
    r = subprocess.run(["bash", str(REPO / "docker" / "smoke.sh"), *args], cwd=REPO,
                       capture_output=True, text=True, timeout=3500)
    tail = "\n".join((r.stdout + r.stderr).splitlines()[-40:])
    assert r.returncode == 0, tail
    assert "smoke: PASS" in r.stderr, tail
    print("\n".join(ln for ln in r.stderr.splitlines() if ln.startswith("smoke: ")))  # -rP shows it
