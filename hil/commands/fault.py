"""``hil fault``: add, list, update and remove faults on a running ``hil proxy`` (the client
of its control API)."""

from __future__ import annotations

import argparse
import json

from hil.faults.addresses import DEFAULT_CONTROL, parse_address
from hil.errors import UserError
from hil.faults.api import ControlClient
from hil.faults.spec import (DOWNSTREAM, FAULT_TYPES, SPEC_FIELDS, STREAMS, FaultError, FaultSpec,
                   format_value)


def _attribute_flags() -> dict[str, list]:
    """attribute name -> [(type name, Attr), ...] over every fault type."""
    flags: dict[str, list] = {}
    for t in FAULT_TYPES.values():
        for a in t.attrs:
            flags.setdefault(a.name, []).append((t.name, a))
    return flags


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _add_attribute_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("attributes (each applies to the types named)")
    for name, uses in _attribute_flags().items():
        a = uses[0][1]
        if a.kind == "bool":
            g.add_argument(_flag(name), dest=f"attr_{name}", action="store_true", default=None,
                           help="; ".join(f"{t}: {u.help}" for t, u in uses))
        else:
            g.add_argument(_flag(name), dest=f"attr_{name}", metavar=(a.unit or a.kind).upper()
                           .replace(" ", "_").replace("/", "_PER_"),
                           help="; ".join(f"{t}: {u.help} ({u.expected()})" for t, u in uses))


def _given_attributes(args: argparse.Namespace) -> dict:
    return {k[5:]: v for k, v in vars(args).items() if k.startswith("attr_") and v is not None}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fault", help="add, list, remove faults on a running `hil proxy`",
        description="Client of the `hil proxy` control API (HTTP+JSON, default "
                    f"{DEFAULT_CONTROL}). Example: hil fault add latency --ms 20 --stream downstream")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--control", default=DEFAULT_CONTROL, metavar="HOST:PORT",
                        help=f"the proxy's control API (default {DEFAULT_CONTROL})")
    common.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="give up waiting for the proxy after S seconds (default 5)")
    fs = p.add_subparsers(dest="fault_command", metavar="ACTION")
    fs.required = True

    catalogue = "\n".join(f"  {t.name:<11} {t.summary} (toxicity per {t.toxicity_per})"
                          for t in FAULT_TYPES.values())
    a = fs.add_parser("add", parents=[common], help="add a fault",
                      formatter_class=argparse.RawDescriptionHelpFormatter,
                      description="Add a fault to the running proxy; it acts on open connections "
                                  "at once.\n\nfault types:\n" + catalogue)
    a.add_argument("type", choices=list(FAULT_TYPES), metavar="TYPE",
                   help="one of: " + ", ".join(FAULT_TYPES))
    a.add_argument("--stream", choices=STREAMS, default=DOWNSTREAM,
                   help="upstream = controller -> plant, downstream = plant -> controller "
                        "(default downstream)")
    a.add_argument("--name", help="name of the fault (default TYPE_STREAM)")
    a.add_argument("--toxicity", type=float, default=1.0, metavar="P",
                   help="probability the fault applies (per connection, chunk or frame as the "
                        "type says; default 1)")
    a.add_argument("--start", type=float, default=0.0, metavar="S",
                   help="start S seconds after it is added (default 0)")
    a.add_argument("--duration", type=float, default=None, metavar="S",
                   help="act for S seconds (default: until removed)")
    _add_attribute_flags(a)
    a.set_defaults(func=run_fault_add)

    u = fs.add_parser("update", parents=[common], help="change a fault's attributes live")
    u.add_argument("name")
    u.add_argument("--toxicity", type=float, metavar="P", help="new toxicity")
    u.add_argument("--duration", type=float, metavar="S", help="new duration from its start")
    _add_attribute_flags(u)
    u.set_defaults(func=run_fault_update)

    ls = fs.add_parser("list", parents=[common], help="list the faults and their counters")
    ls.add_argument("--json", action="store_true", help="print the API's JSON")
    ls.set_defaults(func=run_fault_list)

    r = fs.add_parser("remove", parents=[common], help="remove a fault")
    r.add_argument("name")
    r.set_defaults(func=run_fault_remove)

    c = fs.add_parser("clear", parents=[common], help="remove every fault")
    c.set_defaults(func=run_fault_clear)

    s = fs.add_parser("stats", parents=[common], help="bytes and frames per direction, "
                      "connections, counters per fault (JSON)")
    s.set_defaults(func=run_fault_stats)

    t = fs.add_parser("types", help="the fault types and their attributes (no proxy needed)")
    t.set_defaults(func=run_fault_types)


