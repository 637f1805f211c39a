"""``hil tune``, ``hil estop``, ``hil reset``, ``hil start``, ``hil stop``: the admin port's clients."""

from __future__ import annotations

import argparse
import json

from hil.admin_client import DEFAULT_ADMIN, parse_address, request
from hil.errors import UserError


def _admin_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--admin", default=f"{DEFAULT_ADMIN[0]}:{DEFAULT_ADMIN[1]}", metavar="HOST:PORT",
                   help="controller admin endpoint (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print the controller's reply as JSON")
    p.add_argument("--session", metavar="DIR",
                   help="a session started with hil up --workdir DIR: its admin address and "
                        "token file are read from DIR/admin.json")
    p.add_argument("--token-file", metavar="FILE",
                   help="the session's admin token file (default: the one the controller wrote "
                        "for that port, <runtime dir>/admin-PORT.token; see its ready line)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("tune", help="change gains of the running controller (or --show them)",
                       description="Change gains on the running controller; changes apply at the "
                                   "next tick boundary, all at once. Joints are 1-based as in the "
                                   "seeds: --kp 2=120 sets joint 2, --kp 120 sets every joint.")
    for key, unit in (("kp", "N m/rad"), ("kd", "N m s/rad"), ("ki", "N m/(rad s)"),
                      ("kf", "N m, Coulomb friction feed-forward")):
        p.add_argument(f"--{key}", action="append", metavar="[J=]VALUE",
                       help=f"{key} [{unit}] for joint J (1-based) or all joints (repeatable)")
    p.add_argument("--smith-delay", type=float, metavar="S",
                   help="Smith predictor delay in s (0 turns it off)")
    p.add_argument("--show", action="store_true", help="print the current gains and state")
    _admin_arg(p)
    p.set_defaults(func=run_tune)
    for name, text in (("estop", "e-stop the controller: duty to zero within 5 ms, then SAFE_STOP"),
                       ("reset", "leave SAFE_STOP: the controller passes INIT_CHECK again"),
                       ("start", "start (or resume) the trajectory"),
                       ("stop", "stop the trajectory and hold")):
        q = sub.add_parser(name, help=text, description=text)
        _admin_arg(q)
        q.set_defaults(func=run_simple, admin_cmd=name)


def _joint_values(key: str, items: list[str]) -> dict | float:
    """['2=120', '3=80'] -> {"2": 120.0, "3": 80.0}; ['120'] -> 120.0."""
    out: dict[str, float] = {}
    for item in items:
        joint, sep, value = item.partition("=")
        if not sep:
            joint, value = "", item
        try:
            v = float(value)
        except ValueError:
            raise UserError(f"--{key} {item!r}: expected VALUE or J=VALUE with a number, e.g. "
                            f"--{key} 2=120") from None
        if joint:
            if not joint.strip().isdigit():
                raise UserError(f"--{key} {item!r}: joint {joint!r} is not a joint number (1-based)")
            out[str(int(joint))] = v
        else:
            if len(items) > 1:
                raise UserError(f"--{key}: give either one value for all joints or J=VALUE items")
            return v
    return out


def _show(reply: dict) -> str:
    g = reply["gains"]
    lines = [f"state {reply['state']} at t = {reply['t_s']:.3f} s (tick {reply['tick']}), law {reply['law']}"]
    for key in ("kp", "kd", "ki"):
        lines.append(f"  {key} = {g[key]}")
    lines.append(f"  kf = {reply['friction_comp_kf']}")
    lines.append(f"  smith delay = {reply['smith_delay_s']:g} s")
    if reply.get("rmse_rad"):
        lines.append("  rmse so far [rad] = " + ", ".join(f"{x:.4g}" for x in reply["rmse_rad"]))
    return "\n".join(lines)


def _target(args: argparse.Namespace) -> tuple[tuple[str, int], str | None]:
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


def run_tune(args: argparse.Namespace) -> int:
    address, token_file = _target(args)
    req: dict = {"cmd": "set"}
    for key, field in (("kp", "kp"), ("kd", "kd"), ("ki", "ki"), ("kf", "friction_comp_kf")):
        items = getattr(args, key)
        if items:
            req[field] = _joint_values(key, items)
    if args.smith_delay is not None:
        req["smith_delay_s"] = args.smith_delay
    if len(req) == 1:
        if not args.show:
            raise UserError("nothing to change: give --kp/--kd/--ki/--kf/--smith-delay, or --show")
        req = {"cmd": "status"}
    reply = request(address, req, token_file=token_file)
    if args.json:
        print(json.dumps(reply))
    if not reply.get("ok"):
        raise UserError(f"refused by the controller: {reply.get('error')}", exit_code=1)
    if args.json:
        return 0
    if req["cmd"] == "status":
        print(_show(reply))
    else:
        for key, ch in reply["applied"].items():
            print(f"tick {reply['tick']}: {key} {ch['old']} -> {ch['new']}")
    return 0


def run_simple(args: argparse.Namespace) -> int:
    address, token_file = _target(args)
    reply = request(address, {"cmd": args.admin_cmd}, token_file=token_file)
    if args.json:
        print(json.dumps(reply))
    if not reply.get("ok"):
        raise UserError(f"refused by the controller: {reply.get('error')}", exit_code=1)
    if not args.json:
        note = f" ({reply['note']})" if reply.get("note") else ""
        print(f"tick {reply['tick']}: {args.admin_cmd}: {reply['from']} -> {reply['state']}{note}")
    return 0
