"""``hil up`` start-up, cold and warm (issue 16): how long from invoking ``hil up`` until the
session runs, on one or more checkouts, alternated in one invocation.

For each run, mode and tree (``LABEL=PATH``: a checkout with its venv in ``PATH/.venv``), in
alternation so that the load of the shared machine falls on every tree alike, it runs
``PATH/.venv/bin/python -m hil up --mode MODE --duration 0.5 --port 0 --admin-port 0
--workdir DIR`` twice: *cold* with an empty ``NUMBA_CACHE_DIR`` (a first run on a fresh
machine) and *warm* with the tree's cache filled by a priming run. Three instants, seconds
after the invocation, are taken:

* ``first_tick``: the controller logged its first transition (``BOOT -> INIT_CHECK``:
  connected, first state frame; ``DIR/controller.log`` polled every 5 ms);
* ``ready``: ``hil up`` printed ``session ready`` (both programs up);
* ``exit``: ``hil up`` exited with its report;

and ``cpu``, the CPU time ``hil up`` and the two programs had used at the first tick (on a
loaded machine the wall-clock figures mostly measure the other load; this one much less).

``--breakdown`` times, in a fresh process of each tree, where a plant's and a controller's
start goes: the imports, numba's import, each plant kernel's load from a warm cache, the
Pinocchio model and the plant's construction.

Run it with ``python -m hil.bench.startup --tree before=/path/to/old --tree after=.
[--runs 5] [--modes lockstep realtime] [--breakdown] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

FIRST_TICK = "BOOT -> INIT_CHECK"
READY = "session ready"


def python_of(tree: Path) -> str:
    return str(tree / ".venv" / "bin" / "python")


def _cpu_s(pids) -> float:
    """The CPU time (user + system) the processes ``pids`` have used so far [s]."""
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])   # utime, stime (fields 14, 15)
    return total / os.sysconf("SC_CLK_TCK")


def time_up(tree: Path, mode: str, cache: Path, duration_s: float = 0.5,
            timeout_s: float = 180.0) -> dict:
    """One ``hil up`` in ``tree`` with ``NUMBA_CACHE_DIR=cache``: the three instants [s]."""
    workdir = Path(tempfile.mkdtemp(prefix="hil-startup-"))
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    cmd = [python_of(tree), "-m", "hil", "up", "--mode", mode, "--duration", str(duration_s),
           "--port", "0", "--admin-port", "0", "--workdir", str(workdir)]
    marks: dict = {}
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)

    def read_stderr() -> None:
        for line in proc.stderr:
            if READY in line and "ready" not in marks:
                marks["ready"] = time.monotonic() - t0
            marks.setdefault("stderr", []).append(line)

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    log = workdir / "controller.log"
    try:
        while proc.poll() is None and time.monotonic() - t0 < timeout_s:
            if "first_tick" not in marks:
                try:
                    if FIRST_TICK in log.read_text():
                        marks["first_tick"] = time.monotonic() - t0
                        marks["cpu"] = _cpu_s([proc.pid, *json.loads(
                            (workdir / "pids.json").read_text()).values()])
                except (OSError, ValueError):
                    pass
            time.sleep(0.005)
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        marks["exit"] = time.monotonic() - t0
        proc.stdout.read()
        reader.join(5)
        marks["code"] = proc.returncode
        if "first_tick" not in marks and log.exists() and FIRST_TICK in log.read_text():
            marks["first_tick"] = marks["exit"]   # (not seen while polling: an upper bound)
        return marks
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def measure(trees: dict[str, Path], modes, runs: int, duration_s: float = 0.5,
            echo=None, kinds=("cold", "warm")) -> dict:
    """{label: {mode: {cold|warm: {instant: [s per run]}}}}, the trees alternated."""
    out: dict = {label: {m: {k: {} for k in kinds} for m in modes} for label in trees}
    warm_caches = {label: Path(tempfile.mkdtemp(prefix=f"hil-numba-{label}-")) for label in trees}
    try:
        for label, tree in trees.items():   # prime the warm caches
            time_up(tree, modes[0], warm_caches[label], duration_s)
        for i in range(runs):
            for mode in modes:
                for label, tree in trees.items():
                    for kind in kinds:
                        cache = (warm_caches[label] if kind == "warm"
                                 else Path(tempfile.mkdtemp(prefix="hil-numba-cold-")))
                        try:
                            marks = time_up(tree, mode, cache, duration_s)
                        finally:
                            if kind == "cold":
                                shutil.rmtree(cache, ignore_errors=True)
                        if marks.get("code") != 0:
                            raise RuntimeError(f"{label} {mode} {kind}: hil up exited with "
                                               f"{marks.get('code')}: "
                                               + "".join(marks.get("stderr", [])[-5:]))
                        for k in ("first_tick", "ready", "exit", "cpu"):
                            if k in marks:
                                out[label][mode][kind].setdefault(k, []).append(round(marks[k], 3))
                        if echo is not None:
                            echo(f"run {i + 1} {mode:8} {label:10} {kind}: "
                                 + ", ".join(f"{k} {marks[k]:.2f} s"
                                             for k in ("first_tick", "ready", "exit") if k in marks)
                                 + f" (load {os.getloadavg()[0]:.1f})")
    finally:
        for cache in warm_caches.values():
            shutil.rmtree(cache, ignore_errors=True)
    return out


# a fresh process of a tree: where the start of each program goes (warm cache)
_BREAKDOWN = r'''
import json, sys, time
t = {}
def lap(name, t0):
    t[name] = round(time.perf_counter() - t0, 4)
t0 = time.perf_counter(); import numpy; lap("import numpy", t0)
t0 = time.perf_counter(); import pinocchio; lap("import pinocchio", t0)
try:
    t0 = time.perf_counter(); from hil_jit import numba; lap("import numba (hil_jit)", t0)
except ImportError:
    pass
t0 = time.perf_counter(); import plant_server.__main__; lap("import plant_server.__main__ (rest)", t0)
t0 = time.perf_counter(); import controller_target.program; lap("import controller_target.program (rest)", t0)
from hil_config.schema import load
from robot_model import RobotModel
cfg = load(None)
t0 = time.perf_counter(); model = RobotModel.from_config(cfg.robot); lap("plant model (RobotModel.from_config)", t0)
try:
    from plant_server import kernels as K
    for table in ("SIGNATURES", "NUMPY_PATH_SIGNATURES"):
        for fn, sigs in getattr(K, table, {}).items():
            t0 = time.perf_counter()
            for sig in sigs:
                fn.compile(sig)
            lap(f"load kernel {fn.__name__}", t0)
    K._compiled.update(("kernels", "numpy path"))
except ImportError:
    pass
from plant_server.core import Plant, PlantParams
t0 = time.perf_counter(); Plant(model, PlantParams.from_config(cfg, model)); lap("Plant(...) (kernels loaded)", t0)
t0 = time.perf_counter(); controller_target.program.nominal_model(cfg); lap("controller nominal model", t0)
print(json.dumps(t))
'''


def breakdown(tree: Path, cache: Path, runs: int = 5) -> dict:
    """{step: median s} over ``runs`` fresh processes with the warm ``cache``."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    rows: dict = {}
    for _ in range(runs):
        res = subprocess.run([python_of(tree), "-c", _BREAKDOWN], cwd=tree, env=env,
                             capture_output=True, text=True, timeout=300, check=True)
        for k, v in json.loads(res.stdout.splitlines()[-1]).items():
            rows.setdefault(k, []).append(v)
    return {k: round(statistics.median(v), 4) for k, v in rows.items()}


