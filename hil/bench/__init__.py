"""The benchmarks of ``hil bench`` (the verb is :mod:`hil.commands.bench`): how fast and how
steadily the workbench closes the loop. Each ``bench_NAME`` runs several times after a
warm-up and returns the median and the spread (min, max); where a figure is compared, the
baseline runs in the same call and the ratio is in the result. :func:`run_benchmarks` runs a
selection and returns one dict keyed by benchmark name (what ``--json`` prints).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hil.errors import UserError
from hil.runners.launcher import Launcher

BENCHMARKS = ("dynamics", "plant", "codec", "inprocess", "lockstep_tcp", "realtime", "scaling",
              "recording", "proxy", "sweep", "admin")


def _spread(values: list[float], unit: str, digits: int = 3) -> dict:
    return {"median": round(statistics.median(values), digits), "min": round(min(values), digits),
            "max": round(max(values), digits), "runs": len(values), "unit": unit}


def _repeat(fn: Callable[[], float], runs: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        fn()
    return [fn() for _ in range(runs)]


# ----------------------------------------------------------------------------- codec
def bench_codec(quick: bool) -> dict:
    import timeit

    from protocol import CommandFrame, Decoder, FrameKind, StateFrame, encode

    q = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    tau = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    state, cmd = StateFrame(q, tau), CommandFrame(q / 10)
    runs = 3 if quick else 7
    number = 5_000 if quick else 30_000
    out: dict[str, Any] = {}
    for wire in ("raw", "framed"):
        sb, cb = encode(state, wire), encode(cmd, wire)
        ds, dc = Decoder(FrameKind.STATE, 6, wire), Decoder(FrameKind.COMMAND, 6, wire)

        def dec_s():
            ds.feed(sb)
            ds.next_frame()

        def dec_c():
            dc.feed(cb)
            dc.next_frame()

        for name, fn in (("encode_state", lambda: encode(state, wire)),
                         ("encode_command", lambda: encode(cmd, wire)),
                         ("decode_state", dec_s), ("decode_command", dec_c)):
            vals = [timeit.timeit(fn, number=number) / number * 1e6 for _ in range(runs)]
            out[f"{wire}_{name}_us"] = _spread(vals, "us per frame")
    # throughput: many frames in one chunk
    chunk = encode(state) * (2_000 if quick else 20_000)
    d = Decoder(FrameKind.STATE, 6)

    def drain_frames() -> float:
        from protocol import NEED_DATA
        t = time.perf_counter()
        d.feed(chunk)
        while d.next_frame() is not NEED_DATA:
            pass
        return len(chunk) / (time.perf_counter() - t) / 1e6

    def batch_mb_s() -> float:
        t = time.perf_counter()
        d.feed(chunk)
        d.next_batch()
        return len(chunk) / (time.perf_counter() - t) / 1e6

    out["raw_stream_frames_mb_s"] = _spread(_repeat(drain_frames, runs), "MB/s (next_frame)", 1)
    out["raw_stream_batch_mb_s"] = _spread(_repeat(batch_mb_s, runs), "MB/s (next_batch)", 1)
    return out


# ----------------------------------------------------------------------------- plant core
def bench_plant(quick: bool) -> dict:
    """Physics substeps per second of the plant core for the PUMA560: the duties of a
    closed-loop run of the default scenario (the arm moving, drives on) replayed into a
    fresh plant, one substep per call as the realtime physics thread steps and one 1 ms
    control period (5 substeps) per call as lockstep steps; both integrators."""
    from hil_config.schema import from_dict
    from hil.runners.inprocess import make_cores, run_lockstep
    runs = 3 if quick else 7
    duration_s = 0.5 if quick else 2.0
    out: dict[str, Any] = {}
    for integ in ("semi_implicit_euler", "rk4"):
        cfg = from_dict({"plant": {"integrator": integ}})
        duties: list[np.ndarray] = []
        run_lockstep(cfg, duration_s, on_step=lambda k, frame, cmd: duties.append(cmd.duty))
        T = cfg.controller.period_s
        h = 1.0 / cfg.plant.physics_rate_hz
        per = int(round(T / h))
        for label, dt, calls in (("per_substep", h, per), ("per_period", T, 1)):
            def one() -> float:
                plant = make_cores(cfg).plant
                plant.set_drives(True)
                step = plant.step
                t = time.perf_counter()
                for d in duties:
                    for _ in range(calls):
                        step(d, dt)
                return len(duties) * per / (time.perf_counter() - t)
            out[f"{integ}_{label}_substeps_per_s"] = _spread(_repeat(one, runs), "substeps/s", 0)
    out["target_substeps_per_s"] = 50_000
    out["note"] = ("per_period: one Plant.step per 1 ms control period (lockstep); per_substep: one "
                   "call per 1/5000 s substep (the realtime physics thread)")
    return out


# ----------------------------------------------------------------------------- in-process
def _inprocess_steps_per_s(cfg, duration_s: float) -> float:
    from hil.runners.inprocess import run_lockstep
    t = time.perf_counter()
    s = run_lockstep(cfg, duration_s)
    return s.firmware.tick_k / (time.perf_counter() - t)


def bench_inprocess(quick: bool) -> dict:
    from hil_config.schema import from_dict
    duration = 0.5 if quick else 3.0
    runs = 3 if quick else 5
    cfg = from_dict({})
    smith = from_dict({"controller": {"smith": {"enabled": True, "delay_s": 0.02}}})
    return {"steps_per_s": _spread(_repeat(lambda: _inprocess_steps_per_s(cfg, duration), runs),
                                   "control steps/s (plant core + firmware core, 5 physics "
                                   "substeps each, through the codec)", 0),
            "steps_per_s_smith_on": _spread(_repeat(lambda: _inprocess_steps_per_s(smith, duration),
                                                    runs), "control steps/s", 0)}


# ----------------------------------------------------------------------------- two processes
def _two_programs(overrides: dict, workdir: Path, duration_s: float) -> dict:
    """plant + controller processes (no hil up overhead in the figure): the controller report,
    with the plant's statistics under ``plant``."""
    from hil.scenarios.assemble import effective_config, write_config
    o = {"link.port": 0, "link.admin_port": 0, "scenario.duration_s": duration_s, **overrides}
    cfg, _ = effective_config(None, None, o)
    workdir.mkdir(parents=True, exist_ok=True)
    cfg_path = write_config(cfg, workdir / "bench.toml")
    launcher = Launcher(cfg_path, workdir, plant_args=["--log-level", "warning"],
                        controller_args=["--no-admin", "--log-level", "warning"])
    launcher.start()
    res = launcher.wait(timeout_s=600)
    if res.failure or res.controller_report is None:
        raise UserError(f"benchmark run failed: {res.failure or 'no controller report'}", 1)
    return {**res.controller_report, "plant": res.plant_stats or {}}


