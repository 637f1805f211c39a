"""``hil proxy``: the network-fault proxy between the controller and the plant."""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import sys

from protocol import describe_sizes
from hil_timing.realtime import fifo_this_thread

from hil.faults.addresses import (DEFAULT_CONTROL, DEFAULT_LISTEN, DEFAULT_UPSTREAM,
                                     exposure_warning, format_address, parse_address)
from hil.errors import UserError
from hil.faults.proxy import FaultProxy, ProxyConfig
from hil.faults.spec import FAULT_TYPES, FaultError, FaultSpec, parse_fault_spec

log = logging.getLogger("hil.proxy")
PROXY_RT_PRIORITY = 0   # normal scheduling unless asked (--rt-priority)


def add_parser(sub: argparse._SubParsersAction) -> None:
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
    p.add_argument("--rt-priority", type=int, default=PROXY_RT_PRIORITY, metavar="P",
                   help="SCHED_FIFO priority of the proxy's thread where permitted, e.g. 5: "
                        "below the plant's and the controller's time-critical threads (10), "
                        "above every ordinary process, for a proxy on the data path of a "
                        "realtime session on a busy machine (default 0: normal scheduling)")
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
    if not 0 <= args.rt_priority <= 99:
        raise UserError(f"--rt-priority {args.rt_priority}: expected 0 (normal scheduling) to 99")
    fifo_this_thread(args.rt_priority, "hil proxy", "--rt-priority 0")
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
