"""``hil tune``: change the running controller's gains through its admin port (or show them)."""

from __future__ import annotations

import argparse
import json

from hil.admin_client import request
from hil.commands._admin import add_admin_args, target
from hil.errors import UserError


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
    add_admin_args(p)
    p.set_defaults(func=run_tune)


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


def run_tune(args: argparse.Namespace) -> int:
    address, token_file = target(args)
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
