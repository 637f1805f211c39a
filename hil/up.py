"""``hil up``: launch the plant and the controller and run a scenario."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("up", help="launch plant and controller, run a scenario, report")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    print("hil up: the plant and controller programs are not implemented yet; "
          "only the protocol package and `hil config` work in this build", file=sys.stderr)
    return 2
