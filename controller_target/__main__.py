"""``python -m controller_target``: the MCU firmware emulator, a TCP client of the plant."""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import sys

from protocol import ProtocolError
from hil_config.schema import ConfigError, load, with_flags
from hil_recording import add_arguments as add_record_arguments

log = logging.getLogger("controller")



def period_arg(text: str) -> float:
    """``1ms``, ``500us``, ``0.001``, ``0.01s`` -> seconds."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:e-?\d+)?)\s*(s|ms|us)?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"period {text!r}: expected a duration like 1ms, 500us, "
                                         "10ms or 0.001 (seconds)")
    value = float(m.group(1)) * {"s": 1.0, None: 1.0, "ms": 1e-3, "us": 1e-6}[m.group(2)]
    if not 1e-5 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"period {text!r} = {value:g} s: expected 10 us .. 1 s")
    return value


def address_arg(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"address {text!r}: expected HOST:PORT, e.g. 127.0.0.1:50001")
    return host or "127.0.0.1", int(port)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m controller_target",
        description="The joint-control firmware as it would run on the MCU: fixed-period "
                    "executive, encoder/PWM/delay emulation, PD + gravity compensation (or PID), "
                    "Smith predictor, safety state machine; a TCP client of plant_server with a "
                    "JSON-lines admin port for live tuning. Flags override the config file.")
    p.add_argument("--config", metavar="FILE", help="session TOML config (default: embedded defaults)")
    p.add_argument("--connect", type=address_arg, metavar="HOST:PORT",
                   help="plant address (default 127.0.0.1:50001)")
    p.add_argument("--period", type=period_arg, metavar="T", help="control period, e.g. 1ms (default) or 10ms")
    p.add_argument("--mode", choices=("lockstep", "realtime"), help="pacing (must match the plant)")
    p.add_argument("--wire", choices=("raw", "framed"), help="wire format (must match the plant)")
    p.add_argument("--admin-host", metavar="HOST", help="admin address (default 127.0.0.1; others warn)")
    p.add_argument("--admin-port", type=int, metavar="PORT", help="admin JSON-lines port (default 50002; 0 = any)")
    p.add_argument("--no-admin", action="store_true", help="do not open the admin endpoint")
    p.add_argument("--admin-token-file", metavar="FILE",
                   help="write the admin session token here (mode 0600; default "
                        "<runtime dir>/admin-<port>.token); changes need it, estop does not")
    p.add_argument("--connect-timeout", type=float, metavar="S",
                   help="give up connecting to the plant after S seconds (default 10)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (simulated in lockstep); 0 = when the scenario ends")
    p.add_argument("--report", metavar="FILE", help="write the run report as JSON to FILE at exit")
    add_record_arguments(p, "controller")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return p


def config_from_args(args: argparse.Namespace):
    cfg = load(args.config)
    flags = {"link.mode": args.mode, "link.wire": args.wire, "controller.period_s": args.period,
             "link.admin_port": args.admin_port, "link.admin_host": args.admin_host,
             "link.admin_token_file": args.admin_token_file,
             "scenario.duration_s": args.duration, "link.connect_timeout_s": args.connect_timeout,
             "record.path": args.record, "record.viewer": args.viewer}
    if args.connect:
        flags["link.host"], flags["link.port"] = args.connect
    return with_flags(cfg, flags)


def preload() -> None:
    """What every start costs before the arguments matter: the program's imports and the
    firmware's kernels (compiled, or loaded from the cache). ``hil up`` runs this while the
    plant starts (hil/runners/preload.py), ``main`` after it (the firmware then finds them
    compiled)."""
    import controller_target.program  # noqa: F401
    from controller_target.kernels import compile_kernels
    from hil_jit.pinocchio import prefetch

    prefetch()   # the Pinocchio shim (a first run: built, or waited for, meanwhile)
    compile_kernels()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="controller: %(message)s",
                        stream=sys.stderr)
    try:
        cfg = config_from_args(args)
        from controller_target.program import Program
        program = Program(cfg, admin=not args.no_admin)
    except (ConfigError, ProtocolError, ValueError) as exc:
        print(f"controller_target: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"controller_target: error: {exc.strerror or exc}", file=sys.stderr)
        return 2
    hits = {"n": 0}

    def on_signal(signum, _frame) -> None:
        hits["n"] += 1
        if hits["n"] > 1:
            os._exit(130)
        program.executive.request_stop(f"{signal.Signals(signum).name}")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    code, report = program.run()
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1)
    return code


if __name__ == "__main__":
    sys.exit(main())
