"""``hil bench --only admin``: what a flood of ``status`` requests costs the control loop.

The controller runs in this process (firmware, executive, admin endpoint, TCP link) against
a real plant process. Before each measured run the firmware's running metrics and the
executive's latency histograms are advanced by the samples a session of the given length
leaves behind (``history_s`` of simulated running at 1 kHz), so "after 30 minutes" is the
state the structures are in after 30 minutes, without waiting 30 minutes. Then the same
run is measured twice in the same invocation: quiet, and with one admin client sending
``rate_hz`` status requests per second (each one waits for its reply). Reported: loop
ticks/s (lockstep: as fast as the machine allows, so any cost on the loop shows) and the
ratio flooded/quiet, realtime overruns and release lateness, and the status reply time.
"""

from __future__ import annotations

import json
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from hil.runners.launcher import Child, address_of


def _prefill(program, history_s: float) -> None:
    """Advance the accumulators by ``history_s`` of 1 kHz samples (what a run leaves)."""
    fw, st = program.firmware, program.executive.stats
    n = fw.n
    rows = 10_000
    t = np.arange(rows) * 1e-3
    rng = np.random.default_rng(0)
    ref = rng.normal(0, 0.3, (rows, n))
    q = ref + rng.normal(0, 1e-3, (rows, n))
    for _ in range(int(history_s * 1000 // rows)):
        fw.tracking.extend(t, ref, q)
    samples = rng.lognormal(np.log(50e-6), 0.5, int(history_s * 1000))
    for stats in (st.lateness, st.compute, st.rtt):
        stats.add_many(samples)


def flood(host: str, port: int, rate_hz: float, duration_s: float, stop=lambda: False) -> dict:
    """An admin client in its own process (as a real one would be): ``rate_hz`` status
    requests a second for ``duration_s``, each waiting for its reply."""
    period, replies, errors = 1.0 / rate_hz, [], 0
    with socket.create_connection((host, port), timeout=5) as s:
        f = s.makefile("rb")
        t_end = time.perf_counter() + duration_s
        t_next = time.perf_counter()
        while time.perf_counter() < t_end and not stop():
            t0 = time.perf_counter()
            s.sendall(b'{"cmd":"status"}\n')
            line = f.readline()
            if not line:
                break
            replies.append(time.perf_counter() - t0)
            errors += not json.loads(line).get("ok")
            t_next += period
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.perf_counter()
    r = np.array(replies) * 1e6
    return {"status_requests": len(r), "status_errors": errors,
            "status_reply_p50_us": round(float(np.percentile(r, 50)), 1) if len(r) else None,
            "status_reply_p99_us": round(float(np.percentile(r, 99)), 1) if len(r) else None}


def _one_run(cfg, plant_addr, history_s: float, duration_s: float, rate_hz: float | None) -> dict:
    from controller_target.program import Program
    from hil_config.schema import with_flags

    cfg = with_flags(cfg, {"link.host": plant_addr[0], "link.port": plant_addr[1],
                           "link.admin_port": 0})
    program = Program(cfg)
    _prefill(program, history_s)
    ex = program.executive
    proc = None
    if rate_hz:
        proc = subprocess.Popen([sys.executable, "-m", "hil.bench.admin", "127.0.0.1",
                                 str(program.admin.bound_port), str(rate_hz), str(duration_s * 20)],
                                stdout=subprocess.PIPE, text=True)
        time.sleep(0.3)   # the client is connected and flooding before the loop starts
    ticks0 = ex.stats.ticks
    try:
        t0 = time.perf_counter()
        if cfg.link.mode == "lockstep":
            ex.run_lockstep(duration_s)
        else:
            ex.run_realtime(duration_s)
        wall = time.perf_counter() - t0
    finally:
        if proc is not None:
            proc.terminate()
        ex.shutdown()
        program.admin.stop()
        from controller_target import token
        token.remove_token(program.token_path, program.token)
    out = {"ticks_per_s": (ex.stats.ticks - ticks0) / wall, "overruns": ex.stats.overruns,
           "lateness_p99_us": ex.stats.lateness.summary_us()["p99"]}
    if proc is not None:
        text = proc.communicate(timeout=30)[0]
        out.update(json.loads(text.strip().splitlines()[-1]))
    return out


def bench_admin(quick: bool, workdir: Path) -> dict:
    from hil.scenarios.assemble import effective_config, write_config

    histories = (1800.0,) if quick else (60.0, 1800.0)
    duration = {"lockstep": 0.5 if quick else 4.0, "realtime": 0.5 if quick else 3.0}
    runs = 1 if quick else 3
    rate = 1000.0
    out: dict[str, Any] = {"rate_hz": rate, "runs": runs}
    for mode in ("lockstep", "realtime"):
        cfg, _ = effective_config(None, None, {"link.port": 0, "link.mode": mode,
                                               "scenario.duration_s": 0.0})
        workdir.mkdir(parents=True, exist_ok=True)
        cfg_path = write_config(cfg, workdir / f"admin_{mode}.toml")
        plant = Child("plant", "plant_server", ["--config", str(cfg_path), "--log-level", "warning"])
        try:
            addr = address_of(plant.wait_ready())
            for hist in histories:
                quiet = [_one_run(cfg, addr, hist, duration[mode], None) for _ in range(runs)]
                flooded = [_one_run(cfg, addr, hist, duration[mode], rate) for _ in range(runs)]
                med = lambda rows, key: statistics.median(r[key] for r in rows)
                row = {"quiet_ticks_per_s": round(med(quiet, "ticks_per_s")),
                       "flooded_ticks_per_s": round(med(flooded, "ticks_per_s")),
                       "flooded_over_quiet": round(med(flooded, "ticks_per_s")
                                                   / med(quiet, "ticks_per_s"), 3),
                       "status_reply_p50_us": med(flooded, "status_reply_p50_us"),
                       "status_reply_p99_us": med(flooded, "status_reply_p99_us"),
                       "status_requests": int(med(flooded, "status_requests")),
                       "status_errors": int(sum(r["status_errors"] for r in flooded))}
                if mode == "realtime":
                    row.update(quiet_overruns=med(quiet, "overruns"),
                               flooded_overruns=med(flooded, "overruns"),
                               quiet_lateness_p99_us=med(quiet, "lateness_p99_us"),
                               flooded_lateness_p99_us=med(flooded, "lateness_p99_us"))
                out[f"{mode}_after_{int(hist)}s"] = row
        finally:
            plant.stop()
    return out


def _main(argv: list[str]) -> None:
    host, port, rate, duration = argv
    stopped = []
    signal.signal(signal.SIGTERM, lambda *_: stopped.append(True))
    print(json.dumps(flood(host, int(port), float(rate), float(duration), lambda: bool(stopped))),
          flush=True)


if __name__ == "__main__":
    _main(sys.argv[1:])
