"""The network-fault suite: one test per row of the matrix (docs/faults.md), each driving
plant_server, the fault proxy and controller_target as real processes on loopback and
asserting the expected outcome and its timing figure."""

import pytest

from hil.faults.rows import ROWS
from hil.faults.run import run_rows


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """Rows share a baseline run; each test asks for its row (run once, on first use)."""
    cache: dict = {}
    workdir = tmp_path_factory.mktemp("matrix")

    def get(name):
        if name not in cache:
            cache[name] = run_rows([name], workdir)[0]
        return cache[name]
    return get


def check(results, name):
    r = results(name)
    assert r.passed, f"{name}: {r.outcome}"
    return r


def test_every_row_has_a_test():
    tested = {n[len("test_"):] for n in globals() if n.startswith("test_") and n != "test_every_row_has_a_test"}
    assert set(ROWS) <= tested, set(ROWS) - tested


def test_latency(results):
    r = check(results, "latency")
    f = r.figures
    assert f["delay_estop"] or f["rmse_delay_rad"] > 2 * f["rmse_no_delay_rad"]
    assert f["rmse_delay_smith_rad"] < 1.5 * f["rmse_no_delay_rad"]


def test_stall_downstream(results):
    r = check(results, "stall_downstream")
    assert r.detection_ms <= 6.0 + 1e-6  # stale_ticks = 5 at 1 kHz: the 6th tick without a frame


def test_blackhole_downstream(results):
    assert check(results, "blackhole_downstream").detection_ms <= 6.0 + 1e-6


def test_stall_upstream(results):
    r = check(results, "stall_upstream")
    assert r.figures["watchdog_trips"] >= 1


def test_blackhole_upstream(results):
    assert check(results, "blackhole_upstream").figures["watchdog_trips"] >= 1


def test_reset_peer(results):
    assert check(results, "reset_peer").recovery_ms < 5000


def test_slicer(results):
    check(results, "slicer")


def test_byte_swap_downstream(results):
    r = check(results, "byte_swap_downstream")
    assert r.figures["plant_commands"] == 0
    # caught before INIT_CHECK's 3 valid frames could have let it command anything
    assert 1 <= r.figures["frames_to_detect"] <= 3


def test_byte_swap_upstream(results):
    r = check(results, "byte_swap_upstream")
    # the zero duties of INIT_CHECK read the same in either byte order and are accepted;
    # the first command that differs is the one caught
    assert r.figures["frames_to_detect"] >= 1


def test_corrupt(results):
    r = check(results, "corrupt")
    assert r.figures["framed"]["corrupted_frames"] >= 10_000
    assert r.figures["framed"]["caught_fraction"] == 1.0
    assert 0.0 < r.figures["raw"]["caught_fraction"] < 1.0


def test_bandwidth(results):
    assert check(results, "bandwidth").detection_ms <= 6.0 + 1e-6


def test_duplicate_downstream(results):
    assert check(results, "duplicate_downstream").figures["states_duplicated"] > 0


def test_duplicate_upstream(results):
    assert check(results, "duplicate_upstream").figures["commands_duplicated"] > 0


def test_drop_downstream(results):
    assert check(results, "drop_downstream").figures["states_missing"] >= 3


def test_limit_data(results):
    check(results, "limit_data")


def test_slow_close(results):
    check(results, "slow_close")


def test_intruders(results):
    assert check(results, "intruders").figures["refused"] >= 2


def test_a_foreign_controller_is_judged_from_the_plant_side(tmp_path):
    """--controller-cmd: a plain-socket controller; plant-side rows are judged, the others
    are listed as not judged."""
    import sys
    from hil_tests.programs import REPO
    cmd = f"{sys.executable} {REPO / 'hil_tests' / 'network' / 'foreign_controller.py'} {{host}} {{port}}"
    rows = run_rows(["stall_upstream", "byte_swap_upstream", "reset_peer", "intruders",
                     "stall_downstream"], tmp_path, controller_cmd=cmd)
    by = {r.row: r for r in rows}
    for name in ("stall_upstream", "byte_swap_upstream", "reset_peer", "intruders"):
        assert by[name].passed, f"{name}: {by[name].outcome}"
    assert by["stall_downstream"].verdict == "skip" and not by["stall_downstream"].passed
    assert "not judged" in by["stall_downstream"].outcome


def test_a_bad_controller_command_is_one_clear_error(tmp_path):
    import subprocess
    import sys
    from hil_tests.programs import REPO
    r = subprocess.run([sys.executable, "-m", "hil", "faults", "matrix", "--only", "stall_upstream",
                        "--controller-cmd", "my_ctrl --connect {hots}:{port}"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "{host}" in r.stderr and "'hots'" in r.stderr, r.stderr
