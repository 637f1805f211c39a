"""docker-compose.yml, Dockerfile and .dockerignore, checked without a Docker engine: what
the real-engine smoke test (hil_tests/test_docker_smoke.py, docker/smoke.sh) would find
late. The services and their images, health checks and start order, restart policies,
loopback-only ports, one shared config that feeds the viewer, build arguments, and
commands that exist as entry points with the flags they use."""

import re
import subprocess
import sys

import pytest
import yaml

import hil_config.schema as C
from hil_tests.programs import REPO


@pytest.fixture(scope="module")
def compose():
    doc = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    assert "version" not in doc  # the Compose Specification: read by v1 (>= 1.27) and v2
    return doc["services"]


def argv(service):
    return [str(a) for a in service["command"]]


def test_services_are_plant_controller_viewer(compose):
    assert set(compose) == {"plant", "controller", "viewer"}


def test_one_app_image_built_once_and_a_viewer_image_of_its_own(compose):
    assert compose["plant"]["image"] == compose["controller"]["image"] == "hil-workbench:app"
    assert "build" not in compose["controller"]   # the plant service builds it
    assert compose["plant"]["build"]["target"] == "app"
    assert compose["viewer"]["build"]["target"] == "viewer"
    assert compose["viewer"]["image"] != compose["plant"]["image"]
    stages = re.findall(r"^FROM \S+ AS (\w+)", (REPO / "Dockerfile").read_text(), re.M)
    assert {"app", "viewer"} <= set(stages)


def test_build_arguments_for_base_images_index_and_ca(compose):
    args = compose["plant"]["build"]["args"]
    assert set(args) == {"BASE_IMAGE", "VIEWER_BASE_IMAGE", "PIP_INDEX_URL",
                         "PIP_EXTRA_INDEX_URL", "EXTRA_CA_CERT"}
    assert args["BASE_IMAGE"] == "${HIL_BASE_IMAGE:-python:3.11-slim}"
    dockerfile = (REPO / "Dockerfile").read_text()
    for arg in args:
        assert re.search(rf"^ARG {arg}=", dockerfile, re.M), arg


def test_the_image_has_pinocchios_runtime_library_and_a_user(compose):
    dockerfile = (REPO / "Dockerfile").read_text()
    assert "libgomp1" in dockerfile                   # ImportError: libgomp.so.1 without it
    assert "useradd" in dockerfile
    for stage in ("build", "app", "viewer"):          # pip and the services run as hil
        body = re.search(rf"^FROM \S+ AS {stage}\n(.*?)(?=^FROM |\Z)", dockerfile, re.M | re.S)
        assert re.search(r"^USER hil$", body.group(1), re.M), stage


def test_dockerignore_keeps_git_and_venv_out_of_the_context():
    lines = (REPO / ".dockerignore").read_text().split("\n")
    assert "*" in lines                               # an allowlist
    allowed = {ln[1:].rstrip("/") for ln in lines if ln.startswith("!")}
    assert ".git" not in allowed and ".venv" not in allowed
    for line in re.findall(r"^COPY (.*)$", (REPO / "Dockerfile").read_text(), re.M):
        words = line.split()
        if any(w.startswith("--from=") for w in words):
            continue
        for src in [w for w in words if not w.startswith("--")][:-1]:
            src = src.rstrip("/")
            assert src == "." or src in allowed or src.split("/")[0] in allowed, \
                f"COPY {src}: not in the build context"


def test_health_checks_and_start_order(compose):
    assert compose["plant"]["healthcheck"]["test"] == ["CMD", "hil-healthcheck", "listening", "50001"]
    assert compose["controller"]["healthcheck"]["test"] == ["CMD", "hil-healthcheck", "admin",
                                                            "127.0.0.1:50002"]
    assert "9090" in " ".join(compose["viewer"]["healthcheck"]["test"])
    assert compose["controller"]["depends_on"] == {"plant": {"condition": "service_healthy"}}
    assert compose["plant"]["depends_on"] == {"viewer": {"condition": "service_healthy"}}


def test_restart_policies_suit_a_rig(compose):
    assert compose["plant"]["restart"] == compose["viewer"]["restart"] == "unless-stopped"
    assert compose["controller"]["restart"] == "on-failure"


def test_published_ports_are_loopback_only(compose):
    for name, s in compose.items():
        for port in s["ports"]:
            assert port.startswith("127.0.0.1:"), (name, port)
    assert "127.0.0.1:50001:50001" in compose["plant"]["ports"]
    assert "127.0.0.1:50002:50002" in compose["controller"]["ports"]
    assert {"127.0.0.1:9090:9090", "127.0.0.1:9876:9876"} == set(compose["viewer"]["ports"])


def test_controller_connects_to_the_plant_service(compose):
    a = argv(compose["controller"])
    assert a[a.index("--connect") + 1] == "plant:50001"


def test_both_programs_read_one_config_that_feeds_the_viewer_and_runs_until_stopped(compose):
    mounts = {n: compose[n]["volumes"] for n in ("plant", "controller")}
    assert mounts["plant"] == mounts["controller"]
    host_path, container_path = mounts["plant"][0].split(":")[:2]
    for name in ("plant", "controller"):
        a = argv(compose[name])
        assert a[a.index("--config") + 1] == container_path
    cfg = C.load(REPO / host_path)
    viewer_cmd = compose["viewer"].get("command") or []
    assert cfg.record.viewer == "rerun+http://viewer:9876/proxy" and "9876" not in viewer_cmd
    assert cfg.record.recording_id                 # one recording for both programs
    assert cfg.link.mode == "realtime" and cfg.scenario.duration_s > 3e7


@pytest.mark.parametrize("service", ["plant", "controller"])
def test_commands_are_real_entry_points_that_accept_their_flags(compose, service):
    a = argv(compose[service])
    assert a[:2] == ["python", "-m"]
    # --help parses every flag name the service uses: an unknown flag would fail here
    r = subprocess.run([sys.executable, "-m", a[2], "--help"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for flag in (x for x in a[3:] if x.startswith("--")):
        assert flag in r.stdout, f"{service}: {flag} is not a flag of python -m {a[2]}"


def test_viewer_image_runs_the_rerun_binary_with_flags_it_knows():
    dockerfile = (REPO / "Dockerfile").read_text()
    viewer = dockerfile[dockerfile.index("AS viewer"):]
    cmd = re.search(r"^CMD (\[.*\])$", viewer, re.M).group(1)
    flags = [f for f in yaml.safe_load(cmd) if f.startswith("--")]
    from hil_recording.viewer import rerun_binary
    r = subprocess.run([rerun_binary(), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for flag in flags:
        assert flag in r.stdout, f"the viewer image runs rerun {flag}, which it does not know"
