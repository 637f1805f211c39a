"""The engine of ``hil sweep`` (the verb is :mod:`hil.commands.sweep`): a spec resolved into
runs (:func:`plan`), the runs dispatched to a local pool or a Dask cluster with the table
written as results arrive (:func:`run_plan`), ``--resume`` of an earlier table
(:func:`resumed_rows`) and the progress line. A run is one deterministic in-process
lockstep session (:mod:`hil.sweep.run`); the table is :mod:`hil.sweep.table`.
"""

from __future__ import annotations

import copy
import math
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

import hil_config.schema as C
from hil.sweep import table as T
from hil.errors import UserError
from hil.scenarios.assemble import effective_config
from hil.status_line import StatusLine
from hil.sweep.backends import DaskCluster, LocalPool, backstop_s, default_workers, dispatch
from hil.sweep.run import RunResult, RunTask
from hil.sweep.spec import VARIANT, Spec, add_variants, check_spec, parse_grid_item

DEFAULT_TIMEOUT_S = 600.0
FLUSH_S = 2.0          # the table on disk is at most this old while a sweep runs


# ---------------------------------------------------------------- progress
class Progress:
    """``12/40 runs, 1 failed [######....] 3.1 runs/s, ETA 0:08`` on a terminal, else nothing."""

    def __init__(self, total: int, stream: TextIO | None = None, *, enabled: bool | None = None):
        self.line = StatusLine(stream, enabled=enabled)
        self.total = total
        self.done = 0
        self.failed = 0
        self.t0 = time.monotonic()
        self.last = 0.0

    def add(self, failed: bool) -> None:
        self.done += 1
        self.failed += failed
        self.draw(force=True)

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        if not self.line.enabled or (not force and now - self.last < 0.25):
            return
        self.last = now
        frac = self.done / self.total if self.total else 1.0
        elapsed = now - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else math.nan
        self.line.show(f"  {self.done}/{self.total} runs, {self.failed} failed "
                       f"[{'#' * int(round(24 * frac)):<24}] {rate:.2f} runs/s, ETA {_clock(eta)}")

    def clear(self) -> None:
        self.line.clear()


