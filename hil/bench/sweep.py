"""How fast sweeps go: runs per second on the local pool (1 worker vs all cores) and on Dask.

``python -m hil.bench.sweep`` (or :func:`run_sweep_bench`): ``runs`` lockstep runs of the
default scenario cut to ``duration_s`` of simulated time (joint 1's Kp swept, so every run
is a different config), executed

* serially in this process (``hil.sweep.run.execute``, no pool): the cost of one run;
* on a local pool of 1 worker and of N workers (N = the cores): runs per second, and the
  scaling N-worker / 1-worker;
* on a ``distributed.LocalCluster`` of N single-threaded worker processes (when Dask's
  ``distributed`` is installed): runs per second.

Pools and the cluster are started and warmed up (one short run per worker) before the clock
starts; their start-up time is reported apart. *Overhead per run* = (wall time x workers -
the time the runs spent inside ``execute``) / runs: what dispatch, pickling and idle workers
cost per run, in ms.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

from hil.sweep import plan
from hil.sweep.backends import DaskCluster, LocalPool, default_workers, dispatch
from hil.sweep.run import RunResult, RunTask, execute
from hil.sweep.spec import inline_spec


def _tasks(runs: int, duration_s: float) -> list[RunTask]:
    kps = ",".join(str(60 + 10 * i) for i in range(runs))
    return plan(inline_spec([f"controller.kp[1]={kps}"]), scenario="default",
                duration_s=duration_s).tasks


def _warm(tasks: list[RunTask], n: int) -> list[RunTask]:
    """One very short run per worker: starts the processes and imports the models."""
    short = dict(tasks[0].base)
    short["scenario"] = {**short.get("scenario", {}), "duration_s": 0.01}
    return [RunTask(-1 - i, short, {}, None) for i in range(n)]


def _timed(backend, tasks: list[RunTask], workers: int) -> dict:
    t0 = time.perf_counter()
    dispatch(backend, _warm(tasks, workers), lambda r: None)
    startup = time.perf_counter() - t0
    results: list[RunResult] = []
    t0 = time.perf_counter()
    dispatch(backend, tasks, results.append)
    wall = time.perf_counter() - t0
    busy = sum(r.wall_s for r in results)
    failed = [r.error for r in results if r.status != "ok"]
    if failed:
        raise RuntimeError(f"benchmark run failed: {failed[0]}")
    return {"workers": workers, "wall_s": round(wall, 3), "runs_per_s": round(len(tasks) / wall, 3),
            "overhead_ms_per_run": round((wall * workers - busy) / len(tasks) * 1e3, 2),
            "startup_s": round(startup, 3)}


def run_sweep_bench(quick: bool = False, *, runs: int | None = None,
                    duration_s: float | None = None, dask: bool = True) -> dict:
    """Measure; ``quick``: 4 runs of 0.5 s (a smoke test), else 16 runs of 2 s."""
    runs = runs or (4 if quick else 16)
    duration_s = duration_s or (0.5 if quick else 2.0)
    n = default_workers()
    tasks = _tasks(runs, duration_s)
    execute(_warm(tasks, 1)[0])  # imports, first model build
    t0 = time.perf_counter()
    serial = [execute(t) for t in tasks[:max(2, runs // 4)]]
    serial_s = (time.perf_counter() - t0) / len(serial)
    out: dict = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}",
        "cores": n, "runs": runs, "scenario": "default", "duration_s": duration_s,
        "serial_s_per_run": round(serial_s, 4), "serial_runs_per_s": round(1 / serial_s, 3),
        "pool": {},
    }
    for w in sorted({1, n}):
        pool = LocalPool(w)
        try:
            out["pool"][str(w)] = _timed(pool, tasks, w)
        finally:
            pool.close()
        out["pool_start_method"] = pool.method
    one, alln = out["pool"]["1"]["runs_per_s"], out["pool"][str(n)]["runs_per_s"]
    out["scaling"] = round(alln / one, 3)
    out["efficiency"] = round(alln / one / n, 3)
    if dask:
        try:
            import distributed  # noqa: F401
        except ImportError:
            out["dask"] = {"skipped": "distributed is not installed (pip install '.[cluster]')"}
        else:
            t0 = time.perf_counter()
            cluster = DaskCluster("local", n)
            start = time.perf_counter() - t0
            try:
                d = _timed(cluster, tasks, n)
            finally:
                cluster.close()
            d["cluster_start_s"] = round(start, 3)
            d["extra_overhead_ms_per_run"] = round(
                d["overhead_ms_per_run"] - out["pool"][str(n)]["overhead_ms_per_run"], 2)
            out["dask"] = d
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.sweep", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="4 runs of 0.5 s")
    ap.add_argument("--runs", type=int, help="runs per measurement (default 16)")
    ap.add_argument("--duration", type=float, metavar="S", help="simulated s per run (default 2)")
    ap.add_argument("--no-dask", action="store_true", help="leave out the Dask LocalCluster")
    ap.add_argument("--json", action="store_true", help="print the result as JSON only")
    args = ap.parse_args(argv)
    r = run_sweep_bench(args.quick, runs=args.runs, duration_s=args.duration, dask=not args.no_dask)
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    print(f"{r['date']} {r['machine']}: {r['runs']} runs of the {r['scenario']} scenario, "
          f"{r['duration_s']:g} s simulated each")
    print(f"  serial, in process   {r['serial_runs_per_s']:7.2f} runs/s  "
          f"({r['serial_s_per_run'] * 1e3:.0f} ms per run)")
    for w, p in r["pool"].items():
        print(f"  local pool, {w:>2} wkr   {p['runs_per_s']:7.2f} runs/s  overhead "
              f"{p['overhead_ms_per_run']:6.1f} ms/run  (start-up {p['startup_s']:.2f} s, "
              f"{r['pool_start_method']})")
    print(f"  scaling {r['cores']} workers / 1: x{r['scaling']:.2f} "
          f"(efficiency {r['efficiency'] * 100:.0f} %)")
    d = r.get("dask")
    if d and "skipped" not in d:
        print(f"  Dask LocalCluster {d['workers']:>2}  {d['runs_per_s']:7.2f} runs/s  overhead "
              f"{d['overhead_ms_per_run']:6.1f} ms/run, {d['extra_overhead_ms_per_run']:+.1f} ms "
              f"vs the pool  (cluster start {d['cluster_start_s']:.2f} s)")
    elif d:
        print(f"  Dask: {d['skipped']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