def _baseline_steps_per_s(steps: int, workdir: Path) -> float:
    port_file = workdir / "baseline.port"
    workdir.mkdir(parents=True, exist_ok=True)
    port_file.unlink(missing_ok=True)
    import subprocess
    plant = subprocess.Popen([sys.executable, "-m", "hil.bench.baseline", "plant", str(port_file)])
    try:
        deadline = time.monotonic() + 30
        while not (port_file.exists() and port_file.read_text()):
            if time.monotonic() > deadline:
                raise UserError("baseline plant did not start", 1)
            time.sleep(0.01)
        out = subprocess.run([sys.executable, "-m", "hil.bench.baseline", "controller",
                              port_file.read_text(), str(steps)], capture_output=True, text=True,
                             timeout=300, check=True)
        return json.loads(out.stdout)["steps_per_s"]
    finally:
        plant.kill()
        plant.wait()


EVERYTHING_ON = {"controller.smith.enabled": True, "controller.smith.delay_s": 0.005}


def bench_lockstep_tcp(quick: bool, workdir: Path) -> dict:
    duration = 1.0 if quick else 5.0
    runs = 1 if quick else 5
    out: dict[str, Any] = {}

    def full(wire: str) -> Callable[[], float]:
        def one() -> float:
            rep = _two_programs({"link.mode": "lockstep", "link.wire": wire, **EVERYTHING_ON},
                           workdir / f"lockstep_{wire}", duration)
            return rep["timing"]["ticks"] / rep["timing"]["wall_s"]
        return one

    base = _repeat(lambda: _baseline_steps_per_s(int(duration * 1000), workdir / "baseline"), runs)
    out["baseline_steps_per_s"] = _spread(base, "round trips/s: minimal two-process loop, "
                                                "blocking sockets, trivial plant and controller", 0)
    for wire in ("raw", "framed"):
        vals = _repeat(full(wire), runs, warmup=0)
        out[f"{wire}_steps_per_s"] = _spread(vals, f"control steps/s, full system, {wire} wire, "
                                                    "everything on", 0)
        out[f"{wire}_ratio_to_baseline"] = round(statistics.median(vals) / statistics.median(base), 3)
    return out