def _clock(s: float) -> str:
    if math.isnan(s):
        return "-"
    s = int(round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


# ---------------------------------------------------------------- the sweep
@dataclass
class Plan:
    """A spec resolved against its base config: the tasks, and how to tabulate them."""

    spec: Spec
    cfg: C.Config
    n_joints: int
    tasks: list[RunTask]
    values: dict[int, dict[str, Any]]    # run id -> swept values (the table's axis columns)
    variants: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def columns(self) -> list[str]:
        return T.columns(self.spec.axes, self.n_joints)


def plan(spec: Spec, *, config: str | None = None, scenario: str | None = None,
         duration_s: float | None = None, fixed: dict[str, Any] | None = None,
         run_timeout_s: float | None = None) -> Plan:
    """Resolve the base config (the spec's, with these arguments over it) and the runs."""
    spec = copy.deepcopy(spec)
    base = spec.base
    base.config = config if config is not None else base.config
    base.scenario = scenario if scenario is not None else base.scenario
    base.duration_s = duration_s if duration_s is not None else base.duration_s
    base.set = {**base.set, **(fixed or {})}
    overrides = dict(base.set)
    if base.duration_s is not None:
        overrides["scenario.duration_s"] = base.duration_s
    cfg, variants = effective_config(base.config, base.scenario, overrides)
    from hil.scenarios.assemble import robot_joint_defaults
    n = len(robot_joint_defaults(cfg)["controller.kp"])
    add_variants(spec, variants)
    check_spec(spec, n)
    by_name = {v.name: dict(v.overrides) for v in variants}
    base_dict = C.to_dict(cfg)
    timeout = DEFAULT_TIMEOUT_S if run_timeout_s is None else run_timeout_s
    tasks, values = [], {}
    for r in spec.runs:
        ov = dict(r.values)
        variant = ov.pop(VARIANT, None)
        ov = {**by_name.get(variant, {}), **ov}
        tasks.append(RunTask(r.run_id, base_dict, ov, timeout or None))
        values[r.run_id] = dict(r.values)
    _check_link_faults(tasks)
    return Plan(spec, cfg, n, tasks, values, by_name)


def check_grid_values(p: Plan, grid: list[str]) -> None:
    """A ``--grid`` value that the config refuses on its own (a word for a gain, an unknown
    mode) is bad usage: one message before anything runs, not a failed run each."""
    from hil.scenarios.assemble import robot_joint_defaults
    defaults = robot_joint_defaults(p.cfg)
    for item in grid:
        key, values = parse_grid_item(item)
        for value in values:
            try:
                C.with_overrides(p.cfg, {key: value}, p.n_joints, defaults)
            except C.ConfigError as exc:
                raise UserError(f"--grid {key}: value {value!r} is refused: {exc}") from None


def _check_link_faults(tasks: list[RunTask]) -> None:
    """A bad ``link.faults`` spec is one message before anything runs, not a failed run each
    (only that key is checked here: another bad swept value fails just its own runs)."""
    from hil.faults.config import fault_set
    seen: set = set()
    for t in tasks:
        faults = t.overrides.get("link.faults", t.base.get("link", {}).get("faults"))
        if not faults or repr(faults) in seen:
            continue
        seen.add(repr(faults))
        try:
            fault_set(C.from_dict({"link": {"faults": faults}}))
        except (UserError, C.ConfigError) as exc:
            raise UserError(f"run {t.run_id}: {exc}") from None


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    return a == b


def resumed_rows(p: Plan, path: Path, retry_failed: bool) -> dict[int, dict]:
    """The rows of an earlier run of the same sweep in ``path`` that need not run again."""
    if not path.exists():
        return {}
    cols, rows = T.read(path)
    where = f"--resume: {str(path)!r}"
    if T.axis_columns(cols) != p.spec.axes:
        raise UserError(f"{where} sweeps {', '.join(T.axis_columns(cols)) or 'nothing'}, this "
                        f"sweep {', '.join(p.spec.axes)}: it comes from another sweep; choose "
                        "another --out, or drop --resume to overwrite it")
    if T.n_joints_of(cols) != p.n_joints:
        raise UserError(f"{where} has {T.n_joints_of(cols)} joints, this sweep's robot "
                        f"{p.n_joints}; choose another --out")
    keep = {}
    for r in rows:
        rid = r["run_id"]
        if rid not in p.values:
            raise UserError(f"{where} has run {rid}, which this sweep does not have (it has "
                            f"{len(p.values)} runs): it comes from another sweep; choose "
                            "another --out, or drop --resume to overwrite it")
        for k, v in p.values[rid].items():
            if not _same(r.get(k), v):
                raise UserError(f"{where}: run {rid} has {k}={T.cell_text(r.get(k))}, this sweep "
                                f"{k}={T.cell_text(v)}: it comes from another sweep (or another "
                                "--seed); choose another --out, or drop --resume to overwrite it")
        if r["status"] == "ok" or (r["status"] == "failed" and not retry_failed):
            keep[rid] = r
    return keep


@dataclass
class SweepResult:
    """What :func:`run_plan` did: the table's rows, how many ran, how many a --resume kept."""

    rows: list[dict]
    ran: int
    skipped: int
    elapsed_s: float
    interrupted: bool
    where: str


def run_plan(p: Plan, out: Path, *, workers: int | None = None, dask: str | None = None,
            resume: bool = False, retry_failed: bool = False, progress: Progress | None = None,
            on_result: Callable[[RunResult], None] | None = None) -> SweepResult:
    """Run the plan's tasks (those not already in ``out`` with ``resume``), writing the table
    to ``out`` as results arrive and at the end, also when interrupted (Ctrl-C, SIGTERM)."""
    T.format_for(out)
    rows = resumed_rows(p, out, retry_failed) if resume else {}
    todo = [t for t in p.tasks if t.run_id not in rows]
    cols = p.columns
    t0 = time.monotonic()
    last_write = -math.inf
    progress = progress or Progress(len(todo), enabled=False)
    progress.total = len(todo)

    def got(res: RunResult) -> None:
        nonlocal last_write
        rows[res.run_id] = T.row(res, p.values[res.run_id], p.n_joints)
        progress.add(res.status != "ok")
        if on_result is not None:
            on_result(res)
        if time.monotonic() - last_write >= FLUSH_S:
            T.write(out, list(rows.values()), cols)
            last_write = time.monotonic()

    interrupted = False
    where = "nothing"
    backend = None
    if todo:
        n = default_workers() if workers is None else workers
        backend = DaskCluster(dask, n) if dask else LocalPool(min(n, len(todo)))
        where = backend.describe()
    previous = signal.signal(signal.SIGTERM, _sigterm) if _main_thread() else None
    try:
        if backend is not None:
            dispatch(backend, todo, got, backstop=backstop_s(todo[0].timeout_s),
                     on_poll=progress.draw)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        progress.clear()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        try:
            if backend is not None:
                backend.close(kill=interrupted)
        finally:
            T.write(out, list(rows.values()), cols)
    ran = sum(1 for t in todo if t.run_id in rows)
    return SweepResult(sorted(rows.values(), key=lambda r: r["run_id"]), ran,
                   len(p.tasks) - len(todo), time.monotonic() - t0, interrupted, where)


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def _sigterm(signum, frame):
    raise KeyboardInterrupt
