"""``hil bench``: how fast and how steadily the workbench closes the loop.

Every benchmark runs several times after a warm-up and reports the median and the spread
(min, max); where a figure is compared, the baseline runs in the same invocation and the
ratio is reported. ``--json`` prints one object keyed by benchmark name. Figures and the
commands that reproduce them are in docs/benchmarks.md.

    hil bench                 # everything (a few minutes)
    hil bench --quick         # everything, small, ~75 s on a 2-vCPU VM (the suite's smoke test;
                              # its figures are too short to quote)
    hil bench --only codec lockstep_tcp --json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hil.bench import BENCHMARKS, run_benchmarks


def add_parser(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: speed and timing figures (docs/benchmarks.md)",
                       description=__doc__.split("\n\n")[1].strip() if __doc__ else None)
    p.add_argument("--quick", action="store_true", help="small runs, about a minute (smoke test)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", nargs="+", metavar="NAME", choices=BENCHMARKS,
                   help=f"run only these: {', '.join(BENCHMARKS)}")
    p.add_argument("--plot", metavar="PNG", help="write the scaling curves to PNG (needs scaling)")
    p.add_argument("--rtb-python", metavar="PYTHON",
                   help="an interpreter with roboticstoolbox-python installed, to measure it side "
                        "by side in the dynamics benchmark (it is not a dependency)")
    p.set_defaults(func=run)
    # hil bench soak --minutes N: minutes of realtime, so not one of BENCHMARKS (docs/benchmarks.md)
    from hil.commands import bench_soak
    sp = p.add_subparsers(dest="bench_cmd", metavar="soak").add_parser(
        "soak", help="a realtime session held for N minutes, read against the machine's floor "
                     "(docs/benchmarks.md, soak)")
    bench_soak.add_arguments(sp)
    sp.set_defaults(func=bench_soak.run)


def run(args: argparse.Namespace) -> int:
    names = args.only or list(BENCHMARKS)

    def started(name: str) -> None:
        if not args.json:
            print(f"hil bench: {name} ...", file=sys.stderr, flush=True)

    results = run_benchmarks(names, quick=args.quick, rtb_python=args.rtb_python,
                             plot=Path(args.plot) if args.plot else None, on_start=started)
    if args.json:
        print(json.dumps(results, indent=1))
    else:
        print(summary_table(results, names))
    return 0


def _headline(result: Any, path: str = "") -> tuple[str, dict] | None:
    """The first spread figure (median/min/max/unit) in a benchmark's result, depth first."""
    if isinstance(result, dict):
        if {"median", "unit"} <= set(result):
            return path, result
        items = result.items()
    elif isinstance(result, list):
        items = ((f"[{i}]", v) for i, v in enumerate(result))
    else:
        return None
    for key, value in items:
        found = _headline(value, f"{path}.{key}" if path and not key.startswith("[") else
                          f"{path}{key}")
        if found is not None:
            return found
    return None


# benchmarks whose headline is not their first spread: (path in the result, unit of a number)
HEADLINES = {
    "dynamics": ("robot_model.rne_us", "us per rne call"),
    "lockstep_tcp": ("raw_steps_per_s", ""),
    "realtime": ("release_lateness_us.p99", "us controller release lateness, p99"),
    "recording": ("lockstep.overhead_pct", "% slower control loop when recording"),
    "proxy": ("added_us.p99", "us added by the fault proxy, p99"),
    "sweep": ("scaling", "x runs/s on all cores vs one"),
    "admin": ("realtime_after_1800s.flooded_over_quiet",
              "x realtime loop rate under a 1000/s status flood after 30 min"),
}


def _figure(name: str, result: dict) -> str:
    if name in HEADLINES:
        path, unit = HEADLINES[name]
        value: Any = result
        for key in path.split("."):
            value = value.get(key) if isinstance(value, dict) else None
        if isinstance(value, (int, float)):
            return f"{path}: {value:g} {unit}"
        if isinstance(value, dict) and "median" in value:
            return _spread_text(path, value)
    found = _headline(result)
    return "-" if found is None else _spread_text(*found)


def _spread_text(key: str, f: dict) -> str:
    return (f"{key}: {f['median']:g} ({f.get('min', f['median']):g} .. "
            f"{f.get('max', f['median']):g}) {f['unit']}")


def summary_table(results: dict, names: list[str]) -> str:
    """One line per benchmark (wall time and its headline figure: a median with min..max,
    or a named figure); every figure is in ``--json``."""
    m = results["machine"]
    lines = [f"hil bench on {m['cpu']} ({m['cpus']} cpus), Python {m['python']}, {m['date']}",
             f"{'benchmark':<13} {'wall [s]':>8}  headline figure"]
    for name in names:
        r = results[name]
        lines.append(f"{name:<13} {r.get('bench_wall_s', 0):>8.1f}  {_figure(name, r)}")
    total = sum(results[n].get("bench_wall_s", 0) for n in names)
    lines.append(f"{'total':<13} {total:>8.1f}  (every figure: hil bench --json; "
                 "docs/benchmarks.md explains them)")
    return "\n".join(lines)
