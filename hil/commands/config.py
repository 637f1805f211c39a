"""``hil config``: print or check the effective configuration."""

from __future__ import annotations

import argparse

import hil_config.schema as C
from hil.errors import UserError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="print or check the effective configuration",
                       description="Print the effective configuration (embedded defaults merged "
                                   "with --config FILE) as TOML, or check a file.")
    p.add_argument("--config", metavar="FILE", help="TOML config file to merge over the defaults")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dump", action="store_true", help="print the effective config (default)")
    g.add_argument("--check", nargs="?", const="", default=None, metavar="FILE",
                   help="only validate FILE (or the --config FILE); print 'ok' or the error")
    g.add_argument("--markdown", action="store_true",
                   help="print the table of every key (docs/configuration.md embeds it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.markdown:
        print(key_table(), end="")
        return 0
    path = args.config
    if args.check:  # hil config --check FILE, the same as --check --config FILE
        if args.config and args.config != args.check:
            raise UserError(f"--check {args.check} and --config {args.config}: give the file to "
                            "check once, e.g. hil config --check FILE")
        path = args.check
    cfg = C.load(path)
    if args.check is not None:
        print(f"{path or 'defaults'}: ok")
    else:
        print(C.dumps(cfg), end="")
    return 0


def key_table() -> str:
    """Markdown tables of every config key: default, unit, meaning, one table per section."""
    out: list[str] = []
    section = None
    for name, meta, default in C.iter_keys():
        sec, key = name.rsplit(".", 1)
        if sec != section:
            section = sec
            out += ["", f"### [{sec}]", "", "| key | default | unit | meaning |", "|---|---|---|---|"]
        if default is None:
            shown = "robot default"
        elif isinstance(default, (list, tuple)):
            shown = repr([list(x) if isinstance(x, tuple) else x for x in default])
        else:
            shown = repr(default)
        doc = meta["doc"]
        if meta.get("choices"):
            doc += f" (one of {', '.join(meta['choices'])})"
        out.append(f"| `{key}` | `{shown}` | {meta.get('unit', '')} | {doc.replace('|', '/')} |")
    return "\n".join(out).lstrip("\n") + "\n"
