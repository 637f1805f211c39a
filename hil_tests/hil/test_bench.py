"""`hil bench --quick --json`: a smoke test of the benchmark harness (the shape of the JSON,
not the speed: speed is never asserted in tests)."""

import json
import subprocess
import sys

from hil.bench import BENCHMARKS, chain_urdf
from hil.commands.bench import summary_table
from hil_tests.programs import REPO


def test_quick_bench_runs_every_benchmark_and_prints_json():
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "--quick", "--json"], cwd=REPO,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert set(out) == {"machine", *BENCHMARKS}
    assert out["machine"]["cpus"] >= 1
    for name in ("codec", "inprocess", "lockstep_tcp"):
        figures = [v for v in out[name].values() if isinstance(v, dict)]
        assert figures and all({"median", "min", "max", "runs", "unit"} <= set(f) for f in figures)
    assert out["lockstep_tcp"]["raw_ratio_to_baseline"] > 0
    assert out["dynamics"]["robot_model"]["rne_us"] > 0
    assert out["plant"]["semi_implicit_euler_per_period_substeps_per_s"]["median"] > 0
    assert out["realtime"]["ticks"] > 0 and "p99" in out["realtime"]["release_lateness_us"]
    sizes = [r["joints"] for r in out["scaling"]["per_joint_count"]]
    assert sizes[0] == 6 and sizes == sorted(sizes)
    assert out["recording"]["bytes_per_sim_minute"] > 0
    assert out["proxy"]["added_us"]["p99"] is not None
    assert out["sweep"]["runs"] > 0
    # the table printed without --json: a headline figure for every benchmark
    table = summary_table(out, list(BENCHMARKS)).splitlines()
    assert len(table) == 3 + len(BENCHMARKS)
    assert all(not line.endswith("  -") for line in table), table
    # each benchmark says how long it took (the wall time is the benchmark's to report,
    # not this test's to judge: docs/benchmarks.md has the figure)
    assert all(out[name]["bench_wall_s"] > 0 for name in BENCHMARKS)


def test_without_json_it_prints_one_summary_line_per_benchmark():
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "--quick", "--only", "codec", "plant"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stdout.splitlines()
    assert len(lines) == 5 and "{" not in r.stdout, r.stdout        # no raw JSON
    assert lines[0].startswith("hil bench on ") and lines[1].startswith("benchmark")
    assert lines[2].startswith("codec ") and "raw_encode_state_us: " in lines[2] and " us per frame" in lines[2]
    assert lines[3].startswith("plant ") and lines[4].startswith("total ")


def test_bad_benchmark_name_is_a_usage_error():
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "--only", "nope"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "invalid choice: 'nope'" in r.stderr


def test_chain_urdf_loads_with_the_requested_joint_count(tmp_path):
    from robot_model import RobotModel
    p = tmp_path / "c.urdf"
    p.write_text(chain_urdf(12))
    assert RobotModel.from_urdf(p).n == 12


def test_the_kernels_benchmark_runs_and_splits_the_step_by_its_path():
    """python -m hil.bench.kernels (not in hil bench's table): it runs, says which path the
    plant's substep took, and its overhead is the step minus five substeps of that path."""
    import shutil
    from hil.bench.kernels import bench_kernels

    out = bench_kernels(quick=True)
    shim = shutil.which("g++") is not None
    assert out["path"] == ("one call" if shim else "bindings")   # numpy >= 1.24: its loops
    med = {k: v["median"] for k, v in out.items() if isinstance(v, dict)}
    assert all(v > 0 for v in med.values()), med
    sub = med["shim_aba_us"] if shim else (
        med["aba_us"] + med["tanh_us"] + med["substep_forces_us"] + med["euler_update_us"])
    assert out["step_overhead_us"] == round(med["plant_step_us"] - 5 * sub, 2)
    assert ("shim_aba_us" in med) == shim == ("plant_step_substeps_us" in med)


def test_the_tick_parts_benchmark_takes_a_realtime_tick_apart():
    """python -m hil.bench.tick_parts (a realtime session, the controller in its process,
    timers around the loop's parts): every part was timed on most ticks, the parts nest
    (a tick's sense and control within the tick), and the loop's own compute figure is
    there. In a subprocess: the tick thread takes the realtime CPU and its scheduling."""
    import json
    import subprocess
    import sys

    from hil_tests.programs import REPO

    r = subprocess.run([sys.executable, "-m", "hil.bench.tick_parts", "--seconds", "4",
                        "--json"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["seconds"] == 4 and out["ticks"] > 2500
    for part in ("receive", "tick", "sense", "control"):
        assert out[part]["count"] > 1500 and 0 < out[part]["p50"] <= out[part]["max"], out[part]
    assert out["trajectory"]["count"] > 100 and out["fill"]["count"] >= 1   # 100 Hz, RUNNING
    assert out["sense"]["p50"] + out["control"]["p50"] <= out["tick"]["p50"] * 1.5
    assert out["compute"]["count"] == out["ticks"]


def test_the_tick_parts_benchmark_refuses_a_bad_length():
    import subprocess
    import sys

    from hil_tests.programs import REPO

    r = subprocess.run([sys.executable, "-m", "hil.bench.tick_parts", "--seconds", "0.5"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--seconds 0.5: expected 3 .. 3600" in r.stderr
    assert r.stderr.startswith("usage: python -m hil.bench.tick_parts")
    assert "Traceback" not in r.stderr
