"""``hil up``: launch the plant and the controller, run a scenario, print the report."""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import sys
import tempfile
import time
from pathlib import Path

from hil import report as R
from hil.admin_client import request
from hil.dash.server import DEFAULT_PORT as DASH_PORT
from hil.status_line import StatusLine
from hil.errors import UserError
from hil.runners.launcher import Launcher, port_holder
from hil.scenarios.assemble import (apply_variant, effective_config, merge_recording, parse_set, scenario_names,
                      variant_record_path, with_recording, write_config)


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
                   help="record the session (rerun) to PATH (.rrd): each program writes its part "
                        "(PATH.plant.rrd, PATH.controller.rrd), merged into PATH at the end; "
                        "look at it with hil replay PATH")
    p.add_argument("--viewer", metavar="MODE",
                   help="live viewer: none (default), spawn (native viewer window), web (serve "
                        "the web viewer on localhost and print its address; it keeps serving "
                        "after the run until Ctrl-C) or a rerun+http://HOST:PORT/proxy URL")
    p.add_argument("--dash", nargs="?", type=int, const=DASH_PORT, metavar="PORT",
                   help=f"serve the tuning page (gains, state, e-stop, live plots) on "
                        f"http://127.0.0.1:PORT/ while the session runs (default port {DASH_PORT}; "
                        "0 = any free port); hil dash does it for a running session")
    p.set_defaults(func=run)


def _joints(cfg) -> int:
    from hil.scenarios.assemble import robot_joint_defaults
    return len(robot_joint_defaults(cfg)["controller.kp"])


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


def run_session(cfg, workdir: Path, *, tty: bool, label: str = "",
                dash_port: int | None = None) -> tuple[dict, int]:
    """One plant + controller session; returns (merged report, exit code)."""
    if cfg.record.path:
        from hil_recording import RecordPathError, check_record_path
        try:
            check_record_path(cfg.record.path)
        except RecordPathError as exc:
            raise UserError(str(exc)) from None
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = with_recording(cfg)
    cfg_path = write_config(cfg, workdir / "session.toml")
    for port, what in ((cfg.link.port, "plant data"), (cfg.link.admin_port, "controller admin"),
                       (dash_port, "dash page")):
        if port and (holder := port_holder(port)):
            raise UserError(f"port {port} ({what}) is in use by {holder}; stop it, or choose "
                            f"another port (--port / --admin-port / --dash PORT, 0 = any free "
                            "port)", exit_code=1)
    proxy_args = None
    if cfg.link.faults and not cfg.link.via_proxy:
        raise UserError(f"link.faults = {list(cfg.link.faults)!r} needs the fault proxy between "
                        "the two programs: add --via-proxy (or set link.via_proxy = true); "
                        "faults can also be added live with hil fault add")
    if cfg.link.via_proxy:
        host = cfg.link.host
        from hil.runners.inprocess_rt import fault_set
        fault_set(cfg, allow_closing=True)   # a bad spec: one message now, not a proxy that fails to start
        proxy_args = dict(listen=(host, cfg.link.proxy_port),
                          control=(host, cfg.link.proxy_control_port), n=_joints(cfg),
                          wire=cfg.link.wire, seed=cfg.plant.seed, faults=tuple(cfg.link.faults))
        for port, what in ((cfg.link.proxy_port, "fault proxy"),
                           (cfg.link.proxy_control_port, "fault proxy control")):
            if port and (holder := port_holder(port)):
                raise UserError(f"port {port} ({what}) is in use by {holder}; stop it, or set "
                                "link.proxy_port / link.proxy_control_port (0 = any free port)",
                                exit_code=1)
    launcher = Launcher(cfg_path, workdir, proxy_args=proxy_args)
    hits = {"n": 0, "signal": signal.SIGINT}

    def on_sigint(signum, frame):
        hits["n"] += 1
        hits["signal"] = hits["signal"] if hits["n"] > 1 else signum
        if hits["n"] > 1:
            launcher.kill()
            raise KeyboardInterrupt
        launcher.interrupt()

    previous = signal.signal(signal.SIGINT, on_sigint)
    previous_term = signal.signal(signal.SIGTERM, on_sigint)
    dash = None
    try:
        launcher.start()
        if launcher.proxy is not None:
            c = launcher.proxy.control
            print(f"hil up: fault proxy on {launcher.proxy.listen[0]}:{launcher.proxy.listen[1]}, "
                  f"control {c[0]}:{c[1]} (hil fault add latency --ms 20 --stream downstream "
                  f"--control {c[0]}:{c[1]})", file=sys.stderr)
        print(ready_text(launcher.admin_address, launcher.token_file), file=sys.stderr, flush=True)
        if launcher.admin_address is not None:   # hil tune --session DIR reads this
            (workdir / "admin.json").write_text(json.dumps(
                {"admin": f"{launcher.admin_address[0]}:{launcher.admin_address[1]}",
                 "token_file": launcher.token_file}))
        if dash_port is not None and launcher.admin_address is not None:
            from hil.commands.dash import start_dash
            dash = start_dash(launcher.admin_address, port=dash_port,
                              token_file=launcher.token_file, prefix="hil up")
        status = _Status(tty, launcher.admin_address)
        result = launcher.wait(on_poll=status.poll)
        status.clear()
    finally:
        if dash is not None:
            dash.stop()
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, previous_term)
    exit_reason = result.failure
    if result.interrupted:
        how = "Ctrl-C" if hits["signal"] == signal.SIGINT else signal.Signals(hits["signal"]).name
        exit_reason = f"interrupted ({how}): controller and plant stopped, drives disabled"
    rep = R.merge(result.controller_report, result.plant_stats, mode=cfg.link.mode,
                  scenario=label or cfg.scenario.name, exit_reason=exit_reason)
    merged = merge_recording(cfg, scenario=label or cfg.scenario.name, exit_reason=exit_reason)
    if merged is not None:
        print(f"hil up: recorded to {merged} ({merged.stat().st_size / 1e6:.1f} MB); "
              f"hil replay {merged}", file=sys.stderr)
    if result.interrupted:
        code = 128 + hits["signal"]   # 130 for Ctrl-C, 143 for SIGTERM, as a shell reports
    elif result.failure or rep["exit"] != "ok":
        code = 1
    else:
        code = 0
    return rep, code


