"""``hil sweep``: many deterministic lockstep runs of one base config, one results table.

Which runs: a spec file (``hil sweep seed-kp``, ``hil sweep my.toml``: a [grid], a list of
[[run]]s or [random] samples; docs/sweeps.md) or ``--grid KEY=V1,V2,...`` flags (their
cartesian product). Each run is the in-process lockstep session of the base config
(``--config``, ``--scenario``, ``--duration``, ``--set``) with the run's overrides, and
gives the ``hil up --json`` report; the table (``--out``: .csv, .parquet or .json) has one
row per run with the swept values and the report's figures. Runs execute on a local process
pool (``--workers``) or on a Dask cluster (``--dask tcp://HOST:8786``, or ``--dask local``).
"""

from __future__ import annotations

import argparse
import copy
import math
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, TextIO

import hil_config.schema as C
from hil.sweep import table as T
from hil.errors import UserError
from hil.scenarios.assemble import effective_config, parse_set, scenario_names
from hil.status_line import StatusLine
from hil.sweep.backends import DaskCluster, LocalPool, backstop_s, default_workers, dispatch
from hil.sweep.run import RunResult, RunTask
from hil.sweep.spec import (VARIANT, Spec, add_grid, add_variants, check_spec, find_spec,
                         inline_spec, load_spec, parse_grid_item, spec_names)

DEFAULT_TIMEOUT_S = 600.0
DEFAULT_FIGURE = "rmse_rad_max"
FLUSH_S = 2.0          # the table on disk is at most this old while a sweep runs
SHOWN_ROWS = 40        # the summary printed on stdout lists at most this many runs


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="parameter sweep: many lockstep runs, one results table",
        description=__doc__.split("\n\n", 1)[1] + "\n\nExamples:\n"
        "  hil sweep seed-kp --plot kp.png              # the seed's Kp sweep, bar chart\n"
        "  hil sweep --grid controller.kp[2]=80,100,120 --grid link.delay_ms=0,10,20 "
        "--duration 2 --plot heat.png\n"
        "  hil sweep my.toml --dask tcp://scheduler:8786 --out results.parquet\n"
        "  hil sweep --out results.csv --best rmse_rad_j1   # read a table, print the best run\n\n"
        "Exit status: 0 every run finished, 1 a run failed (see the table's error column), "
        "2 bad usage, 130 interrupted (the finished runs are in the table; --resume).",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("spec", nargs="?", metavar="SPEC",
                   help=f"sweep spec: a TOML file or a built-in one ({', '.join(spec_names())})")
    what = p.add_argument_group("what to run")
    what.add_argument("--grid", action="append", metavar="KEY=V1,V2,...",
                      help="sweep a config key over values (repeatable: cartesian product); "
                           "KEY=START:STOP:STEP for a range, e.g. --grid controller.kp[2]=80,100,120")
    what.add_argument("--set", action="append", metavar="KEY=VALUE",
                      help="fix a config key for every run, e.g. --set link.delay_ms=5")
    what.add_argument("--config", metavar="FILE", help="base session config (hil config --dump)")
    what.add_argument("--scenario", metavar="NAME|FILE",
                      help=f"base scenario ({', '.join(scenario_names())}) or a TOML file; its "
                           "[[variant]]s become one more swept axis")
    what.add_argument("--duration", type=float, metavar="S",
                      help="simulated length of each run (0 = until the scenario ends)")
    what.add_argument("--seed", type=int, metavar="N", help="seed of a [random] spec's samples")
    what.add_argument("--samples", type=int, metavar="N", help="number of a [random] spec's samples")
    what.add_argument("--dry-run", action="store_true", help="list the runs, run nothing")
    how = p.add_argument_group("where to run")
    how.add_argument("--workers", type=int, metavar="N",
                     help=f"local worker processes (default: the cores, here {default_workers()}); "
                          "with --dask local, the cluster's workers")
    how.add_argument("--dask", metavar="ADDRESS",
                     help="run on a Dask cluster: tcp://HOST:8786, or 'local' for a LocalCluster "
                          "(needs the cluster extra: pip install 'hil-workbench[cluster]')")
    how.add_argument("--local", action="store_true", help="use the local pool even if the spec "
                     "has a [dask] section")
    how.add_argument("--run-timeout", type=float, metavar="S",
                     help=f"wall-clock limit of one run; past it the run is recorded as failed "
                          f"(default {DEFAULT_TIMEOUT_S:g} s; 0 = none)")
    out = p.add_argument_group("results")
    out.add_argument("--out", metavar="FILE", help="results table: .csv, .parquet or .json "
                     "(default: none kept; the summary is printed)")
    out.add_argument("--resume", action="store_true", help="keep the runs already in --out and "
                     "run only the others")
    out.add_argument("--retry-failed", action="store_true", help="with --resume, run the failed "
                     "runs again too")
    out.add_argument("--plot", metavar="PNG", help="bar chart (one swept key) or heat map (two) "
                     "of --metric")
    out.add_argument("--metric", metavar="FIGURE", help="figure to plot and list (default: the "
                     f"spec's metric, else {DEFAULT_FIGURE}); e.g. rmse_rad_j1, ss_err_rad_mean")
    out.add_argument("--best", metavar="FIGURE", help="print the run with the smallest |FIGURE| "
                     "as overrides (rmse_rad = its worst joint; _j2, _max, _mean variants)")
    p.set_defaults(func=run)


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