def _client(args: argparse.Namespace) -> ControlClient:
    host, port = parse_address(args.control, "--control")
    return ControlClient(host, port, timeout_s=args.timeout)


def _describe(fault: dict) -> str:
    return FaultSpec.from_json({k: fault[k] for k in SPEC_FIELDS if k in fault}).describe()


def run_fault_add(args: argparse.Namespace) -> int:
    attrs = _given_attributes(args)
    ftype = FAULT_TYPES[args.type]
    accepted = {a.name for a in ftype.attrs}
    for name in attrs:
        if name not in accepted:
            flags = ", ".join(_flag(a.name) for a in ftype.attrs) or "no attribute flags"
            raise UserError(f"{_flag(name)} does not apply to {args.type}; {args.type} accepts "
                            f"{flags}")
    try:
        spec = FaultSpec(args.type, args.stream, attrs, args.name or "", args.toxicity,
                         args.start, args.duration)
    except FaultError as exc:
        raise UserError(str(exc)) from None
    client = _client(args)
    fault = client.add(spec)
    print(f"added {fault['name']}: {_describe(fault)} (proxy {client.address})")
    return 0


def run_fault_update(args: argparse.Namespace) -> int:
    attrs = _given_attributes(args)
    if not attrs and args.toxicity is None and args.duration is None:
        raise UserError("nothing to change: give attribute flags (e.g. --ms 40), --toxicity or "
                        "--duration")
    client = _client(args)
    if attrs:  # flags are text: send JSON numbers and booleans of the fault's own type
        ftype = FAULT_TYPES[client.get(args.name)["type"]]
        try:
            attrs = {k: ftype.attr(k).coerce(v, ftype.name) for k, v in attrs.items()}
        except FaultError as exc:
            raise UserError(str(exc)) from None
    fault = client.update(args.name, attributes=attrs, toxicity=args.toxicity,
                          duration_s=args.duration)
    print(f"updated {fault['name']}: {_describe(fault)} (proxy {client.address})")
    return 0


def run_fault_list(args: argparse.Namespace) -> int:
    client = _client(args)
    faults = client.list()
    if args.json:
        print(json.dumps(faults, indent=1))
        return 0
    if not faults:
        print(f"no faults (proxy {client.address})")
        return 0
    for f in faults:
        counters = " ".join(f"{k}={v}" for k, v in f["counters"].items())
        print(f"{f['name']}: {_describe(f)}; {f['state']}, added at +{f['added_at_s']:g} s"
              + (f"; {counters}" if counters else ""))
    return 0


def run_fault_remove(args: argparse.Namespace) -> int:
    client = _client(args)
    fault = client.remove(args.name)
    print(f"removed {fault['name']}: {_describe(fault)} (proxy {client.address})")
    return 0


def run_fault_clear(args: argparse.Namespace) -> int:
    client = _client(args)
    names = client.clear()
    print(f"removed {len(names)} fault(s){': ' + ', '.join(names) if names else ''} "
          f"(proxy {client.address})")
    return 0


def run_fault_stats(args: argparse.Namespace) -> int:
    print(json.dumps(_client(args).stats(), indent=1))
    return 0


def run_fault_types(args: argparse.Namespace) -> int:
    for t in FAULT_TYPES.values():
        print(f"{t.name}: {t.summary} (toxicity per {t.toxicity_per})")
        for a in t.attrs:
            default = "required" if a.default is None else f"default {format_value(a.default)}"
            print(f"  {_flag(a.name):<17} {a.help}: {a.expected()}, {default}")
    return 0
