"""``hil proxy`` (the fault proxy) and ``hil fault`` (its control client)."""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import logging
import os
import signal
import sys

from protocol import describe_sizes

from hil.errors import UserError
from hil.faults.api import ControlClient
from hil.faults.proxy import FaultProxy, ProxyConfig
from hil.faults.spec import (DOWNSTREAM, FAULT_TYPES, SPEC_FIELDS, STREAMS, FaultError, FaultSpec,
                   format_value, parse_fault_spec)

log = logging.getLogger("hil.proxy")

DEFAULT_LISTEN = "127.0.0.1:50011"
DEFAULT_UPSTREAM = "127.0.0.1:50001"
DEFAULT_CONTROL = "127.0.0.1:8474"


# ----------------------------------------------------------------------------- addresses
def parse_address(text: str, flag: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6; a bare ``PORT`` means 127.0.0.1)."""
    text = text.strip()
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not host or not 0 <= number <= 65535:
        raise UserError(f"{flag} {text!r} is not an address: expected HOST:PORT such as "
                        "127.0.0.1:50011 (port 0 = any free port)")
    return host, number


def format_address(addr: tuple[str, int]) -> str:
    host, port = addr[0], addr[1]
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposure_warning(what: str, host: str) -> str | None:
    """The warning for listening on a non-loopback address, or None."""
    if is_loopback(host):
        return None
    return (f"{what} listens on {host}: other machines can reach it "
            f"{'and drive the plant through it' if what == 'data' else 'and change the faults'}"
            "; use 127.0.0.1 unless you need this")


# ----------------------------------------------------------------------------- hil proxy
def _add_proxy_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "proxy", help="network-fault proxy between controller and plant",
        description="Forward TCP from --listen to --upstream (the plant), injecting faults per "
                    "direction: upstream = controller -> plant, downstream = plant -> "
                    "controller. Faults come from --fault and from the HTTP+JSON control API "
                    "on --control (`hil fault add|list|remove|clear` is its client). Prints one "
                    "line with 'ready' and the bound addresses when listening; Ctrl-C stops.",
        epilog="fault spec: TYPE[:STREAM][,key=value...], keys being the type's attributes or "
               "name, toxicity, start_s, duration_s (start_s counts from the proxy's start). "
               "Example: --fault latency:downstream,ms=20,jitter_ms=5 "
               "--fault stall:upstream,start_s=2,duration_s=0.1. Types: "
               + ", ".join(FAULT_TYPES) + " (see `hil fault types`).")
    p.add_argument("--listen", default=DEFAULT_LISTEN, metavar="HOST:PORT",
                   help=f"where controllers connect (default {DEFAULT_LISTEN}; port 0 = any free port)")
    p.add_argument("--upstream", default=DEFAULT_UPSTREAM, metavar="HOST:PORT",
                   help=f"the plant to forward to (default {DEFAULT_UPSTREAM})")
    ctl = p.add_mutually_exclusive_group()
    ctl.add_argument("--control", default=DEFAULT_CONTROL, metavar="HOST:PORT",
                     help=f"HTTP control API (default {DEFAULT_CONTROL}; port 0 = any free port)")
    ctl.add_argument("--no-control", action="store_true", help="no control API")
    p.add_argument("--n", type=int, default=6, metavar="N",
                   help="joints, for the frame sizes of drop/duplicate (default 6)")
    p.add_argument("--wire", choices=("raw", "framed"), default="raw",
                   help="wire format, for the frame sizes (default raw)")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="seed of every random choice of the faults (default 0)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="a fault to start with (repeatable; see below)")
    p.add_argument("--connect-timeout", type=float, default=2.0, metavar="S",
                   help="give up connecting to the upstream after S seconds (default 2)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(func=run_proxy)


def _setup_logging(level: str) -> None:
    if not log.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("hil proxy: %(message)s"))
        log.addHandler(handler)
        log.propagate = False
    log.setLevel(level.upper())


def proxy_config_from_args(args: argparse.Namespace) -> ProxyConfig:
    try:
        return ProxyConfig(listen=parse_address(args.listen, "--listen"),
                           upstream=parse_address(args.upstream, "--upstream"),
                           control=None if args.no_control else parse_address(args.control, "--control"),
                           n=args.n, wire=args.wire, seed=args.seed,
                           connect_timeout_s=args.connect_timeout)
    except FaultError as exc:
        raise UserError(str(exc)) from None


def run_proxy(args: argparse.Namespace) -> int:
    cfg = proxy_config_from_args(args)
    specs = []
    for text in args.fault:
        try:
            specs.append(parse_fault_spec(text))
        except FaultError as exc:
            raise UserError(f"--fault {text!r}: {exc}") from None
    _setup_logging(args.log_level)
    return asyncio.run(serve_proxy(cfg, specs))


async def serve_proxy(cfg: ProxyConfig, specs: list[FaultSpec]) -> int:
    """Run the proxy until SIGINT/SIGTERM (a second one forces exit)."""
    proxy = FaultProxy(cfg)
    for spec in specs:
        try:
            proxy.add_fault(spec)
        except FaultError as exc:
            raise UserError(f"--fault {spec.name}: {exc}") from None
    try:
        await proxy.start()
    except OSError as exc:
        raise UserError(f"{exc.strerror}: is another proxy running? choose other ports "
                        "(--listen / --control; port 0 = any free port)") from None
    loop = asyncio.get_running_loop()
    hits: list[str] = []
    stopping: list[asyncio.Task] = []

    def on_signal(name: str) -> None:
        hits.append(name)
        if len(hits) > 1:
            log.error("second %s: forcing exit", name)
            os._exit(130)
        log.info("%s: shutting down", name)
        stopping.append(loop.create_task(proxy.stop(f"shutting down ({name})")))

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_signal, sig.name)
    for what, addr in (("data", proxy.listen_address), ("control", proxy.control_address)):
        if addr is not None and (warning := exposure_warning(what, addr[0])):
            log.warning(warning)
    control = format_address(proxy.control_address) if proxy.control_address else "off"
    sizes = describe_sizes(cfg.n, cfg.wire).replace(", ", " ").replace(" B", "B")
    print(f"hil proxy ready: {format_address(proxy.listen_address)} -> "
          f"{format_address(cfg.upstream)} control {control} wire={cfg.wire} n={cfg.n} {sizes} "
          f"seed={cfg.seed} faults={len(proxy.faults)}", flush=True)
    await proxy.wait_stopped()
    st = proxy.stats()
    log.info("exit: %d connection(s), upstream %d bytes, downstream %d bytes",
             st["connections"]["total"], st["streams"]["upstream"]["bytes_in"],
             st["streams"]["downstream"]["bytes_in"])
    return 0


# ----------------------------------------------------------------------------- hil fault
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


def _add_fault_parser(sub: argparse._SubParsersAction) -> None:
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


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Both subcommands: ``hil proxy`` and ``hil fault``."""
    _add_proxy_parser(sub)
    _add_fault_parser(sub)
