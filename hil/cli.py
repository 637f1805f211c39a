"""``hil``: one entry point, one subcommand per workflow.

Each subcommand lives in its own module exposing ``add_parser(subparsers)`` (which sets
``func`` on its parser); user errors surface as one line on stderr and a non-zero exit.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from hil import __version__
from hil.errors import UserError

# (module, summary) in the order --help lists them.
COMMANDS = [
    ("hil.commands.up", "up"),
    ("hil.commands.tune", "tune"),
    ("hil.commands.estop", "estop"),
    ("hil.commands.reset", "reset"),
    ("hil.commands.start", "start"),
    ("hil.commands.stop", "stop"),
    ("hil.commands.dash", "dash"),
    ("hil.commands.config", "config"),
    ("hil.commands.invdyn", "invdyn"),
    ("hil.commands.proxy", "proxy"),
    ("hil.commands.fault", "fault"),
    ("hil.commands.replay", "replay"),
    ("hil.commands.faults_matrix", "faults"),
    ("hil.commands.bench", "bench"),
    ("hil.commands.sweep", "sweep"),
]


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``hil`` parser; ``command``: with only that subcommand (only its module imported:
    ``hil up`` starts its programs sooner without the others' imports, Pinocchio among them)."""
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Hardware-in-the-loop workbench for robot-arm joint control "
                    "(PUMA560 built in): a simulated plant and an MCU-firmware emulator over TCP.",
    )
    parser.add_argument("--version", action="version", version=f"hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module, name in COMMANDS:
        if command is None or name == command:
            importlib.import_module(module).add_parser(sub)
    return parser


def command_of(argv: list[str]) -> str | None:
    """The subcommand ``argv`` runs, if its first word is one (None: ``--help``,
    ``--version``, no command or an unknown one: those need every subcommand's parser)."""
    first = argv[0] if argv else ""
    return first if first in {name for _, name in COMMANDS} else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = command_of(argv)
    try:
        # imported here, with the parser's modules, so that a Ctrl-C while they load (the
        # first half second) ends in one line too, not in an import's traceback
        from protocol import ProtocolError
        from hil_config.schema import ConfigError

        parser = build_parser(command)
        args = parser.parse_args(argv)
        try:
            return int(args.func(args) or 0)
        except (UserError, ConfigError, ProtocolError) as exc:
            print(f"hil {args.command}: error: {exc}", file=sys.stderr)
            return getattr(exc, "exit_code", 2)
        except BrokenPipeError:  # output piped into `head` & co.: stop quietly
            import os
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 0
    except KeyboardInterrupt:
        print(f"hil {command}: interrupted" if command else "hil: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
