"""``hil faults matrix``: run the network-fault matrix (:mod:`hil.faults.run`) and print the
table and the summary line, or one JSON object."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from hil.faults.rows import ROWS
from hil.faults.run import as_json, passed, render, run_rows, summary


def add_parser(sub) -> None:
    p = sub.add_parser("faults", help="run the network-fault matrix against the real processes",
                       description="Network-fault matrix: each row injects a fault through the "
                                   "proxy between plant_server and the controller and checks the "
                                   "expected outcome with its timing.")
    sp = p.add_subparsers(dest="faults_command", metavar="SUBCOMMAND")
    sp.required = True
    m = sp.add_parser("matrix", help="run every row (or --only ROW ...) and print the table")
    m.add_argument("--only", nargs="+", metavar="ROW", help=f"rows to run: {', '.join(ROWS)}")
    m.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    m.add_argument("--workdir", metavar="DIR", help="keep the rows' session files in DIR")
    m.add_argument("--controller-cmd", metavar="CMD",
                   help="test another controller: a command line with {host} {port} (the proxy "
                        "to connect to; the TOML's link.port is 0) and {config} (the session "
                        "TOML: n, period, wire, mode); rows are then judged from the plant's "
                        "side, and rows that need our admin port are listed as skip")
    m.set_defaults(func=_run_matrix)


def _progress(r) -> None:
    print(f"{r.verdict}  {r.row}: {r.outcome}", file=sys.stderr)


def _run_matrix(args) -> int:
    results = run_rows(args.only, Path(args.workdir) if args.workdir else None,
                       on_result=None if args.json else _progress,
                       controller_cmd=args.controller_cmd)
    if args.json:
        print(json.dumps(as_json(results), indent=1))
    else:
        print(render(results))
        print(summary(results))
    return 0 if passed(results) else 1