def _realtime_once(duration: float, workdir: Path, extra: dict) -> dict:
    rep = _two_programs({"link.mode": "realtime", "link.wire": "framed", **EVERYTHING_ON,
                    "controller.safety.stale_ticks": 1000, **extra}, workdir, duration)
    t, p = rep["timing"], rep["plant"]
    return {"overrides": extra, "ticks": t["ticks"], "overruns": t["overruns"],
            "release_lateness_us": t["lateness_us"], "compute_us": t["compute_us"],
            "loop_latency_us": t["rtt_us"],
            "plant_physics_lateness_us": p.get("physics_lateness_us"),
            "plant_state_send_lateness_us": p.get("send_lateness_us"),
            "state_frames_dropped": p.get("state_frames_dropped")}


def bench_realtime(quick: bool, workdir: Path) -> dict:
    """The default pacing (the plant's physics thread keeps its core, the controller sleeps
    to 100 us before each release), then the controller keeping its core as well."""
    duration = 1.0 if quick else 10.0
    out: dict[str, Any] = {"duration_s": duration}
    out.update(_realtime_once(duration, workdir / "realtime", {}))
    out["controller_keeps_core"] = _realtime_once(duration, workdir / "realtime_spin",
                                                  {"controller.wake_spin_s": 1e-3})
    out["note"] = ("loop latency = command sent -> first state frame whose ack shows it applied "
                   "(framed wire); lateness = release time - deadline; the stale-data limit is "
                   "raised so that a VM stall does not end the measurement in SAFE_STOP")
    return out


# ----------------------------------------------------------------------------- scaling
def chain_urdf(n: int) -> str:
    """A planar serial chain of ``n`` revolute pitch joints (y axes), 1 kg links, 1.5 m long."""
    length = 1.5 / n
    links = ['<link name="base"/>']
    joints = []
    for i in range(n):
        links.append(f'''<link name="l{i}"><inertial><origin xyz="0 0 {length / 2}"/><mass value="1.0"/>
<inertia ixx="{length ** 2 / 12 + 1e-4}" iyy="{length ** 2 / 12 + 1e-4}" izz="1e-4" ixy="0" ixz="0" iyz="0"/>
</inertial></link>''')
        parent = "base" if i == 0 else f"l{i - 1}"
        z = 0.0 if i == 0 else length
        axis = "0 1 0"
        joints.append(f'''<joint name="j{i}" type="revolute"><parent link="{parent}"/><child link="l{i}"/>
<origin xyz="0 0 {z}"/><axis xyz="{axis}"/><limit lower="-3" upper="3" effort="200" velocity="10"/>
</joint>''')
    return '<?xml version="1.0"?>\n<robot name="chain">' + "".join(links + joints) + "</robot>\n"


def bench_scaling(quick: bool, workdir: Path) -> dict:
    from hil_config.schema import from_dict
    repo = Path(__file__).resolve().parents[2]
    workdir.mkdir(parents=True, exist_ok=True)
    duration = 0.3 if quick else 1.5
    runs = 2 if quick else 3
    models = [("puma560", "puma560", 6)]
    arm7 = repo / "hil_tests" / "robot_model" / "fixtures" / "arm7.urdf"
    if arm7.exists():
        models.append(("arm7", str(arm7), 7))
    for n in (12, 24) if not quick else (12,):
        p = workdir / f"chain{n}.urdf"
        p.write_text(chain_urdf(n))
        models.append((f"chain{n}", str(p), n))
    joints = []
    for name, model, n in models:
        scen = {} if name == "puma560" else {
            "scenario": {"q0": [0.0] * n, "waypoints": [[0.3] * n, [0.0] * n], "move_s": 0.5,
                         "hold_s": 0.2}}
        cfg = from_dict({"robot": {"model": model}, **scen})
        vals = _repeat(lambda: 1e6 / _inprocess_steps_per_s(cfg, duration), runs)
        joints.append({"model": name, "joints": n, **_spread(vals, "us per control step")})
    # concurrent lockstep sessions on this machine (two processes per session)
    sessions = []
    import concurrent.futures
    for k in ((1, 2) if quick else (1, 2, 4)):
        t0 = time.perf_counter()
        with concurrent.futures.ThreadPoolExecutor(k) as pool:
            reps = list(pool.map(lambda i: _two_programs({"link.mode": "lockstep"}, workdir / f"s{k}_{i}",
                                                    0.5 if quick else 3.0), range(k)))
        total = sum(r["timing"]["ticks"] for r in reps)
        per = [r["timing"]["ticks"] / r["timing"]["wall_s"] for r in reps]
        sessions.append({"sessions": k, "steps_per_s_each_median": round(statistics.median(per)),
                         "steps_per_s_total": round(sum(per)), "ticks": total,
                         "wall_s": round(time.perf_counter() - t0, 2)})
    return {"per_joint_count": joints, "concurrent_sessions": sessions}


