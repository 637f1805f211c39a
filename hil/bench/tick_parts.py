"""Where a realtime tick goes (issue 16): the controller's loop iteration taken apart.

``python -m hil.bench.tick_parts [--seconds 30] [--json]`` starts the plant program
(``python -m plant_server --mode realtime --port 0``, default settings) and runs the
controller program in this process (``controller_target.program.Program``, realtime,
default settings, no admin port; ``scenario.duration_s = 0``: the scenario repeating, so the
run is mostly RUNNING as a tuning session is) for ``--seconds``, with a timer
(``perf_counter_ns``) around each part of its loop iteration:

* ``receive``: ``PlantLink.poll_state`` (the socket read and the decode of the frame);
* ``tick``: ``Firmware.tick``, and inside it ``sense`` (encoder, velocity), ``control``
  (the hold of the reference, the law with its Pinocchio terms, the checks), ``trajectory``
  (the 100 Hz task: the plan's samples) and ``fill`` (a block of 64 of the plan's grid
  points, made when first needed);
* ``compute``: the loop's own figure (release to the end of the tick: receive, the driver,
  the admin drain, the tick), from the program's report, with its overruns.

Each part: count, p50, p99, p99.9 and max in µs (exact order statistics). The timers add
about 0.2 µs per call. These are the wall-clock costs on the realtime CPU, caches as the
loop finds them after sleeping beside the plant's physics thread: several times what the
same calls cost in a tight loop (``hil bench --only inprocess``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import threading
from time import perf_counter_ns

import numpy as np

from hil.runners.launcher import _die_with_parent

PARTS = ("receive", "tick", "sense", "control", "trajectory", "fill")


def _summary(us: list[float]) -> dict:
    if not us:
        return {"count": 0}
    a = np.asarray(us)
    p50, p99, p999, mx = np.percentile(a, [50, 99, 99.9, 100])
    return {"count": len(us), "p50": round(p50, 1), "p99": round(p99, 1),
            "p999": round(p999, 1), "max": round(mx, 1)}


@contextlib.contextmanager
def _timed(samples: dict[str, list[float]]):
    """Wrap the parts' methods with timers for the duration of the block."""
    from controller_target import reference
    from controller_target.firmware import Firmware
    from controller_target.link import PlantLink

    targets = [(PlantLink, "poll_state", "receive"), (Firmware, "tick", "tick"),
               (Firmware, "_sense", "sense"), (Firmware, "_control", "control"),
               (Firmware, "_trajectory_task", "trajectory"),
               (reference._Samples, "_fill", "fill")]
    saved = [(cls, name, cls.__dict__[name]) for cls, name, _ in targets]

    def timer(fn, out: list[float]):
        def timed(*args, **kwargs):
            t0 = perf_counter_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                out.append((perf_counter_ns() - t0) * 1e-3)
        return timed

    for cls, name, part in targets:
        setattr(cls, name, timer(cls.__dict__[name], samples[part]))
    try:
        yield
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)


def _start_plant() -> tuple[subprocess.Popen, int]:
    plant = subprocess.Popen([sys.executable, "-m", "plant_server", "--mode", "realtime",
                              "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                             text=True, start_new_session=True, preexec_fn=_die_with_parent)
    for line in plant.stdout:   # "plant_server ready: 127.0.0.1:PORT ..."
        if line.startswith("plant_server ready: "):
            return plant, int(line.split()[2].rsplit(":", 1)[1])
    plant.wait(timeout=10)
    raise RuntimeError(f"the plant exited ({plant.returncode}) before it was ready; run "
                       "python -m plant_server --mode realtime --port 0 to see why")


def bench_tick_parts(seconds: float = 30.0) -> dict:
    from controller_target.program import Program
    from hil_config.schema import from_dict

    plant, port = _start_plant()
    samples: dict[str, list[float]] = {p: [] for p in PARTS}
    try:
        cfg = from_dict({"link": {"mode": "realtime", "port": port},
                         "scenario": {"duration_s": 0.0}})
        program = Program(cfg, admin=False)
        stop = threading.Timer(seconds, program.executive.request_stop, ("duration reached",))
        stop.daemon = True
        with _timed(samples), contextlib.redirect_stdout(sys.stderr):
            stop.start()
            _, report = program.run()
        stop.cancel()
    finally:
        plant.terminate()
        plant.wait(timeout=10)
    warm = 2000   # the first two seconds (the first plan, the first calls) left out
    out = {part: _summary(v[warm:] if part in ("receive", "tick", "sense", "control") else
                          v[warm // 10:] if part == "trajectory" else v)
           for part, v in samples.items()}
    t = report["timing"]
    out["compute"] = t["compute_us"]
    out["ticks"], out["overruns"] = t["ticks"], t["overruns"]
    out["seconds"] = seconds
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.tick_parts",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if not 3.0 <= args.seconds <= 3600.0:
        ap.error(f"--seconds {args.seconds:g}: expected 3 .. 3600")
    try:
        out = bench_tick_parts(args.seconds)
    except RuntimeError as exc:   # the plant did not start: its own message
        print(f"tick_parts: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{'part':12s} {'count':>8s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s}  [us]")
    for part in (*PARTS, "compute"):
        s = out[part]
        if s.get("count"):
            print(f"{part:12s} {s['count']:8d} {s['p50']:8.1f} {s['p99']:8.1f} {s['p999']:8.1f} "
                  f"{s['max']:9.1f}")
    print(f"{out['ticks']} ticks, {out['overruns']} overruns in {args.seconds:g} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