def _check_grid_values(p: Plan, grid: list[str]) -> None:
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
    from hil.runners.inprocess_rt import fault_set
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
class Outcome:
    rows: list[dict]
    ran: int
    skipped: int
    elapsed_s: float
    interrupted: bool
    where: str


def run_plan(p: Plan, out: Path, *, workers: int | None = None, dask: str | None = None,
            resume: bool = False, retry_failed: bool = False, progress: Progress | None = None,
            on_result: Callable[[RunResult], None] | None = None) -> Outcome:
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
    return Outcome(sorted(rows.values(), key=lambda r: r["run_id"]), ran,
                   len(p.tasks) - len(todo), time.monotonic() - t0, interrupted, where)


def _main_thread() -> bool:
    import threading
    return threading.current_thread() is threading.main_thread()


def _sigterm(signum, frame):
    raise KeyboardInterrupt


# ---------------------------------------------------------------- output
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    return T.cell_text(v) if not isinstance(v, str) else v


def summary_table(rows: list[dict], axes: list[str], figure: str) -> str:
    cols = ["run", *axes, "status", figure]
    cells = [[str(r["run_id"]), *(_fmt(r.get(a)) for a in axes), r["status"], _fmt(r.get(figure))]
             for r in rows[:SHOWN_ROWS]]
    widths = [max(len(c), *(len(line[i]) for line in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in cells]
    if len(rows) > SHOWN_ROWS:
        lines.append(f"... {len(rows) - SHOWN_ROWS} more runs in the table")
    failed = [r for r in rows if r["status"] != "ok"]
    for r in failed[:5]:
        lines.append(f"run {r['run_id']} failed: {r['error']}")
    if len(failed) > 5:
        lines.append(f"... {len(failed) - 5} more failed runs (the table's error column)")
    return "\n".join(lines)


def best_text(rows: list[dict], axes: list[str], figure: str, variants: dict[str, dict]) -> str:
    """The best run as ``KEY=VALUE`` lines (a variant as its overrides), after a # header."""
    top, tripped = T.best(rows, figure)
    note = f" ({tripped} runs that ended in ESTOP/SAFE_STOP left out)" if tripped else ""
    if top is None:
        raise UserError(f"--best {figure}: no finished run has a value of it{note}")
    values = {k: top[k] for k in axes}
    lines = [f"# best of {sum(1 for r in rows if r['status'] == 'ok')} finished runs by "
             f"{figure} = {_fmt(top[figure])}: run {top['run_id']}{note}"]
    if VARIANT in values:
        name = values.pop(VARIANT)
        lines.append(f"# scenario variant {name!r}:")
        lines += T.overrides_text(variants.get(name, {}))
    lines += T.overrides_text(values)
    return "\n".join(lines)


def _title(name: str, cfg: C.Config | None) -> str:
    if cfg is None:
        return name
    d = cfg.scenario.duration_s
    return (f"{name}: scenario {cfg.scenario.name!r}, "
            f"{'whole scenario' if not d else f'{d:g} s'}, lockstep")


def _figures(args: argparse.Namespace, default: str, cols: list[str]) -> tuple[str, str | None]:
    """(figure to plot and list, figure for --best), checked before anything runs."""
    return (T.resolve_figure(args.metric or default, cols),
            T.resolve_figure(args.best, cols) if args.best else None)


def _report(rows: list[dict], axes: list[str], args: argparse.Namespace, figures: tuple,
            title: str, variants: dict) -> None:
    figure, best_figure = figures
    if args.plot:
        from hil.sweep.plot import plot
        plot(Path(args.plot), rows, axes, figure, title)
        print(f"plot: {args.plot}")
    if best_figure:
        print(best_text(rows, axes, best_figure, variants))


def run(args: argparse.Namespace) -> int:
    if not args.spec and not args.grid:
        if not (args.best or args.plot):
            raise UserError("nothing to sweep: give a spec (a TOML file or one of "
                            f"{', '.join(spec_names())}) or --grid KEY=V1,V2,...; or --out FILE "
                            "with --best/--plot to look at an earlier sweep")
        if not args.out:
            raise UserError("--best/--plot without a spec or --grid read an earlier table: "
                            "give it with --out FILE")
        cols, rows = T.read(Path(args.out))
        _report(rows, T.axis_columns(cols), args, _figures(args, DEFAULT_FIGURE, cols),
                _title(Path(args.out).stem, None), {})
        return 0
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: expected at least 1 (default: the core count)")
    if args.samples is not None and args.samples < 1:
        raise UserError(f"--samples {args.samples}: expected at least 1")
    if args.run_timeout is not None and args.run_timeout < 0:
        raise UserError(f"--run-timeout {args.run_timeout:g}: expected seconds >= 0 (0 = none)")
    if args.resume and not args.out:
        raise UserError("--resume needs the table of the earlier sweep: give it with --out FILE")
    if args.spec:
        spec = load_spec(find_spec(args.spec), seed=args.seed, samples=args.samples)
        spec = add_grid(spec, args.grid or [])
    else:
        spec = inline_spec(args.grid)
    p = plan(spec, config=args.config, scenario=args.scenario, duration_s=args.duration,
             fixed=parse_set(args.set),
             run_timeout_s=args.run_timeout if args.run_timeout is not None else spec.run_timeout_s)
    _check_grid_values(p, args.grid or [])
    spec = p.spec
    figures = _figures(args, spec.metric or DEFAULT_FIGURE, p.columns)
    if args.plot:
        from hil.sweep.plot import check_plottable
        check_plottable(spec.axes)
    if args.dry_run:
        print(f"{spec.name}: {len(p.tasks)} runs ({spec.kind}) of scenario "
              f"{p.cfg.scenario.name!r}")
        for t in p.tasks:
            print(f"  run {t.run_id}: " + " ".join(T.overrides_text(p.values[t.run_id])))
        return 0
    dask = None if args.local else (args.dask or spec.dask)
    progress = Progress(len(p.tasks))
    with tempfile.TemporaryDirectory(prefix="hil-sweep-") as tmp:
        # no --out: the table lives only as long as the sweep (nothing lands in the cwd)
        out = Path(args.out) if args.out else Path(tmp) / f"{spec.name}.csv"
        res = run_plan(p, out, workers=args.workers, dask=dask, resume=args.resume,
                       retry_failed=args.retry_failed, progress=progress)
    if not args.out:
        out = "not kept (--out FILE keeps it)"
    rows = res.rows
    failed = sum(1 for r in rows if r["status"] != "ok")
    head = f"{spec.name}: {len(rows)} of {len(p.tasks)} runs, {failed} failed; "
    head += (f"ran {res.ran} on {res.where} in {res.elapsed_s:.1f} s" if res.ran or not res.skipped
             else "nothing to run")
    if res.skipped:
        head += f", {res.skipped} already in the table (--resume)"
    print(head + f"; table: {out}")
    if res.interrupted:
        print(f"hil sweep: interrupted after {len(rows)} of {len(p.tasks)} runs; "
              + (f"they are in {out}: run the same command with --resume to finish" if args.out
                 else "give --out FILE to keep finished runs and --resume them"), file=sys.stderr)
        return 130
    print(summary_table(rows, spec.axes, figures[0]))
    _report(rows, spec.axes, args, figures, _title(spec.name, p.cfg), p.variants)
    return 1 if failed else 0