def plot_scaling(result: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    pj = result["per_joint_count"]
    urdf = [r for r in pj if r["model"] != "puma560"]
    a.plot([r["joints"] for r in urdf], [r["median"] for r in urdf], "o-",
           label="URDF arms (0.3 rad move)")
    for r in pj:
        a.annotate(r["model"], (r["joints"], r["median"]), textcoords="offset points", xytext=(4, 4))
    puma = [r for r in pj if r["model"] == "puma560"]
    if puma:
        a.plot([puma[0]["joints"]], [puma[0]["median"]], "s", color="C3",
               label="built-in PUMA560 (default scenario)")
    a.set_xlim(left=0)
    a.set_ylim(bottom=0)
    a.legend(loc="lower right")
    a.set_xlabel("joints")
    a.set_ylabel("us per control step (in-process)")
    a.set_title("cost per step vs joint count")
    a.grid(True, alpha=0.3)
    cs = result["concurrent_sessions"]
    b.plot([r["sessions"] for r in cs], [r["steps_per_s_total"] for r in cs], "o-", label="total")
    b.plot([r["sessions"] for r in cs], [r["steps_per_s_each_median"] for r in cs], "s--",
           label="per session")
    b.set_xlabel("concurrent lockstep sessions (2 processes each)")
    b.set_ylabel("control steps/s")
    b.set_title("sessions on a 2-core machine")
    b.legend()
    b.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- others
def bench_dynamics(quick: bool, rtb_python: str | None = None) -> dict:
    from hil.bench.robot_model import run_dynamics_bench
    return run_dynamics_bench(repeats=3 if quick else 9, rtb_python=rtb_python)


def bench_recording(quick: bool) -> dict:
    try:
        from hil.bench.recording import run_recording_bench
    except ImportError as exc:
        raise UserError(f"the recording benchmark is not available: {exc}", 1) from None
    return run_recording_bench(quick=quick)


def bench_proxy(quick: bool) -> dict:
    from hil.bench.faults import run_proxy_bench
    return run_proxy_bench(round_trips=2_000 if quick else 20_000, throughput_s=0.3 if quick else 1.0)


def bench_sweep(quick: bool) -> dict:
    from hil.bench.sweep import run_sweep_bench
    # quick: no Dask LocalCluster (its start-up alone is ~10 s; test_sweep.py runs one)
    return run_sweep_bench(quick=quick, dask=not quick)


def machine() -> dict:
    return {"date": datetime.date.today().isoformat(), "python": platform.python_version(),
            "machine": platform.machine(), "cpus": os.cpu_count(),
            "cpu": _cpu_model(), "platform": platform.platform()}


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def run_benchmarks(names: list[str], *, quick: bool = False, rtb_python: str | None = None,
                   plot: Path | None = None,
                   on_start: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the benchmarks ``names`` in order (``on_start(name)`` before each): the machine and
    each result, with its wall time in ``bench_wall_s``; ``plot`` gets the scaling curves."""
    results: dict[str, Any] = {"machine": machine()}
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        work = Path(tmp)
        table = {
            "dynamics": lambda: bench_dynamics(quick, rtb_python),
            "plant": lambda: bench_plant(quick),
            "codec": lambda: bench_codec(quick),
            "inprocess": lambda: bench_inprocess(quick),
            "lockstep_tcp": lambda: bench_lockstep_tcp(quick, work),
            "realtime": lambda: bench_realtime(quick, work),
            "scaling": lambda: bench_scaling(quick, work),
            "recording": lambda: bench_recording(quick),
            "proxy": lambda: bench_proxy(quick),
            "sweep": lambda: bench_sweep(quick),
            "admin": lambda: __import__("hil.bench.admin", fromlist=["x"]).bench_admin(
                quick, work / "admin"),
        }
        for name in names:
            t0 = time.perf_counter()
            if on_start is not None:
                on_start(name)
            results[name] = table[name]()
            results[name]["bench_wall_s"] = round(time.perf_counter() - t0, 2)
        if plot is not None and "scaling" in results:
            plot_scaling(results["scaling"], plot)
    return results
