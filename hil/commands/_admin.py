"""What the admin port's verbs share (``hil tune``, ``estop``, ``reset``, ``start``, ``stop``):
the flags that name the session, finding its address and token, and the one-line reply of a
state command. Not a verb itself (the leading underscore keeps it out of the verb list)."""

from __future__ import annotations

import argparse
import json

from hil.admin_client import DEFAULT_ADMIN, parse_address, request
from hil.errors import UserError


def add_admin_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--admin", default=f"{DEFAULT_ADMIN[0]}:{DEFAULT_ADMIN[1]}", metavar="HOST:PORT",
                   help="controller admin endpoint (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the controller's reply as JSON")
    p.add_argument("--session", metavar="DIR",
                   help="a session started with hil up --workdir DIR: its admin address and "
                        "token file are read from DIR/admin.json")
    p.add_argument("--token-file", metavar="FILE",
                   help="the session's admin token file (default: the one the controller wrote "
                        "for that port, <runtime dir>/admin-PORT.token; see its ready line)")


def target(args: argparse.Namespace) -> tuple[tuple[str, int], str | None]:
    """(admin address, token file): from --session DIR's controller ready line, else the
    flags."""
    if args.session is None:
        return parse_address(args.admin, DEFAULT_ADMIN[1]), args.token_file
    from pathlib import Path
    info_path = Path(args.session) / "admin.json"
    try:
        info = json.loads(info_path.read_text())
        address = parse_address(info["admin"], DEFAULT_ADMIN[1])
    except OSError as exc:
        raise UserError(f"--session {args.session}: cannot read {info_path} ({exc.strerror}); "
                        "give the directory of a running session (hil up --workdir DIR)") from None
    except (ValueError, KeyError, TypeError):
        raise UserError(f"--session {args.session}: {info_path} is not a session's admin file "
                        "(hil up --workdir DIR writes it when the session is ready)") from None
    return address, args.token_file or info.get("token_file")


def add_state_verb(sub: argparse._SubParsersAction, name: str, text: str) -> None:
    """A verb that sends the admin command ``name`` and prints the state change."""
    q = sub.add_parser(name, help=text, description=text)
    add_admin_args(q)
    q.set_defaults(func=run_state_verb, admin_cmd=name)


def run_state_verb(args: argparse.Namespace) -> int:
    address, token_file = target(args)
    reply = request(address, {"cmd": args.admin_cmd}, token_file=token_file)
    if args.json:
        print(json.dumps(reply))
    if not reply.get("ok"):
        raise UserError(f"refused by the controller: {reply.get('error')}", exit_code=1)
    if not args.json:
        note = f" ({reply['note']})" if reply.get("note") else ""
        print(f"tick {reply['tick']}: {args.admin_cmd}: {reply['from']} -> {reply['state']}{note}")
    return 0