def run(args: argparse.Namespace) -> int:
    cfg, variants = effective_config(args.config, args.scenario, _overrides(args))
    cfg, viewer = start_viewer(cfg)
    try:
        return _run(args, cfg, variants)
    finally:
        if viewer is not None:
            keep_serving(viewer)


def start_viewer(cfg):
    """``--viewer spawn|web``: start one viewer here; both programs stream to its URL."""
    from hil_config.schema import with_overrides
    from hil_recording.viewer import ViewerError, ViewerProcess

    if cfg.record.viewer not in ("spawn", "web"):
        return cfg, None
    try:
        viewer = ViewerProcess(cfg.record.viewer, grpc_port=cfg.record.grpc_port,
                               web_port=cfg.record.web_port)
    except ViewerError as exc:
        raise UserError(str(exc), exit_code=1) from None
    if viewer.web_url:
        print(f"hil up: web viewer: {viewer.web_url}", file=sys.stderr, flush=True)
    return with_overrides(cfg, {"record.viewer": viewer.url}), viewer


def keep_serving(viewer) -> None:
    """The web viewer lives in this process's child: keep it up until Ctrl-C."""
    if viewer.mode != "web":
        return
    print(f"hil up: the web viewer keeps serving the session at {viewer.web_url}; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    viewer.serve_until_interrupted()


def _run(args: argparse.Namespace, cfg, variants) -> int:
    tmp = None
    if args.workdir:
        workdir = Path(args.workdir)
    else:
        tmp = workdir = Path(tempfile.mkdtemp(prefix="hil-session-"))
    tty = sys.stderr.isatty() and not args.json
    try:
        if not variants:
            rep, code = run_session(cfg, workdir, tty=tty, dash_port=args.dash)
            print(json.dumps(rep, indent=1) if args.json else R.render(rep))
            return code
        results = []
        code = 0
        for i, v in enumerate(variants):
            vcfg = apply_variant(cfg, v)
            if cfg.record.path:
                vcfg = with_recording(vcfg, variant_record_path(cfg.record.path, i + 1))
            rep, vcode = run_session(vcfg, workdir / f"variant{i + 1}", tty=tty,
                                     label=f"{cfg.scenario.name}: {v.name}", dash_port=args.dash)
            if (fp := R.fixed_point(vcfg)) is not None:
                rep["fixed_point"] = fp
            results.append((v.name, rep))
            code = max(code, vcode)
            if not args.json:
                print(R.render(rep))
                print()
            if vcode == 130:
                break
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
