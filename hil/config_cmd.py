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
    g.add_argument("--markdown", action="store_true",
                   help="print the table of every key (docs/configuration.md embeds it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.markdown:
        print(key_table(), end="")
        return 0
    cfg = C.load(args.config)
    if args.check:
        print(f"{args.config or 'defaults'}: ok")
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
