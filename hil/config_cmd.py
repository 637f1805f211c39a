"""``hil config``: print or check the effective configuration."""

from __future__ import annotations

import argparse

from protocol import config as C


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="print or check the effective configuration",
                       description="Print the effective configuration (embedded defaults merged "
                                   "with --config FILE) as TOML, or check a file.")
    p.add_argument("--config", metavar="FILE", help="TOML config file to merge over the defaults")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dump", action="store_true", help="print the effective config (default)")
    g.add_argument("--check", action="store_true", help="only validate; print 'ok' or the error")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = C.load(args.config)
    if args.check:
        print(f"{args.config or 'defaults'}: ok")
    else:
        print(C.dumps(cfg), end="")
    return 0
