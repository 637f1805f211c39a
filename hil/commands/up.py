"""``hil up``: launch the plant and the controller, run a scenario, print the report."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from hil import report as R
from hil.admin_client import request
from hil.dash.server import DEFAULT_PORT as DASH_PORT
from hil.status_line import StatusLine
from hil.errors import UserError
from hil.runners.launcher import ProgramsRun, run_programs, run_variants, start_viewer
from hil.scenarios.assemble import effective_config, parse_set, scenario_names


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up", help="launch plant and controller, run a scenario, report",
        description="Start plant_server and controller_target as two processes talking TCP, run "
                    "a scenario on the arm and print a report: tracking error per joint, timing "
                    "and state transitions. Ctrl-C stops both (controller first: drives off).")
    p.add_argument("--mode", choices=("lockstep", "realtime"),
                   help="lockstep (deterministic, as fast as possible; default) or realtime "
                        "(wall clock, two independent clocks as on a rig; use it for hil tune)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="run length in s (simulated in lockstep); 0 = until the scenario ends "
                        "(default)")
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help=f"built-in scenario ({', '.join(scenario_names())}) or a TOML file")
    p.add_argument("--config", metavar="FILE", help="session TOML config (hil config --dump)")
    p.add_argument("--wire", choices=("raw", "framed"), help="wire format (default raw)")
    p.add_argument("--port", type=int, metavar="PORT", help="plant data port (default 50001; 0 = free)")
    p.add_argument("--admin-port", type=int, metavar="PORT",
                   help="controller admin port (default 50002; 0 = free)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a config key, e.g. --set controller.kp[2]=120 (repeatable)")
    p.add_argument("--via-proxy", action="store_true",
                   help="put the fault proxy between plant and controller (ports link.proxy_port, "
                        "link.proxy_control_port: 50011 and 8474); then hil fault add ...")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--workdir", metavar="DIR", help="keep the session files (effective config, "
                   "reports) in DIR instead of a temporary directory")
    p.add_argument("--record", metavar="PATH",
                   help="record the session (rerun) to PATH (.rrd): each program writes its raw "
                        "log (PATH.plant.raw, PATH.controller.raw), converted and merged into PATH "
                        "at the end; look at it with hil replay PATH")
    p.add_argument("--viewer", metavar="MODE",
                   help="live viewer: none (default), spawn (native viewer window), web (serve "
                        "the web viewer on localhost and print its address; it keeps serving "
                        "after the run until Ctrl-C) or a rerun+http://HOST:PORT/proxy URL")
    p.add_argument("--dash", nargs="?", type=int, const=DASH_PORT, metavar="PORT",
                   help=f"serve the tuning page (gains, state, e-stop, live plots) on "
                        f"http://127.0.0.1:PORT/ while the session runs (default port {DASH_PORT}; "
                        "0 = any free port); hil dash does it for a running session")
    p.set_defaults(func=run)


def _overrides(args: argparse.Namespace) -> dict:
    o = parse_set(args.set)
    flags = {"link.mode": args.mode, "scenario.duration_s": args.duration, "link.wire": args.wire,
             "link.port": args.port, "link.admin_port": args.admin_port,
             "record.path": args.record, "record.viewer": args.viewer,
             "link.via_proxy": True if args.via_proxy else None}
    o.update({k: v for k, v in flags.items() if v is not None})
    return o


class _Status:
    """A live status line on a terminal (sim time, state, tracking error, lateness, admin)."""

    def __init__(self, enabled: bool, admin) -> None:
        self.line = StatusLine(enabled=enabled)
        self.admin = admin
        self.last = 0.0

    def poll(self) -> None:
        if not self.line.enabled or self.admin is None or time.monotonic() - self.last < 0.3:
            return
        self.last = time.monotonic()
        try:
            st = request(self.admin, {"cmd": "status"}, timeout_s=0.5)
        except UserError:
            return
        if not st.get("ok"):
            return
        rmse = " ".join(f"{x:.3f}" for x in st.get("rmse_rad", []))
        lat = (st.get("timing") or {}).get("lateness_us") or {}
        text = f"  t={st['t_s']:8.2f} s  {st['state']:<10} rmse [rad] {rmse or '-'}"
        if lat.get("p99") is not None:
            text += f"  lateness p99 {lat['p99']:.0f} us"
        text += f"  admin {self.admin[0]}:{self.admin[1]}"
        self.line.show(text)

    def clear(self) -> None:
        self.line.clear()


def ready_text(admin, token_file: str | None) -> str:
    """The line ``hil up`` prints once both programs are up: where to tune the session."""
    if admin is None:
        return "hil up: session ready (no admin endpoint)"
    where = f"{admin[0]}:{admin[1]}"
    token = f"; changes need the token in {token_file} (hil tune finds it)" if token_file else ""
    return (f"hil up: session ready: admin {where}{token}; e.g. hil tune --admin {where} "
            f"--kp 2=120, hil estop --admin {where}")


class _Console:
    """What ``hil up`` shows while the programs run: the fault proxy's and the session's
    addresses, the tuning page (``--dash``) and the live status line."""

    def __init__(self, tty: bool, dash_port: int | None) -> None:
        self.tty = tty
        self.dash_port = dash_port
        self.dash = None
        self.status = None

    def started(self, launcher) -> None:
        if launcher.proxy is not None:
            c = launcher.proxy.control
            print(f"hil up: fault proxy on {launcher.proxy.listen[0]}:{launcher.proxy.listen[1]}, "
                  f"control {c[0]}:{c[1]} (hil fault add latency --ms 20 --stream downstream "
                  f"--control {c[0]}:{c[1]})", file=sys.stderr)
        print(ready_text(launcher.admin_address, launcher.token_file), file=sys.stderr, flush=True)
        if self.dash_port is not None and launcher.admin_address is not None:
            from hil.commands.dash import start_dash
            self.dash = start_dash(launcher.admin_address, port=self.dash_port,
                                   token_file=launcher.token_file, prefix="hil up")
        self.status = _Status(self.tty, launcher.admin_address)

    def poll(self) -> None:
        self.status.poll()

    def done(self) -> None:
        self.status.clear()

    def close(self) -> None:
        if self.dash is not None:
            self.dash.stop()
            self.dash = None


def _recorded(run: ProgramsRun) -> None:
    if run.recording is not None:
        print(f"hil up: recorded to {run.recording} ({run.recording.stat().st_size / 1e6:.1f} MB); "
              f"hil replay {run.recording}", file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    cfg, variants = effective_config(args.config, args.scenario, _overrides(args))
    cfg, viewer = start_viewer(cfg)
    if viewer is not None and viewer.web_url:
        print(f"hil up: web viewer: {viewer.web_url}", file=sys.stderr, flush=True)
    try:
        return _run(args, cfg, variants)
    finally:
        if viewer is not None and viewer.mode == "web":
            # the web viewer lives in this process's child: keep it up until Ctrl-C
            print(f"hil up: the web viewer keeps serving the session at {viewer.web_url}; "
                  "Ctrl-C to stop", file=sys.stderr, flush=True)
            viewer.serve_until_interrupted()


def _run(args: argparse.Namespace, cfg, variants) -> int:
    tmp = None
    if args.workdir:
        workdir = Path(args.workdir)
    else:
        tmp = workdir = Path(tempfile.mkdtemp(prefix="hil-session-"))
    tty = sys.stderr.isatty() and not args.json
    console = _Console(tty, args.dash)
    dash = ((args.dash, "dash page"),)
    try:
        if not variants:
            one = run_programs(cfg, workdir, console=console, extra_ports=dash)
            _recorded(one)
            print(json.dumps(one.report, indent=1) if args.json else R.render(one.report))
            return one.exit_code

        def show(name: str, one: ProgramsRun) -> None:
            _recorded(one)
            if not args.json:
                print(R.render(one.report))
                print()

        results, code = run_variants(cfg, variants, workdir, console=console, extra_ports=dash,
                                     on_run=show)
        if args.json:
            print(json.dumps({"scenario": cfg.scenario.name, "mode": cfg.link.mode,
                              "variants": [{"name": n, **r} for n, r in results],
                              "exit": "ok" if code == 0 else "failed"}, indent=1))
        else:
            print(R.render_variants(results))
        return code
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
