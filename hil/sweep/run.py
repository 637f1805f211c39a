"""One sweep run, on whichever process executes it (a local pool worker or a Dask worker).

A run is a deterministic in-process lockstep session (``hil.runners.inprocess.run_lockstep``: the
plant and firmware cores through the wire codec, no sockets) of the base config with the
run's overrides; with ``link.faults`` set it is a simulated-realtime session through the
fault models (``hil.runners.inprocess_rt``). It returns the ``hil up --json`` report of that session, or the error that
stopped it: nothing a run does raises out of :func:`execute`, so one bad run never stops a
sweep. Everything here is plain data so that it pickles to any worker that has this package.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hil_config.schema as C
from hil_timing.stats import LatencyStats

from hil import report as R


@dataclass(frozen=True)
class RunTask:
    run_id: int
    base: dict                       # C.to_dict of the base config
    overrides: dict[str, Any]        # applied in order (a variant's, then the run's)
    timeout_s: float | None = None   # wall-clock budget of the run


@dataclass
class RunResult:
    run_id: int
    status: str                      # "ok" | "failed"
    error: str = ""
    wall_s: float = 0.0
    report: dict = field(default_factory=dict)


class RunTimeout(Exception):
    pass


def _where(exc: BaseException) -> str:
    """' (at controller_target/law.py:42)': the innermost frame in this project's code."""
    root = Path(__file__).resolve().parents[2]
    for fs in reversed(traceback.extract_tb(exc.__traceback__)):
        p = Path(fs.filename).resolve()
        if root in p.parents and ".venv" not in p.parts:
            return f" (at {p.relative_to(root)}:{fs.lineno})"
    return ""


def describe(exc: BaseException) -> str:
    """One line: the error, what it was, and for an unexpected one where it happened."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, (C.ConfigError, RunTimeout)):
        return text
    return f"{type(exc).__name__}: {text}{_where(exc)}"


def run_config(task: RunTask) -> C.Config:
    """The run's effective config: the base with the task's overrides (joint indices 1-based,
    per-joint keys still at the robot default start from the robot's vector)."""
    from hil.scenarios.assemble import robot_joint_defaults

    cfg = C.from_dict(task.base)
    if not task.overrides:
        return cfg
    defaults = robot_joint_defaults(cfg)
    return C.with_overrides(cfg, task.overrides, len(defaults["controller.kp"]), defaults)


def inprocess_report(pair, ticks: int) -> dict:
    """The ``hil up --json`` report of an in-process run (the stepped plant/controller pair).

    Timing: the tick count; release lateness, round trip and compute time are not measurable
    without the executive's clock (their summaries are empty, values null).
    """
    cfg = pair.cfg
    fw = pair.firmware
    rep = fw.report()
    empty = LatencyStats().summary_us()
    rep["timing"] = {"ticks": ticks, "overruns": 0, "lateness_us": dict(empty),
                     "compute_us": dict(empty), "rtt_us": dict(empty),
                     "stale_ticks": fw.stale_ticks, "reconnects": 0}
    rep["duration_s"] = round(fw.t_s + cfg.controller.period_s, 6) if ticks else 0.0
    rep["exit"] = "ok"
    rep["exit_detail"] = getattr(pair, "exit_detail", "") or (
        "duration reached" if cfg.scenario.duration_s > 0 else "scenario done")
    link = getattr(pair, "link_stats", None)
    out = R.merge(rep, None, mode="lockstep" if link is None else "realtime-sim",
                  scenario=cfg.scenario.name)
    if link is not None:   # link.faults: a simulated-realtime run through the fault models
        from dataclasses import asdict
        out["link"] = {"faults": list(cfg.link.faults), **asdict(link)}
        out["timing"]["watchdog_trips"] = link.watchdog_trips
    return out


# the old name, for hil_tests/hil/test_inprocess_rt.py until its room moves to the new one
session_report = inprocess_report


def execute(task: RunTask) -> RunResult:
    """Run one task; never raises (except KeyboardInterrupt / SystemExit)."""
    from hil.runners.inprocess_rt import run_session

    t0 = time.perf_counter()
    deadline = None if not task.timeout_s else t0 + task.timeout_s
    ticks = 0

    def on_step(k, state, cmd):
        nonlocal ticks
        ticks = k + 1
        if deadline is not None and (k & 63) == 0 and time.perf_counter() > deadline:
            raise RunTimeout(f"timed out: still running after {task.timeout_s:g} s wall clock "
                             f"(--run-timeout), at t = {(k + 1) * period:.3f} s simulated")

    try:
        cfg = run_config(task)
        period = cfg.controller.period_s
        pair = run_session(cfg, on_step=on_step)
        rep = inprocess_report(pair, ticks)
    except Exception as exc:  # noqa: BLE001 - a run's failure is data, not a crash
        return RunResult(task.run_id, "failed", describe(exc), time.perf_counter() - t0)
    return RunResult(task.run_id, "ok", "", time.perf_counter() - t0, rep)


def worker_info() -> dict:
    """What a Dask worker runs (checked before a sweep is submitted to it)."""
    import sys

    from hil import __version__
    return {"hil": __version__, "python": sys.version.split()[0]}
