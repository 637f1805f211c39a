"""The dynamics benchmark returns figures with units (no timing assertions)."""

from __future__ import annotations

import importlib.util

from hil.bench import robot_model as bench


def test_run_dynamics_bench_shape(monkeypatch):
    monkeypatch.setattr(bench, "_median_us", lambda f, repeats, target_s=0.05: (f(), 1.0)[1])
    res = bench.run_dynamics_bench(repeats=1)
    ours = res["robot_model"]
    for k in ("rne_us", "gravload_us", "inertia_us", "coriolis_us", "accel_us", "batch_rne_ms",
              "batch_rne_1thread_ms"):
        assert ours[k] > 0
    assert ours["batch_samples"] == 5001 and ours["batch_threads"] >= 1
    if importlib.util.find_spec("roboticstoolbox") is None:
        assert res["roboticstoolbox"] is None and res["batch_speedup"] is None
    assert "| rne per call [us] |" in bench.format_table(res)


def test_bench_state_is_seeded():
    a, b = bench.bench_state(), bench.bench_state()
    assert all((x == y).all() for x, y in zip(a, b))