def medians(result: dict) -> dict:
    return {label: {mode: {kind: {k: round(statistics.median(v), 2) for k, v in marks.items()}
                           for kind, marks in by_kind.items()}
                    for mode, by_kind in by_mode.items()}
            for label, by_mode in result.items()}


def render(result: dict) -> str:
    lines = ["tree        mode      cache  first tick [s]     ready [s]          exit [s]"
             "           CPU to first tick [s]  (median (min-max))"]
    for label, by_mode in result.items():
        for mode, by_kind in by_mode.items():
            for kind, marks in by_kind.items():
                cells = []
                for k in ("first_tick", "ready", "exit", "cpu"):
                    v = marks.get(k, [])
                    cells.append(f"{statistics.median(v):.2f} ({min(v):.2f}-{max(v):.2f})"
                                 if v else "-")
                lines.append(f"{label:11} {mode:9} {kind:5}  " + "  ".join(cells))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.bench.startup", description=__doc__.split("\n\n")[0])
    p.add_argument("--tree", action="append", metavar="LABEL=PATH", required=True,
                   help="a checkout with its venv in PATH/.venv (repeatable; alternated)")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--modes", nargs="+", default=["lockstep", "realtime"],
                   choices=("lockstep", "realtime"))
    p.add_argument("--duration", type=float, default=0.5)
    p.add_argument("--warm-only", action="store_true", help="no cold runs")
    p.add_argument("--breakdown", action="store_true", help="also time where a start goes")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    trees = {}
    for item in args.tree:
        label, _, path = item.partition("=")
        trees[label] = Path(path or label).resolve()
    echo = (lambda s: print(s, file=sys.stderr, flush=True))
    kinds = ("warm",) if args.warm_only else ("cold", "warm")
    result = {"runs": measure(trees, args.modes, args.runs, args.duration, echo=echo, kinds=kinds),
              "load_avg_end": os.getloadavg()}
    if args.breakdown:
        result["breakdown"] = {}
        for label, tree in trees.items():
            cache = Path(tempfile.mkdtemp(prefix="hil-numba-bd-"))
            try:
                time_up(tree, "lockstep", cache)   # fill it
                result["breakdown"][label] = breakdown(tree, cache)
            finally:
                shutil.rmtree(cache, ignore_errors=True)
    if args.json:
        result["medians"] = medians(result["runs"])
        print(json.dumps(result, indent=1))
    else:
        print(render(result["runs"]))
        for label, rows in result.get("breakdown", {}).items():
            print(f"\nbreakdown, {label} (warm cache, median of 5 fresh processes):")
            for k, v in rows.items():
                print(f"  {k:45} {v * 1e3:8.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
