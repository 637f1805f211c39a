"""Dynamics benchmark: robot_model (Pinocchio) next to roboticstoolbox-python.

Per-call time of rne, gravload, inertia, coriolis, accel on one seeded random PUMA560 state
(float64 arrays, the fast path), and the batch inverse dynamics of the 5001-sample jtraj
qz -> qr over 5 s at 1 ms (seed 000). Figures are medians over ``repeats`` runs after a
warm-up, in microseconds per call (batch: milliseconds per 5001 samples).

    python -m hil.bench.robot_model                                  # our side (+ RTB if importable)
    python -m hil.bench.robot_model --rtb-python /tmp/rtbvenv/bin/python   # side by side
    /tmp/rtbvenv/bin/python hil/bench/robot_model.py --rtb-only      # RTB side alone, JSON

The RTB side needs only numpy and roboticstoolbox (this file imports ``robot_model`` lazily),
so it runs in a venv without Pinocchio. It uses the Toolbox's Puma560 as shipped (its rne
adds Jm G^2 qdd and friction, as ours adds the armature).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import statistics
import subprocess
import sys
import timeit
from pathlib import Path
from typing import Any, Callable

import numpy as np

STATE_SEED = 2024
BATCH_DURATION_S = 5.0
BATCH_DT_S = 0.001
_FUNCS = ("rne", "gravload", "inertia", "coriolis", "accel")


def bench_state() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The single-call state: q, qd, qdd (6,) uniform in [-1, 1) from seed 2024."""
    rng = np.random.default_rng(STATE_SEED)
    q, qd, qdd = rng.uniform(-1.0, 1.0, (3, 6))
    return q, qd, qdd


def _median_us(f: Callable[[], Any], repeats: int, target_s: float = 0.05) -> float:
    f()  # warm-up
    number = max(1, int(target_s / max(timeit.timeit(f, number=1), 1e-7)))
    runs = [timeit.timeit(f, number=number) / number for _ in range(max(1, repeats))]
    return statistics.median(runs) * 1e6


def batch_times() -> np.ndarray:
    """The batch trajectory's time vector: 0 .. 5 s at 1 ms, endpoints included (5001)."""
    steps = int(round(BATCH_DURATION_S / BATCH_DT_S))
    return np.linspace(0.0, BATCH_DURATION_S, steps + 1)


def _per_call(robot: Any, repeats: int) -> dict[str, Any]:
    """Per-call medians [us] of the five dynamics functions; ``robot`` is a RobotModel or a
    Toolbox robot (the method names and argument orders are the same)."""
    q, qd, qdd = bench_state()
    calls = {"rne": lambda: robot.rne(q, qd, qdd), "gravload": lambda: robot.gravload(q),
             "inertia": lambda: robot.inertia(q), "coriolis": lambda: robot.coriolis(q, qd),
             "accel": lambda: robot.accel(q, qd, qdd)}
    return {f"{k}_us": round(_median_us(f, repeats), 3) for k, f in calls.items()}


def robot_model_bench(repeats: int = 7) -> dict[str, Any]:
    """robot_model figures: {'rne_us': ..., ..., 'batch_rne_ms': ..., 'batch_rne_1thread_ms'}."""
    from robot_model import RobotModel
    from robot_model.model import _threads
    from robot_model.trajectory import jtraj

    m = RobotModel.puma560(armature=True)
    out = _per_call(m, repeats)
    tr = jtraj(m.pose("qz"), m.pose("qr"), batch_times())
    threads = _threads(None)
    out["batch_samples"] = len(tr)
    out["batch_threads"] = threads
    out["batch_rne_ms"] = round(_median_us(lambda: m.rne_batch(tr.q, tr.qd, tr.qdd),
                                           repeats) / 1e3, 3)
    out["batch_rne_1thread_ms"] = round(_median_us(
        lambda: m.rne_batch(tr.q, tr.qd, tr.qdd, num_threads=1), repeats) / 1e3, 3)
    return out


def rtb_bench(repeats: int = 7) -> dict[str, Any] | None:
    """roboticstoolbox-python figures (same keys, no thread figure), or None if not installed."""
    try:
        import roboticstoolbox as rtb
    except ImportError:
        return None
    p = rtb.models.DH.Puma560()
    out = _per_call(p, repeats)
    tr = rtb.jtraj(p.qz, p.qr, batch_times())
    out["batch_samples"] = int(tr.q.shape[0])
    out["batch_rne_ms"] = round(_median_us(lambda: p.rne(tr.q, tr.qd, tr.qdd), repeats) / 1e3, 3)
    out["version"] = getattr(rtb, "__version__", "?")
    return out


def _rtb_subprocess(python: str, repeats: int) -> dict[str, Any] | None:
    proc = subprocess.run([python, str(Path(__file__).resolve()), "--rtb-only",
                           "--repeats", str(repeats)], capture_output=True, text=True,
                          timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"RTB benchmark under {python} failed: {proc.stderr.strip()[-500:]}")
    return json.loads(proc.stdout)


def run_dynamics_bench(repeats: int = 7, rtb_python: str | None = None) -> dict[str, Any]:
    """Both sides of the benchmark as one dict (figures with units in the key names).

    ``roboticstoolbox`` is measured in this interpreter if it imports, else under
    ``rtb_python`` (a subprocess in the same run) if given, else None. ``batch_speedup`` is
    RTB's batch time over ours.
    """
    ours = robot_model_bench(repeats)
    theirs = rtb_bench(repeats)
    if theirs is None and rtb_python:
        theirs = _rtb_subprocess(rtb_python, repeats)
    result: dict[str, Any] = {
        "date": datetime.date.today().isoformat(),
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "repeats": repeats,
        "robot_model": ours,
        "roboticstoolbox": theirs,
        "batch_speedup": (round(theirs["batch_rne_ms"] / ours["batch_rne_ms"], 2)
                          if theirs else None),
    }
    return result


def format_table(result: dict[str, Any]) -> str:
    """The figures as a Markdown table."""
    ours, theirs = result["robot_model"], result["roboticstoolbox"] or {}
    rows = ["| quantity | robot_model | roboticstoolbox |", "|---|---:|---:|"]
    for k in _FUNCS:
        rows.append(f"| {k} per call [us] | {ours[f'{k}_us']:.2f} | "
                    f"{theirs.get(f'{k}_us', float('nan')):.2f} |")
    rows.append(f"| rne batch, {ours['batch_samples']} samples [ms] | "
                f"{ours['batch_rne_ms']:.2f} ({ours['batch_threads']} threads) | "
                f"{theirs.get('batch_rne_ms', float('nan')):.2f} |")
    rows.append(f"| rne batch, 1 thread [ms] | {ours['batch_rne_1thread_ms']:.2f} | |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--rtb-only", action="store_true", help="only the RTB side, as JSON")
    ap.add_argument("--rtb-python", help="interpreter with roboticstoolbox-python installed")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if args.rtb_only:
        res = rtb_bench(args.repeats)
        if res is None:
            print("roboticstoolbox is not importable in this interpreter", file=sys.stderr)
            return 1
        print(json.dumps(res))
        return 0
    res = run_dynamics_bench(args.repeats, args.rtb_python)
    print(json.dumps(res, indent=2) if args.json else
          f"{res['date']}, Python {res['python']}, {res['machine']}\n" + format_table(res) +
          (f"\nbatch speed-up over roboticstoolbox: {res['batch_speedup']}x"
           if res["batch_speedup"] else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
