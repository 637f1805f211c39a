"""``hil dash``: serve the tuning page for a session that is already running."""

from __future__ import annotations

import argparse
import sys
import threading

from hil.admin_client import DEFAULT_ADMIN, find_token, parse_address
from hil.errors import UserError
from hil.addresses import is_loopback
from hil.dash.server import DEFAULT_PORT, DashServer


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "dash", help="serve the tuning page (gains, state, e-stop, live plots) of a running session",
        description="Serve a page on localhost that shows the running controller's gains, its "
                    "safety state and live plots of q_ref, q, the error and the duty per joint, "
                    "and changes gains, starts, stops, resets and e-stops it through the admin "
                    "port (with the session token, which stays in this process). hil up --dash "
                    "does the same for the session it starts. Ctrl-C stops serving; the session "
                    "goes on.")
    p.add_argument("--admin", default=f"{DEFAULT_ADMIN[0]}:{DEFAULT_ADMIN[1]}", metavar="HOST:PORT",
                   help="controller admin endpoint (default %(default)s)")
    p.add_argument("--token-file", metavar="FILE",
                   help="the session's admin token file (default: the one the controller wrote "
                        "for that port; see its ready line)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, metavar="PORT",
                   help="port of the page (default %(default)s; 0 = any free port)")
    p.add_argument("--host", default="127.0.0.1", metavar="ADDR",
                   help="address to bind (default %(default)s; anything else lets other machines "
                        "drive the arm)")
    p.set_defaults(func=run)


def start_dash(admin, *, port: int, token_file=None, host: str = "127.0.0.1",
               prefix: str = "hil dash") -> DashServer:
    """Start the page server for ``admin`` and print its address (and a warning off loopback)."""
    dash = DashServer(admin, host=host, port=port, token_file=token_file).start()
    if not is_loopback(host):
        print(f"{prefix}: warning: serving on {host}, not loopback: anyone who can reach "
              f"{host}:{dash.port} and opens the page can change gains and start the arm",
              file=sys.stderr)
    try:
        find_token(admin, token_file)
    except UserError as exc:
        print(f"{prefix}: warning: {exc}; the page shows the session and its e-stop works, "
              "changes will be refused", file=sys.stderr)
    print(f"{prefix}: dash: {dash.url} (gains, state, e-stop and live plots of the controller "
          f"at {admin[0]}:{admin[1]})", file=sys.stderr, flush=True)
    return dash


def run(args: argparse.Namespace) -> int:
    admin = parse_address(args.admin, DEFAULT_ADMIN[1])
    dash = start_dash(admin, port=args.port, token_file=args.token_file, host=args.host)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        print("hil dash: stopped serving (the session goes on)", file=sys.stderr)
    finally:
        dash.stop()
    return 0
