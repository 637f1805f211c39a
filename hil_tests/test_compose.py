"""docker-compose.yml, checked without a Docker engine (this machine has none): services,
commands that exist as entry points, published ports bound to 127.0.0.1, one shared config."""

import re
import subprocess
import sys

import pytest

from protocol import config as C
from hil_tests.programs import REPO


def parse_compose(text):
    """A minimal reader for the subset of YAML the compose file uses (no PyYAML here)."""
    services, current, key = {}, None, None
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        indent = len(line) - len(line.lstrip())
        body = line.strip()
        if indent == 2 and body.endswith(":"):
            current = services.setdefault(body[:-1], {"command": "", "ports": [], "volumes": []})
        elif indent == 4 and current is not None:
            key, _, rest = body.partition(":")
            if key == "command":
                current["command"] = rest.strip()
            key = key if key in ("ports", "volumes", "depends_on") else ("command" if key == "command" else None)
        elif indent >= 6 and current is not None:
            if key == "command":
                current["command"] += " " + body
            elif key in ("ports", "volumes") and body.startswith("- "):
                current[key].append(body[2:].strip().strip('"'))
    for s in services.values():
        s["argv"] = re.findall(r'"([^"]*)"', s["command"])
    return services


@pytest.fixture(scope="module")
def compose():
    text = (REPO / "docker-compose.yml").read_text()
    assert text.splitlines()[0].startswith("#")
    top = [l for l in text.splitlines() if l and not l.startswith((" ", "#"))]
    assert top == ["services:"]
    return parse_compose(text)


def test_services_are_plant_controller_viewer(compose):
    assert set(compose) == {"plant", "controller", "viewer"}


def test_published_ports_are_loopback_only(compose):
    for name, s in compose.items():
        for port in s["ports"]:
            assert port.startswith("127.0.0.1:"), (name, port)
    assert "127.0.0.1:50001:50001" in compose["plant"]["ports"]
    assert "127.0.0.1:50002:50002" in compose["controller"]["ports"]


def test_controller_connects_to_the_plant_service(compose):
    argv = compose["controller"]["argv"]
    assert argv[argv.index("--connect") + 1] == "plant:50001"


def test_both_programs_mount_and_read_the_same_config(compose):
    mounts = {n: s["volumes"] for n, s in compose.items() if n in ("plant", "controller")}
    assert mounts["plant"] == mounts["controller"]
    host_path, container_path = mounts["plant"][0].split(":")[:2]
    for name in ("plant", "controller"):
        argv = compose[name]["argv"]
        assert argv[argv.index("--config") + 1] == container_path
    C.load(REPO / host_path)  # the shared file is a valid session config


@pytest.mark.parametrize("service", ["plant", "controller", "viewer"])
def test_commands_are_real_entry_points_that_accept_their_flags(compose, service):
    argv = compose[service]["argv"]
    assert argv[:2] == ["python", "-m"]
    # --help parses every flag name the service uses: an unknown flag would fail here
    r = subprocess.run([sys.executable, "-m", argv[2], "--help"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for flag in (a for a in argv[3:] if a.startswith("--")):
        assert flag in r.stdout, f"{service}: {flag} is not a flag of python -m {argv[2]}"
