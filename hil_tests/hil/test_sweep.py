"""``hil sweep``: spec expansion, the local pool and a Dask LocalCluster giving the same table,
failure isolation (bad values, timeouts, crashed and hung workers), resume, determinism,
plots and one-line errors. Runs are short (0.3 s simulated, about 0.1 s each)."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hil.sweep import table as T
from hil.cli import main
from hil.runners.inprocess import run_lockstep
from hil.scenarios.assemble import effective_config
from hil.sweep import plan
from hil.sweep.backends import LocalPool, dispatch
from hil.sweep.run import execute
from hil.sweep.spec import inline_spec, load_spec, parse_grid_item

GRID = ["--grid", "controller.kp[2]=80,120", "--grid", "link.delay_ms=0,10"]
SHORT = ["--duration", "0.3"]


def sweep(tmp_path: Path, *args: str, out: str = "r.csv") -> tuple[int, Path]:
    path = tmp_path / out
    rc = main(["sweep", *args, "--out", str(path)])
    return rc, path


def table(path: Path) -> list[dict]:
    return T.read(path)[1]


def without_wall(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# ---------------------------------------------------------------- specs
def test_grid_items_parse_lists_ranges_and_words():
    assert parse_grid_item("controller.kp[2]=80,100,120") == ("controller.kp[2]", [80, 100, 120])
    assert parse_grid_item("link.delay_ms=0:20:5") == ("link.delay_ms", [0, 5, 10, 15, 20])
    assert parse_grid_item("plant.friction=none,lugre") == ("plant.friction", ["none", "lugre"])
    assert parse_grid_item("controller.kp=[1,2],[3,4]") == ("controller.kp", [[1, 2], [3, 4]])


def test_a_grid_is_the_cartesian_product_first_key_outermost():
    spec = inline_spec(["controller.kp[2]=80,120", "link.delay_ms=0,10,20"])
    assert [r.values for r in spec.runs][:4] == [
        {"controller.kp[2]": 80, "link.delay_ms": 0}, {"controller.kp[2]": 80, "link.delay_ms": 10},
        {"controller.kp[2]": 80, "link.delay_ms": 20}, {"controller.kp[2]": 120, "link.delay_ms": 0}]
    assert [r.run_id for r in spec.runs] == [1, 2, 3, 4, 5, 6]


def test_random_samples_are_drawn_from_the_seed(tmp_path):
    f = tmp_path / "rand.toml"
    f.write_text('[random]\nsamples = 5\nseed = 3\n"controller.kp[1]" = { uniform = [50, 200] }\n'
                 '"link.delay_ms" = { choice = [0, 5] }\n"plant.seed" = { integers = [0, 9] }\n')
    a, b = load_spec(f), load_spec(f)
    assert [r.values for r in a.runs] == [r.values for r in b.runs]
    assert all(50 <= r.values["controller.kp[1]"] <= 200 for r in a.runs)
    assert {r.values["link.delay_ms"] for r in a.runs} <= {0, 5}
    other = load_spec(f, seed=4)
    assert [r.values for r in other.runs] != [r.values for r in a.runs]


def test_a_list_spec_and_the_built_in_seed_spec_by_name(tmp_path, capsys):
    f = tmp_path / "list.toml"
    f.write_text('[sweep]\nduration_s = 0.3\n[[run]]\ncontroller.kd = 5.0\n[[run]]\ncontroller.kd = 9.0\n')
    spec = load_spec(f)
    assert spec.kind == "list" and spec.axes == ["controller.kd"] and spec.base.duration_s == 0.3
    assert main(["sweep", "seed-kp", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "run 2: controller.kp[1]=80" in out and "run 4: controller.kp[1]=120" in out


def test_a_scenarios_variants_become_an_axis(capsys):
    assert main(["sweep", "--scenario", "gravity-comp", "--grid", "controller.kp[2]=100,150",
                 "--dry-run"]) == 0
    out = capsys.readouterr().out
    # 6 variants (PD only / PD + G / PD + G + FC, friction off and on) x 2 gains
    assert "12 runs" in out and "run 1: variant=PD only, friction off controller.kp[2]=100" in out


# ---------------------------------------------------------------- running
def test_a_grid_on_the_local_pool_gives_the_reports_figures(tmp_path, capsys):
    rc, path = sweep(tmp_path, *GRID, *SHORT, "--workers", "2")
    assert rc == 0, capsys.readouterr()
    rows = table(path)
    assert [r["run_id"] for r in rows] == [1, 2, 3, 4]
    assert all(r["status"] == "ok" and r["exit"] == "ok" and r["ticks"] == 300 for r in rows)
    # an independent path to the same number: the same overrides through hil up's config
    cfg, _ = effective_config(None, None, {"controller.kp[2]": 120, "link.delay_ms": 10,
                                           "scenario.duration_s": 0.3})
    direct = run_lockstep(cfg).firmware.report()["joints"]
    r4 = rows[3]
    assert (r4["controller.kp[2]"], r4["link.delay_ms"]) == (120, 10)
    for j in range(6):
        assert r4[f"rmse_rad_j{j + 1}"] == direct[j]["rmse_rad"]
    assert r4["rmse_rad_max"] == max(d["rmse_rad"] for d in direct)
    # the 10 ms transport delay each way changes the response. (It used to cost 5x the
    # tracking error here, but only because the arm fell at zero duty while the delayed
    # firmware's first commands were on their way; the plant's standstill brake now holds
    # it until a non-zero duty arrives, and in these 0.3 s of start hold the delayed run
    # stays braked longer: 2.1e-4 vs 3.0e-4 rad.)
    assert abs(rows[1]["rmse_rad_max"] - rows[0]["rmse_rad_max"]) > 0.1 * rows[0]["rmse_rad_max"]


def test_a_run_returns_the_hil_up_report_shape():
    p = plan(inline_spec(["controller.kp[2]=100"]), duration_s=0.05)
    res = execute(p.tasks[0])
    rep = res.report
    assert res.status == "ok"
    for key in ("mode", "scenario", "duration_s", "joints", "timing", "states", "exit"):
        assert key in rep
    assert rep["mode"] == "lockstep" and rep["duration_s"] == pytest.approx(0.05)
    assert rep["timing"]["ticks"] == 50 and rep["timing"]["lateness_us"]["p99"] is None
    assert set(rep["joints"][0]) >= {"rmse_rad", "max_abs_err_rad", "ss_err_rad", "ise",
                                     "overshoot_pct"}


def test_the_same_grid_on_a_dask_local_cluster_gives_the_same_table(tmp_path):
    import distributed  # the test extra installs it (pyproject.toml)

    rc, local = sweep(tmp_path, *GRID, *SHORT, "--workers", "2", out="local.csv")
    assert rc == 0
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        rc, remote = sweep(tmp_path, *GRID, *SHORT, "--dask", cluster.scheduler_address,
                           out="dask.csv")
    assert rc == 0
    assert without_wall(table(remote)) == without_wall(table(local))


def test_a_bad_value_and_a_timeout_fail_their_runs_only(tmp_path, capsys):
    # a spec file's bad value fails its runs (a --grid value is refused up front instead)
    spec = tmp_path / "bad.toml"
    spec.write_text('[grid]\n"controller.kp[2]" = [80, -5]\n"scenario.duration_s" = [0.2, 30]\n')
    rc, path = sweep(tmp_path, str(spec), "--run-timeout", "0.5", "--workers", "2")
    assert rc == 1
    rows = {r["run_id"]: r for r in table(path)}
    assert rows[1]["status"] == "ok" and rows[1]["rmse_rad_j2"] is not None
    assert rows[2]["status"] == "failed" and "timed out" in rows[2]["error"]
    assert rows[2]["wall_s"] < 5
    for rid in (3, 4):
        assert rows[rid]["status"] == "failed"
        assert "controller.kp" in rows[rid]["error"] and ">= 0" in rows[rid]["error"]
        assert rows[rid]["rmse_rad_j2"] is None
    assert "run 3 failed: controller.kp" in capsys.readouterr().out


class _Sabotaged(LocalPool):
    """Run 2 kills its worker process (as a segfault would); run 3 hangs in 'native code'."""

    def submit(self, task):
        if task.run_id == 2:
            return self.pool.submit(os._exit, 3)
        if task.run_id == 3:
            return self.pool.submit(time.sleep, 60)
        return super().submit(task)


def test_a_crashed_or_hung_worker_fails_only_its_run():
    tasks = plan(inline_spec(["controller.kp[2]=60:120:10"]), duration_s=0.05).tasks
    pool = _Sabotaged(2)
    results = {}
    t0 = time.monotonic()
    try:
        dispatch(pool, tasks, lambda r: results.__setitem__(r.run_id, r), backstop=3.0)
    finally:
        pool.close(kill=True)
    assert time.monotonic() - t0 < 30
    assert sorted(results) == [1, 2, 3, 4, 5, 6, 7]
    assert results[2].status == "failed" and "worker process died" in results[2].error
    assert results[3].status == "failed" and "no result after 3 s" in results[3].error
    assert all(results[i].status == "ok" for i in (1, 4, 5, 6, 7)), results


# ---------------------------------------------------------------- resume, determinism
def test_resume_runs_only_what_is_missing(tmp_path, capsys):
    rc, path = sweep(tmp_path, *GRID, *SHORT)
    assert rc == 0
    full = table(path)
    rc, _ = sweep(tmp_path, *GRID, *SHORT, "--resume")
    assert rc == 0 and table(path) == full  # wall_s too: nothing ran again
    assert "nothing to run, 4 already in the table" in capsys.readouterr().out
    # an interrupted sweep: only runs 1 and 4 made it to the file
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0], lines[1], lines[4]]) + "\n")
    rc, _ = sweep(tmp_path, *GRID, *SHORT, "--resume")
    assert rc == 0
    again = table(path)
    assert without_wall(again) == without_wall(full)
    assert again[0] == full[0] and again[3] == full[3]
    assert "ran 2 " in capsys.readouterr().out


def test_resume_refuses_a_table_from_another_sweep(tmp_path, capsys):
    rc, path = sweep(tmp_path, *GRID, *SHORT)
    rc = main(["sweep", "--grid", "controller.kp[2]=80,150", "--grid", "link.delay_ms=0,10",
               *SHORT, "--out", str(path), "--resume"])
    assert rc == 2
    assert "comes from another sweep" in capsys.readouterr().err


def test_two_sweeps_give_the_same_table_in_every_format(tmp_path):
    rc1, a = sweep(tmp_path, *GRID, *SHORT, out="a.csv")
    rc2, b = sweep(tmp_path, *GRID, *SHORT, "--workers", "1", out="b.json")
    rc3, c = sweep(tmp_path, *GRID, *SHORT, out="c.parquet")
    assert rc1 == rc2 == rc3 == 0
    assert without_wall(table(a)) == without_wall(table(b)) == without_wall(table(c))
    with open(a, newline="") as f:
        header = next(csv.reader(f))
    assert header[:4] == ["run_id", "controller.kp[2]", "link.delay_ms", "status"]
    assert {"rmse_rad_j1", "rmse_rad_max", "rmse_rad_mean", "ss_err_rad_j6", "wall_s",
            "error"} <= set(header)


# ---------------------------------------------------------------- plot, best
def test_plots_and_the_best_run(tmp_path, capsys):
    png1, png2 = tmp_path / "bar.png", tmp_path / "heat.png"
    rc, path = sweep(tmp_path, "--grid", "controller.kp[2]=80,120,200", *SHORT, "--plot",
                     str(png1), "--best", "rmse_rad_j2")
    assert rc == 0
    out = capsys.readouterr().out
    rows = table(path)
    top = min(rows, key=lambda r: r["rmse_rad_j2"])
    assert f"controller.kp[2]={top['controller.kp[2]']}\n" in out
    rc = main(["sweep", *GRID, *SHORT, "--out", str(tmp_path / "h.csv"), "--plot", str(png2)])
    assert rc == 0
    for png in (png1, png2):
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    # an earlier table, without running anything
    assert main(["sweep", "--out", str(path), "--best", "rmse_rad"]) == 0
    assert "# best of 3 finished runs by rmse_rad_max" in capsys.readouterr().out


# ---------------------------------------------------------------- errors
@pytest.mark.parametrize("args, message", [
    (["--grid", "controller.kpp[2]=1,2"], "unknown config key 'controller.kpp'; did you mean 'controller.kp'?"),
    (["--grid", "controller.kp[2]"], "expected KEY=V1,V2,..."),
    (["--grid", "controller.kp[9]=1,2"], "joint 9 is out of range 1..6"),
    (["no-such-spec.toml"], "does not exist"),
    (["--grid", "controller.kp[2]=1", "--best", "rmse"], "unknown figure 'rmse'"),
    (["--grid", "controller.kp[2]=1", "--out", "r.xlsx"], "unknown table format"),
    # a value the config refuses is bad usage up front, not a failed run each (exit 1)
    (["--grid", "controller.kp[2]=80,abc"], "--grid controller.kp[2]: value 'abc' is refused: "),
    (["--grid", "link.mode=realtime,fast"], "value 'fast' is refused: link.mode = 'fast': expected one of"),
    (["--grid", "controller.kp[2]=1", "--resume"], "--resume needs the table of the earlier sweep"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_without_out_nothing_is_written_to_the_current_directory(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", "--grid", "controller.kp[2]=80,120", "--duration", "0.1",
                 "--workers", "1"]) == 0
    assert list(tmp_path.iterdir()) == []
    out = capsys.readouterr().out
    assert "table: not kept (--out FILE keeps it)" in out and "  2               120      ok" in out


def test_dask_without_distributed_says_how_to_get_it(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    assert main(["sweep", "--grid", "controller.kp[2]=1", "--dask", "tcp://127.0.0.1:8786",
                 "--out", "unused.csv"]) == 2
    assert "pip install '.[cluster]'" in capsys.readouterr().err


def test_ctrl_c_keeps_the_finished_runs(tmp_path, repo):
    out = tmp_path / "r.csv"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "sweep", "--grid", "controller.kp[2]=60:200:10",
         "--duration", "1.5", "--workers", "1", "--out", str(out)],
        cwd=repo, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not out.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        assert out.exists(), proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 130, stderr
    rows = table(out)
    assert 1 <= len(rows) < 15 and all(r["status"] == "ok" for r in rows)
    assert "--resume" in stderr and not math.isnan(rows[0]["rmse_rad_max"])
