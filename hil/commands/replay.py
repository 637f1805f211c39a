"""``hil replay SESSION.rrd``: look at a recorded session again, re-drive a controller with
it, or serve it as a plant.

Modes (one at a time):

* ``--summary`` (default): the report ``hil up`` printed, recomputed from the recording
  (tracking metrics from the recorded q and q_ref through controller_target.metrics,
  timing percentiles from the per-tick timing, transitions and gain changes from the
  events), and whether the recording was cut short and when;
* ``--view``: open it in the native viewer, or ``--web``: serve the web viewer on localhost;
* ``--check``: re-drive a fresh firmware (this build) with the recorded state frames, the
  recorded config and the recorded admin requests and link events at their ticks, and
  compare its command frames with the recorded ones byte for byte (lockstep; realtime
  recordings are checked at the firmware's output, the duty of each tick). Exit 0 if
  identical, else print the first divergence and exit 1;
* ``--serve``: act as a plant on ``--port`` (50001) streaming the recorded state frames
  (lockstep: one per command received; realtime: at the recorded rate times ``--speed``),
  through plant_server's own shell: its refusals, timeouts and command rules apply;
* ``--export csv|npz --out FILE``: the time series, for analysis elsewhere.

The session is ``SESSION.rrd`` (merged by ``hil up``) or, when that file does not exist,
its raw parts ``SESSION.plant.raw`` and ``SESSION.controller.raw`` (a session whose ``hil
up`` was killed, or programs started by hand), which are converted into ``SESSION.rrd``
first (one line says so; the raw parts are kept), or a directory holding one session's raw
parts. Rerun parts of older builds (``SESSION.plant.rrd``, ...) are read as they are.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from hil_recording import RecordError
from hil_recording.reader import SessionRecording, read_session

from hil import report as R
from hil.errors import UserError
from hil.replay.check import check
from hil.replay.export import export
from hil.replay.summary import summary


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="summarise, view, check, serve or export a recorded session",
        description="Replay a session recorded with hil up --record (or the programs' --record): "
                    "recompute its report, open it in the viewer, re-drive this build's "
                    "firmware with it and compare the command frames byte for byte, serve it "
                    "as a plant to any controller, or export its time series.")
    p.add_argument("session", metavar="SESSION.rrd",
                   help="the merged recording, or the session path of its part files")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--summary", action="store_true", help="print the session report (default)")
    g.add_argument("--view", action="store_true", help="open the recording in the viewer")
    g.add_argument("--check", action="store_true",
                   help="re-drive a fresh firmware with the recorded frames; exit 1 at the first "
                        "command that differs")
    g.add_argument("--serve", action="store_true",
                   help="act as a plant that streams the recorded state frames")
    g.add_argument("--export", choices=("csv", "npz"), help="export the time series to --out")
    p.add_argument("--out", metavar="FILE", help="output file of --export")
    p.add_argument("--json", action="store_true", help="--summary/--check: print JSON")
    p.add_argument("--web", action="store_true",
                   help="--view: serve the web viewer on localhost (prints its address) instead "
                        "of opening a window")
    p.add_argument("--web-port", type=int, default=9090, metavar="PORT",
                   help="--view --web: HTTP port (default 9090; 0 = any free port)")
    p.add_argument("--grpc-port", type=int, default=9876, metavar="PORT",
                   help="--view: the viewer's gRPC port (default 9876; 0 = any free port)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="--check: replay with a changed config key, e.g. controller.kp[2]=120")
    p.add_argument("--inject", action="append", metavar="TICK:JSON",
                   help='--check: apply an admin request before a tick, e.g. '
                        '1500:\'{"cmd": "set", "kp": {"2": 120}}\'')
    p.add_argument("--host", default="127.0.0.1", help="--serve: address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=50001,
                   help="--serve: plant data port (default 50001; 0 = any free port)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="--serve, realtime recordings: playback speed factor (default 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.export and not args.out:
        raise UserError("--export needs --out FILE, e.g. --export csv --out session.csv")
    if (args.set or args.inject) and not args.check:
        raise UserError("--set and --inject apply to --check only")
    if not (args.speed > 0 and math.isfinite(args.speed)):
        raise UserError(f"--speed {args.speed!r}: expected a positive factor, e.g. 2 (twice as fast)")
    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: expected a TCP port 0..65535 (0 = any free port)")
    rec = _read(args.session, to_file=args.view)
    if args.view:
        return view(rec, web=args.web, web_port=args.web_port, grpc_port=args.grpc_port)
    if args.check:
        result = check(rec, overrides=_parse_set(args.set), inject=_parse_inject(args.inject))
        print(json.dumps(result, indent=1) if args.json else result["message"])
        return 0 if result["ok"] else 1
    if args.serve:
        return _serve(rec, args)
    if args.export:
        out = export(rec, args.export, Path(args.out))
        print(f"exported {out['rows']} rows of {len(out['series'])} series to {out['path']}")
        return 0
    rep = summary(rec)
    print(json.dumps(rep, indent=1) if args.json else render_summary(rep))
    return 0


def _read(path: str, to_file: bool = False) -> SessionRecording:
    try:
        return read_session(_session_path(Path(path), to_file))
    except RecordError as exc:
        raise UserError(str(exc), exit_code=2) from None


def _session_path(path: Path, to_file: bool) -> Path:
    """The session to read: ``path`` (a directory: the one session whose raw parts it
    holds). A session of raw parts only is converted on the way, with one line saying so;
    into ``path`` itself when ``to_file`` (the viewer needs a rerun file; the raw parts are
    kept), else in memory."""
    from hil_recording import RAW_SUFFIX, convert_session, existing_parts, sessions_in

    if path.is_dir():
        found = sessions_in(path)
        if len(found) != 1:
            raise RecordError(f"{path} is a directory; give the session .rrd file" + (
                f" (it holds the raw parts of {len(found)} sessions: "
                f"{', '.join(p.name for p in found)})" if found else ""))
        path = found[0]
    if path.exists():
        return path
    raws = [p for p in existing_parts(path) if p.name.endswith(RAW_SUFFIX)]
    if not raws:
        return path
    print(f"hil replay: converting the raw parts {', '.join(p.name for p in raws)} (the session "
          f"was not merged: its hil up was killed, or the programs ran alone)"
          + (f" into {path}; the raw parts are kept" if to_file else ""),
          file=sys.stderr, flush=True)
    if to_file:
        try:
            convert_session(path, on_note=lambda line: print(f"hil replay: {line}",
                                                             file=sys.stderr))
        except RecordError as exc:   # (a read-only directory, a full disk)
            print(f"hil replay: {exc}", file=sys.stderr)
    return path


def _parse_set(items: list[str] | None) -> dict:
    from hil.scenarios.assemble import parse_set

    return parse_set(items)


def _parse_inject(items: list[str] | None) -> list[tuple[int, dict]]:
    out = []
    for item in items or []:
        tick, sep, text = item.partition(":")
        try:
            req = json.loads(text) if sep else None
            k = int(tick)
        except ValueError:
            req, k = None, -1
        if not isinstance(req, dict) or "cmd" not in req or k < 0:
            raise UserError(f"--inject {item!r}: expected TICK:JSON with an admin request, e.g. "
                            '1500:\'{"cmd": "set", "kp": {"2": 120}}\'')
        out.append((k, req))
    return out


def _serve(rec: SessionRecording, args: argparse.Namespace) -> int:
    from protocol import describe_sizes
    from hil.replay.serve import serve

    def ready(server, plant, cfg) -> None:
        wire, n = cfg.link.wire, plant.n
        sizes = describe_sizes(n, wire).replace(", ", " ").replace(" B", "B")
        print(f"hil replay ready: {server.host}:{server.bound_port} wire={wire} n={n} {sizes} "
              f"mode={cfg.link.mode} frames={len(plant.frames)} speed={args.speed:g} from "
              f"{rec.paths[0]}", flush=True)

    def done(server, plant, reason: str) -> None:
        st = server.stats
        print(f"hil replay: served {plant.played} of {len(plant.frames)} state frames "
              f"({st.state_frames_sent} sent to {st.connections} controller connection(s), "
              f"{st.refused} refused), {st.commands} commands received; {reason}",
              file=sys.stderr)

    return serve(rec, host=args.host, port=args.port, speed=args.speed, ready=ready, done=done)


def render_summary(rep: dict) -> str:
    lines = [R.render(rep)]
    r = rep["recording"]
    if r["cut_short"]:
        for role in r["cut_short_roles"] or r["roles"]:
            t, w = r["last_time_s"].get(role), r["last_wall_time_s"].get(role)
            when = (f"t = {t:.3f} s simulated, wall clock "
                    f"{time.strftime('%H:%M:%S', time.localtime(w))}.{int(w % 1 * 1000):03d}"
                    if t is not None and w is not None else "no timed data")
            lines.append(f"recording cut short: the {role}'s part ends at {when} (no end marker: "
                         "the process was killed); everything up to there is in the report")
    if r["telemetry_dropped"]:
        lines.append(f"recording: {r['telemetry_dropped']} telemetry row(s) were decimated by the "
                     "recorder (it fell behind); the metrics use the remaining samples")
    if "matches_live_report" in r:
        lines.append("recomputed from the recording; "
                     + ("identical to the report the controller wrote at exit"
                        if r["matches_live_report"] else
                        "DIFFERS from the report the controller wrote at exit"))
    return "\n".join(lines)


def view(rec: SessionRecording, *, web: bool, web_port: int, grpc_port: int) -> int:
    from hil_recording.viewer import ViewerError, ViewerProcess

    try:
        proc = ViewerProcess("web" if web else "spawn", grpc_port=grpc_port, web_port=web_port,
                             files=tuple(rec.paths), what="hil replay --view",
                             hint="add --web to serve the web viewer on localhost instead")
    except ViewerError as exc:
        raise UserError(str(exc), exit_code=1) from None
    if not web:
        print(f"viewer opened on {', '.join(map(str, rec.paths))}", flush=True)
        return 0
    print(f"web viewer: {proc.web_url}  (serving {', '.join(map(str, rec.paths))}; Ctrl-C to stop)",
          flush=True)
    proc.serve_until_interrupted()
    return 0
