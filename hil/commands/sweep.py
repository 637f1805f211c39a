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
import sys
import tempfile
from pathlib import Path
from typing import Any

import hil_config.schema as C
from hil.errors import UserError
from hil.scenarios.assemble import parse_set, scenario_names
from hil.sweep import DEFAULT_TIMEOUT_S, Progress, check_grid_values, plan, run_plan
from hil.sweep import table as T
from hil.sweep.backends import default_workers
from hil.sweep.spec import VARIANT, add_grid, find_spec, inline_spec, load_spec, spec_names

DEFAULT_FIGURE = "rmse_rad_max"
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
    check_grid_values(p, args.grid or [])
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
