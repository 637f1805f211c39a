"""Recording benchmark (issue 7): what ``--record`` costs and what it produces.

``run_recording_bench(quick=False) -> dict`` measures

* ``hook_us``: the control thread's cost per tick of the recorder hooks (the tick record
  and the two wire frames; the plant's state sample and two frames), in a tight loop on a
  real firmware state, the writer thread idle;
* ``writer_us``: the writer thread's CPU per tick (draining those records to the file);
* ``lockstep``: steps per second of ``hil up --mode lockstep`` (two processes, TCP) with
  and without ``--record`` (see :func:`lockstep_rates`); ``overhead_pct`` = how much slower
  recording makes the control loop (target <= 10), ``session_overhead_pct`` the same
  including the conversion and merge at the end; with ``--baseline DIR`` (the source tree
  of another build, e.g. ``git archive main``) its recorded runs alternate with this
  build's, against the same plain runs (``lockstep.baseline``);
* ``bytes_per_sim_minute``: size of the merged recording (.rrd) per simulated minute at
  1 kHz; ``raw_bytes_per_sim_minute``: the two raw logs the programs write, the same;
* ``check_ticks_per_s``: ``hil replay --check`` speed on that recording.

Run it with ``python -m hil.bench.recording [--quick] [--baseline DIR]`` (prints JSON).
``hil bench`` collects it with the other benchmarks.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


def hook_cost_us(number: int = 20000) -> dict:
    """Per-tick cost of the recorder hooks in the control thread, in microseconds."""
    from hil_config.schema import Config
    from hil_recording import ControllerRecorder, PlantRecorder
    from protocol import CommandFrame, encode

    from hil.runners.inprocess import run_lockstep

    s = run_lockstep(Config(), 0.3)   # a firmware and a plant in a running state
    fw = s.firmware
    frame = s.endpoint.state_frame(s.plant.state)
    data = encode(frame)
    out = fw.tick(fw.tick_k + 1, fw.t_s + fw.T, frame)   # one TickOutput, recorded over and over
    with tempfile.TemporaryDirectory() as d:
        kw = dict(recording_id="bench", n=fw.n, config_text="", flush_interval_s=3600.0)
        crec = ControllerRecorder(path=Path(d) / "c.raw", **kw)
        prec = PlantRecorder(path=Path(d) / "p.raw", **kw)
        crec.attach(fw)

        cmd = CommandFrame(out.duty)
        cmd_data = encode(cmd)

        def controller() -> None:
            crec.wire_frame("downstream", frame)
            crec.tick(out, 0.0, 1e-4, 2e-4)
            crec.wire_frame("upstream", cmd, cmd_data)

        def plant() -> None:
            prec.wire_frame("upstream", cmd, 0.001, tick=1)
            prec.wire_frame("downstream", frame, 0.001, data, 1)
            prec.plant_state(1, s.plant.state)

        c_us = min(timeit.repeat(controller, number=number, repeat=3)) / number * 1e6
        p_us = min(timeit.repeat(plant, number=number, repeat=3)) / number * 1e6
        writer = {}
        for name, rec, hook in (("controller", crec, controller), ("plant", prec, plant)):
            rec.log.take()        # the rows so far: dropped (a tight loop fills many blocks)
            for _ in range(1000):
                hook()
            t0 = time.thread_time()
            rec.log.drain()       # what the writer thread does for 1000 ticks
            writer[name] = round((time.thread_time() - t0) / 1000 * 1e6, 2)
            rec.close()
    return {"controller": round(c_us, 2), "plant": round(p_us, 2), "writer": writer}


def raw_bytes_per_tick(ticks: int = 2000) -> float:
    """Bytes both raw logs grow by per tick of an in-process lockstep session (the hooks
    the programs call, fed the same rows as over TCP)."""
    from hil_config.schema import Config
    from hil_recording import ControllerRecorder, PlantRecorder, part_path

    from hil.runners.inprocess import run_lockstep

    with tempfile.TemporaryDirectory() as d:
        kw = dict(recording_id="bench", n=6, config_text="")
        session = Path(d) / "s.rrd"
        prec = PlantRecorder(path=part_path(session, "plant"), **kw)
        crec = ControllerRecorder(path=part_path(session, "controller"), **kw)
        head = sum(r.log.bytes_written for r in (prec, crec))
        run_lockstep(Config(), 0, max_steps=ticks, recorders=(prec, crec))
        for r in (prec, crec):
            r.close()
        return (sum(r.log.bytes_written for r in (prec, crec)) - head) / ticks


def _hil_up(duration_s: float, record: Path | None, repo: Path = REPO) -> tuple[dict, float]:
    """(timing section of the report, wall seconds) of one ``hil up --mode lockstep`` run
    of the build in ``repo`` (``python -m`` imports from its working directory first)."""
    cmd = [sys.executable, "-m", "hil", "up", "--mode", "lockstep", "--duration", str(duration_s),
           "--port", "0", "--admin-port", "0", "--json"]
    if record is not None:
        cmd += ["--record", str(record)]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=repo, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, PYTHONUNBUFFERED="1"))
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"hil up failed ({r.returncode}): {r.stderr.strip()[-500:]}")
    return json.loads(r.stdout)["timing"], wall


def lockstep_rates(short_s: float, long_s: float, pairs: int, workdir: Path,
                   baseline: Path | None = None) -> dict:
    """Steps per second with and without recording, from ``pairs`` alternating pairs of runs
    (with ``baseline``, a source tree: its recorded runs too, in the same alternation).

    Three figures, medians over the pairs:

    * ``steps_per_s``: the control loop's own rate, ticks / the controller's loop wall time
      (``timing.wall_s`` of the long run): what recording costs while the session runs;
    * ``session_steps_per_s``: from the process wall clock of ``hil up``, ``(ticks_long -
      ticks_short) / (wall_long - wall_short)`` (start-up cancels out; the end-of-session
      flush and the merge of the two processes' recordings, which grow with the length,
      are included);
    * the typical step from the controller's medians (``p50 compute + p50 round trip``: a
      lockstep tick is its compute time plus the round trip to the plant), which
      background load barely moves.
    """
    labels = ("plain", "recorded") + (("baseline",) if baseline is not None else ())
    loop: dict = {k: [] for k in labels}
    wall: dict = {k: [] for k in labels}
    typical: dict = {k: [] for k in labels}
    for _ in range(pairs):
        for label in labels:
            runs = []
            for dur in (short_s, long_s):
                path = (workdir / f"bench-{label}-{dur:g}.rrd" if label != "plain" else None)
                runs.append(_hil_up(dur, path, baseline if label == "baseline" else REPO))
            (t1, w1), (t2, w2) = runs
            loop[label].append(t2["ticks"] / t2["wall_s"])
            wall[label].append((t2["ticks"] - t1["ticks"]) / (w2 - w1) if w2 > w1 else float("nan"))
            typical[label].append(t2["compute_us"]["p50"] + t2["rtt_us"]["p50"])

    def slower(d: dict, label: str = "recorded") -> list[float]:
        return [100.0 * (1.0 - r / p) for p, r in zip(d["plain"], d[label])]

    over_loop, over_wall = slower(loop), slower(wall)
    over_typ = [100.0 * (r / p - 1.0) for p, r in zip(typical["plain"], typical["recorded"])]
    med = statistics.median
    extra = {}
    if baseline is not None:
        extra["baseline"] = {
            "tree": str(baseline),
            "steps_per_s_recorded": round(med(loop["baseline"]), 1),
            "overhead_pct": round(med(slower(loop, "baseline")), 1),
            "overhead_pct_each": [round(x, 1) for x in slower(loop, "baseline")],
            "session_steps_per_s_recorded": round(med(wall["baseline"]), 1),
            "session_overhead_pct": round(med(slower(wall, "baseline")), 1),
            "typical_step_us_recorded": round(med(typical["baseline"]), 1)}
    return {"steps_per_s": round(med(loop["plain"]), 1),
            "steps_per_s_recorded": round(med(loop["recorded"]), 1),
            "overhead_pct": round(med(over_loop), 1),
            "overhead_pct_each": [round(x, 1) for x in over_loop],
            "session_steps_per_s": round(med(wall["plain"]), 1),
            "session_steps_per_s_recorded": round(med(wall["recorded"]), 1),
            "session_overhead_pct": round(med(over_wall), 1),
            "typical_step_us": round(med(typical["plain"]), 1),
            "typical_step_us_recorded": round(med(typical["recorded"]), 1),
            "typical_overhead_pct": round(med(over_typ), 1),
            "runs_s": [short_s, long_s], "pairs": pairs, **extra}


def run_recording_bench(quick: bool = False, workdir: str | Path | None = None,
                        baseline: str | Path | None = None, pairs: int | None = None) -> dict:
    """All recording figures as one dict (``quick``: short runs, one pair, ~12 s)."""
    from hil.replay import check
    from hil_recording.reader import read_session

    short_s, long_s, default_pairs = (0.5, 1.5, 1) if quick else (2.0, 10.0, 5)
    pairs = pairs or default_pairs
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="hil-bench-recording-")
        workdir = tmp.name
    workdir = Path(workdir)
    try:
        out: dict = {"hook_us": hook_cost_us(5000 if quick else 20000)}
        out["writer_us"] = out["hook_us"].pop("writer")
        out["lockstep"] = lockstep_rates(short_s, long_s, pairs, workdir,
                                         Path(baseline).resolve() if baseline else None)
        rec_path = workdir / f"bench-recorded-{long_s:g}.rrd"
        size = rec_path.stat().st_size
        out["recording_bytes"] = size
        out["bytes_per_sim_minute"] = int(round(size / (long_s / 60.0)))
        out["raw_bytes_per_sim_minute"] = int(round(raw_bytes_per_tick(500 if quick else 3000)
                                                    * 60_000))
        rec = read_session(rec_path)
        t0 = time.perf_counter()
        result = check(rec)
        out["check"] = {"ok": result["ok"], "ticks": result["ticks"],
                        "ticks_per_s": result["ticks_per_s"],
                        "elapsed_s": round(time.perf_counter() - t0, 3)}
        t0 = time.perf_counter()
        read_session(rec_path)
        out["read_s"] = round(time.perf_counter() - t0, 3)
        out["check_ticks_per_s"] = result["ticks_per_s"]
        out["target_overhead_pct"] = 10.0
        out["meets_target"] = bool(out["lockstep"]["overhead_pct"] <= 10.0)  # the loop's own rate
        out["machine"] = {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                          "numpy": np.__version__}
        return out
    finally:
        if tmp is not None:
            tmp.cleanup()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.bench.recording",
                                description="Recording overhead, size and replay speed (JSON).")
    p.add_argument("--quick", action="store_true", help="short runs, one repeat")
    p.add_argument("--baseline", metavar="DIR", help="the source tree of another build (e.g. "
                   "git archive main | tar -x -C DIR): its recorded runs alternate with this "
                   "build's")
    p.add_argument("--pairs", type=int, help="alternating pairs of runs (default 5; quick 1)")
    args = p.parse_args(argv)
    print(json.dumps(run_recording_bench(quick=args.quick, baseline=args.baseline,
                                         pairs=args.pairs), indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
