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
  (lockstep: one per command received; realtime: at the recorded timing / ``--speed``);
* ``--export csv|npz --out FILE``: the time series, for analysis elsewhere.

The session is ``SESSION.rrd`` (merged by ``hil up``) or, when that file does not exist,
its parts ``SESSION.plant.rrd`` and ``SESSION.controller.rrd``.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import socket
import sys
import time
from pathlib import Path

import numpy as np

import hil_recording as REC
from hil_recording import RecordError
from hil_recording.reader import SessionRecording, read_session

from hil import report as R
from hil.errors import UserError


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
    rec = _read(args.session)
    if args.view:
        return view(rec, web=args.web, web_port=args.web_port, grpc_port=args.grpc_port)
    if args.check:
        result = check(rec, overrides=_parse_set(args.set), inject=_parse_inject(args.inject))
        print(json.dumps(result, indent=1) if args.json else result["message"])
        return 0 if result["ok"] else 1
    if args.serve:
        return serve(rec, host=args.host, port=args.port, speed=args.speed)
    if args.export:
        out = export(rec, args.export, Path(args.out))
        print(f"exported {out['rows']} rows of {len(out['series'])} series to {out['path']}")
        return 0
    rep = summary(rec)
    print(json.dumps(rep, indent=1) if args.json else render_summary(rep))
    return 0


def _read(path: str) -> SessionRecording:
    try:
        return read_session(path)
    except RecordError as exc:
        raise UserError(str(exc), exit_code=2) from None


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


def _need_controller(rec: SessionRecording, what: str) -> None:
    if REC.CONTROLLER not in rec.roles or rec.ticks is None or not len(rec.ticks):
        have = ", ".join(rec.roles) or "nothing"
        raise UserError(f"{rec.paths[0]} has no controller data (it holds: {have}); {what} needs "
                        "the controller's part of the session (the .controller.rrd written by "
                        "controller_target --record)", exit_code=2)


# ---------------------------------------------------------------- summary
def summary(rec: SessionRecording) -> dict:
    """The ``hil up`` report recomputed from the recording, plus a ``recording`` section."""
    from controller_target.metrics import streamed_tracking_metrics
    from hil_timing.stats import LatencyStats

    _need_controller(rec, "the summary")
    cfg = rec.config
    T = cfg.controller.period_s
    ticks = rec.ticks
    k = ticks.tick
    t_s = ticks["t_s"]
    end = rec.end.get(REC.CONTROLLER) or {}
    live = end.get("report") or {}
    # tracking metrics: the ticks where the firmware sampled its metrics (drives on)
    sampled = np.flatnonzero(ticks["sampled"])
    q_ref, q = rec.series.get("controller/q_ref"), rec.series.get("controller/q")
    rows = _rows_at(q.tick, k[sampled]) if q is not None else np.array([], dtype=int)
    keep = rows >= 0
    n = int(rec.info[REC.CONTROLLER]["n"])
    if q is not None and keep.any():
        joints = streamed_tracking_metrics(t_s[sampled][keep], q_ref.values[rows[keep]],
                                           q.values[rows[keep]], T)
    else:
        joints = streamed_tracking_metrics(np.zeros(0), np.zeros((0, n)), np.zeros((0, n)), T)
    events = rec.role_events(REC.CONTROLLER)
    timing = dict(live.get("timing") or {})
    stats = {name: LatencyStats() for name in ("lateness", "compute", "rtt")}
    for name, st in stats.items():
        for v in ticks[name]:
            if not math.isnan(v):
                st.add(float(v))
    link_ups = [e for e in events if e.kind == "link" and e.data["code"] == "link_up"]
    timing.update({
        "ticks": len(ticks), "overruns": int(np.maximum(np.diff(k) - 1, 0).sum()),
        "lateness_us": stats["lateness"].summary_us(), "compute_us": stats["compute"].summary_us(),
        "rtt_us": stats["rtt"].summary_us(), "stale_ticks": int(ticks["stale_ticks"][-1]),
        "reconnects": max(0, len(link_ups) - 1)})
    states = [e.data for e in events if e.kind == "state" and e.data is not None]
    controller = {
        "joints": joints, "timing": timing, "states": states,
        "gain_changes": [e.data for e in events if e.kind == "gain" and e.data is not None],
        "refusals": [e.data for e in events if e.kind == "refusal" and e.data is not None],
        "link_losses": [{"tick": e.at, "code": e.data["code"], "reason": e.data["cause"]}
                        for e in events if e.kind == "link"
                        and e.data["code"] not in ("link_up", "shutdown")],
        "final_state": states[-1]["state"] if states else "BOOT",
        "tasks": live.get("tasks") or [],   # the firmware's task accounting, as timing
        "duration_s": round(float(t_s[-1]) + T, 6),
        "exit": live.get("exit") or _cut_short_text(rec, REC.CONTROLLER),
    }
    plant = (rec.end.get(REC.PLANT) or {}).get("stats") or _plant_counts(rec)
    hil_end = rec.hil_end or {}
    rep = R.merge(controller, plant, mode=cfg.link.mode,
                  scenario=hil_end.get("scenario") or cfg.scenario.name,
                  exit_reason=hil_end.get("exit_reason"))
    rep["recording"] = _recording_info(rec, rep, live, incomplete=not keep.all())
    return rep


def _rows_at(stream_ticks: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row of ``stream_ticks`` holding each wanted tick (-1: not recorded, decimated)."""
    pos = np.searchsorted(stream_ticks, wanted)
    pos = np.minimum(pos, max(len(stream_ticks) - 1, 0))
    ok = len(stream_ticks) > 0
    hit = (stream_ticks[pos] == wanted) if ok else np.zeros(len(wanted), dtype=bool)
    return np.where(hit, pos, -1)


def _plant_counts(rec: SessionRecording) -> dict:
    """What a cut-short plant part still tells: counts from its streams."""
    if REC.PLANT not in rec.roles:
        return {}
    sent, got = rec.wire.get(REC.WIRE_STATE_SENT), rec.wire.get(REC.WIRE_COMMAND_RECEIVED)
    return {"state_frames_sent": len(sent) if sent else 0, "commands": len(got) if got else 0,
            "watchdog_trips": len(rec.role_events(REC.PLANT, "watchdog")),
            "connections": len(rec.role_events(REC.PLANT, "connect")),
            "note": "cut short: counts from the recorded streams"}


def _cut_short_text(rec: SessionRecording, role: str) -> str:
    t = rec.last_time_s(role)
    return (f"cut short: the {role}'s recording ends at t = {t:.3f} s without its end marker "
            "(the process was killed)" if t is not None else f"cut short: no {role} data")


def _recording_info(rec: SessionRecording, rep: dict, live: dict, incomplete: bool) -> dict:
    info = {"files": [str(p) for p in rec.paths], "recording_id": rec.recording_id,
            "roles": rec.roles, "cut_short": rec.cut_short, "cut_short_roles": rec.cut_short_roles,
            "files_without_footer": [str(p) for p in rec.no_footer],
            "last_time_s": {r: rec.last_time_s(r) for r in rec.roles},
            "last_wall_time_s": {r: rec.last_wall_s(r) for r in rec.roles},
            "telemetry_dropped": sum(int((rec.end.get(r) or {}).get("telemetry_dropped", 0))
                                     + int((rec.end.get(r) or {}).get("telemetry_overflow", 0))
                                     for r in rec.roles)
            + sum(int((e.data or {}).get("dropped", 0)) + int((e.data or {}).get("overflow", 0))
                  for e in rec.events if e.kind == "drops" and e.role in rec.cut_short_roles),
            "metrics_from_all_samples": not incomplete}
    if live:
        keys = ("joints", "states", "gain_changes", "refusals", "final_state", "duration_s")
        info["matches_live_report"] = all(rep.get(k) == live.get(k) for k in keys) and all(
            rep["timing"].get(k) == live.get("timing", {}).get(k)
            for k in ("ticks", "lateness_us", "compute_us", "rtt_us", "stale_ticks"))
    return info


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


# ---------------------------------------------------------------- check
def check(rec: SessionRecording, *, overrides: dict | None = None,
          inject: list[tuple[int, dict]] | None = None) -> dict:
    """Re-drive this build's firmware with the recording; ``ok`` if it commands the same.

    Lockstep: through a fresh :class:`LockstepController` (the transport delay lines too),
    fed the received state frames decoded from their recorded bytes; the command frames
    it returns, encoded, must equal the recorded ones byte for byte. Realtime: the firmware
    is given exactly what it was given (k, t_s, the frame after the delay lines) and its
    duty and enable must equal the recorded ones bit for bit.
    """
    from controller_target.firmware import Firmware
    from controller_target.lockstep import LockstepController
    from controller_target.program import nominal_model
    from protocol import Decoder, FrameKind, encode
    from hil_config.schema import ConfigError

    _need_controller(rec, "--check")
    cfg = rec.config
    if overrides:
        from hil.scenarios.assemble import robot_joint_defaults
        from hil_config.schema import with_overrides

        defaults = robot_joint_defaults(cfg)
        try:
            cfg = with_overrides(cfg, overrides, len(defaults["controller.kp"]), defaults)
        except ConfigError as exc:
            raise UserError(f"--set: {exc}") from None
    wire, mode = cfg.link.wire, cfg.link.mode
    fw = Firmware(cfg, nominal_model(cfg))
    n = fw.n
    ticks = rec.ticks
    N = len(ticks)
    rx = rec.wire.get(REC.WIRE_STATE_RECEIVED)
    tx = rec.wire.get(REC.WIRE_COMMAND_SENT)
    if rx is None or tx is None:
        raise UserError(f"{rec.paths[0]}: the controller's wire frames are missing; cannot check")
    k_all = ticks.tick
    ordinal = {int(k): i for i, k in enumerate(k_all)}
    pending = _replayed_events(rec, inject, ordinal, N)
    state_dec = Decoder(FrameKind.STATE, n, wire)
    cmd_dec = Decoder(FrameKind.COMMAND, n, wire)

    def decode(dec, data: bytes):
        dec.feed(data)
        return dec.next_frame()

    t0 = time.perf_counter()
    core = LockstepController(cfg, fw) if mode == "lockstep" else None
    if core is not None:
        rx_at, tx_at = _by_ordinal(rx, ordinal), _by_ordinal(tx, ordinal)
    duty_rec = ticks["duty"]
    divergence = None
    for i in range(N):
        for req in pending.get(i, ()):
            _apply(fw, core, req)
        k = int(k_all[i])
        if core is not None:
            frames = rx_at.get(i)
            sent = tx_at.get(i)
            if not frames or not sent:
                if rec.cut_short:   # a killed writer's last batch may be half written
                    N = i
                    break
                raise UserError(f"{rec.paths[0]}: lockstep tick {k} has no received state frame or "
                                "no sent command in the recording; cannot check it")
            cmd = core.step(k, decode(state_dec, frames[-1]))
            got, want = encode(cmd, wire), sent[0]
            if got != want:
                divergence = _divergence(i, k, float(ticks["t_s"][i]), decode(cmd_dec, want).duty,
                                         decode(cmd_dec, got).duty, want, got)
                break
        else:
            row = int(ticks["frame_row"][i])
            if row >= len(rx.frames) and rec.cut_short:
                N = i
                break
            frame = decode(state_dec, rx.frames[row]) if row >= 0 else None
            duty, enable = fw.tick(k, float(ticks["t_s"][i]), frame)
            if not np.array_equal(duty, duty_rec[i]) or bool(enable) != bool(ticks["enable"][i]):
                divergence = _divergence(i, k, float(ticks["t_s"][i]), duty_rec[i], duty,
                                         bool(ticks["enable"][i]), bool(enable))
                break
    elapsed = time.perf_counter() - t0
    done = divergence["index"] if divergence else N
    result = {"ok": divergence is None, "ticks": N, "ticks_checked": done, "mode": mode,
              "wire": wire, "elapsed_s": round(elapsed, 3),
              "ticks_per_s": round(done / elapsed, 1) if elapsed > 0 else None,
              "divergence": divergence}
    what = ("command frames identical byte for byte" if core is not None else
            "firmware duties and enables identical bit for bit (realtime recording: checked "
            "at the firmware's output)")
    if divergence is None:
        short = (f" (the recording is cut short: checked up to where it ends, tick "
                 f"{int(k_all[N - 1])})" if rec.cut_short and N else "")
        result["message"] = (f"check passed: {N} ticks, {what}{short} ({elapsed:.2f} s, "
                             f"{result['ticks_per_s']:g} ticks/s)")
    else:
        d = divergence
        if d["joint"] is not None:
            result["message"] = (f"first divergence at tick {d['tick']} (t = {d['t_s']:.3f} s), "
                                 f"joint {d['joint']}: recorded duty {d['recorded']:+.9g}, "
                                 f"replayed duty {d['replayed']:+.9g}")
        else:
            result["message"] = (f"first divergence at tick {d['tick']} (t = {d['t_s']:.3f} s): "
                                 f"the duties agree but the frames differ ({d['detail']})")
    return result


def _by_ordinal(cols, ordinal: dict) -> dict:
    out: dict[int, list] = {}
    for k, data in zip(cols.tick, cols.frames):
        i = ordinal.get(int(k))
        if i is not None:
            out.setdefault(i, []).append(data)
    return out


def _replayed_events(rec: SessionRecording, inject, ordinal: dict, N: int) -> dict:
    """tick row -> admin requests / link events to apply before it, in recorded order."""
    out: dict[int, list] = {}
    for e in rec.role_events(REC.CONTROLLER):
        if e.kind in REC.REPLAYED_EVENTS and e.data is not None and 0 <= e.at < N:
            out.setdefault(e.at, []).append((e.kind, e.data))
    for k, req in inject or ():
        i = ordinal.get(k)
        if i is None:
            raise UserError(f"--inject at tick {k}: the recording has ticks "
                            f"{min(ordinal)}..{max(ordinal)}")
        out.setdefault(i, []).append(("admin", {"request": req}))
    return out


def _apply(fw, core, event: tuple) -> None:
    kind, data = event
    if kind == "admin":
        fw.apply_admin(data["request"])
    elif data["code"] == "link_up":
        fw.link_event("link_up", data["cause"])
        if core is not None:
            core.link_reset()
    else:
        fw.link_event(data["code"], data["cause"])


def _divergence(i: int, k: int, t_s: float, recorded, replayed, want, got) -> dict:
    recorded = np.asarray(recorded, dtype=np.float64)
    replayed = np.asarray(replayed, dtype=np.float64)
    diff = np.flatnonzero(recorded != replayed)
    d = {"tick": k, "t_s": t_s, "index": i, "joint": None, "recorded": None, "replayed": None,
         "detail": ""}
    if diff.size:
        j = int(diff[0])
        d.update(joint=j + 1, recorded=float(recorded[j]), replayed=float(replayed[j]))
    elif isinstance(want, bytes):
        d["detail"] = f"recorded {want.hex()}, replayed {got.hex()}"
    else:
        d["detail"] = f"drives enable recorded {want}, replayed {got}"
    return d


# ---------------------------------------------------------------- view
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


# ---------------------------------------------------------------- serve
def serve(rec: SessionRecording, *, host: str, port: int, speed: float) -> int:
    """One controller at a time gets the recorded state frames (framed: after hellos)."""
    from protocol import (CLOSED, NEED_DATA, Decoder, FrameKind, HelloFrame, RefuseFrame,
                          RemoteProtocolError, Role, check_hello, describe_sizes, encode)
    from hil_timing.clock import RealClock

    states = rec.wire.get(REC.WIRE_STATE_SENT) or rec.wire.get(REC.WIRE_STATE_RECEIVED)
    if states is None or not len(states):
        raise UserError(f"{rec.paths[0]} holds no state frames to serve")
    cfg = rec.config
    n = int(next(iter(rec.info.values()))["n"])
    wire, mode = cfg.link.wire, cfg.link.mode
    frames = states.frames
    wall = states.wall_time_s - states.wall_time_s[0]
    try:
        listener = socket.create_server((host, port), reuse_port=False)
    except OSError as exc:
        raise UserError(f"cannot listen on {host}:{port}: {exc.strerror}; choose another --port "
                        "(0 = any free port)", exit_code=1) from None
    bound = listener.getsockname()[1]
    sizes = describe_sizes(n, wire).replace(", ", " ").replace(" B", "B")
    print(f"hil replay ready: {host}:{bound} wire={wire} n={n} {sizes} mode={mode} "
          f"frames={len(frames)} speed={speed:g} from {rec.paths[0]}", flush=True)
    hello = HelloFrame(n, cfg.controller.period_s, mode, Role.PLANT)
    try:
        conn, peer = listener.accept()
    except KeyboardInterrupt:
        listener.close()
        return 0
    listener.close()
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    dec = Decoder(FrameKind.COMMAND, n, wire)
    sent = commands = 0
    reason = "the recording ended"
    clock = RealClock()

    def refuse(text: str) -> None:
        if wire == "framed":
            conn.sendall(encode(RefuseFrame(text), wire))

    def next_command(block: bool):
        """The next decoded frame, None (closed) or NEED_DATA (non-blocking, nothing yet)."""
        while True:
            frame = dec.next_frame()
            if frame is CLOSED:
                return None
            if frame is not NEED_DATA:
                return frame
            conn.setblocking(block)
            try:
                data = conn.recv(65536)
            except BlockingIOError:
                return NEED_DATA
            finally:
                conn.setblocking(True)
            dec.feed(data)

    try:
        if wire == "framed":
            conn.sendall(encode(hello, wire))
            theirs = next_command(True)
            if not isinstance(theirs, HelloFrame):
                raise ConnectionError("the controller did not answer with its hello frame")
            check_hello(hello, theirs)
        if mode == "lockstep":
            for data in frames:
                conn.sendall(data)
                sent += 1
                while True:
                    cmd = next_command(True)
                    if cmd is None:
                        raise ConnectionError("the controller closed the connection")
                    if not isinstance(cmd, HelloFrame):
                        break
                commands += 1
        else:
            t0 = clock.now()
            for data, t in zip(frames, wall):
                clock.sleep_until(t0 + t / speed)
                conn.sendall(data)
                sent += 1
                while (cmd := next_command(False)) is not NEED_DATA:
                    if cmd is None:
                        raise ConnectionError("the controller closed the connection")
                    commands += 1
        refuse("the recording ended")
    except (ConnectionError, OSError, RemoteProtocolError) as exc:
        reason = str(exc) or type(exc).__name__
    except KeyboardInterrupt:
        reason = "interrupted"
    finally:
        conn.close()
    print(f"hil replay: served {sent} of {len(frames)} state frames to {peer[0]}:{peer[1]}, "
          f"{commands} commands received; {reason}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------- export
def export(rec: SessionRecording, fmt: str, out: Path) -> dict:
    """Every time series (Scalars blocks) with its timelines, as npz arrays or one CSV."""
    series = dict(sorted(rec.series.items()))
    if not series:
        raise UserError(f"{rec.paths[0]} holds no time series to export")
    rows = sum(len(s.tick) for s in series.values())
    if fmt == "npz":
        arrays = {}
        for name, s in series.items():
            arrays[name] = s.values
            arrays[f"{name}@tick"] = s.tick
            arrays[f"{name}@sim_time_s"] = s.sim_time_s
            arrays[f"{name}@wall_time_s"] = s.wall_time_s
        if out.suffix != ".npz":
            out = out.with_name(out.name + ".npz")   # what numpy would write anyway
    try:
        if fmt == "npz":
            np.savez_compressed(out, **arrays)
        else:
            _write_csv(rec, series, out)
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc.strerror or exc}; choose another --out "
                        "(its directory must exist)", exit_code=1) from None
    return {"series": list(series), "rows": rows, "path": str(out)}


def _cell(v) -> str:
    """A CSV number: Python's shortest round-trip repr of a float64 (``np.float64(0.001)``
    would be numpy's repr), empty for NaN."""
    v = float(v)
    return "" if math.isnan(v) else repr(v)


def _write_csv(rec: SessionRecording, series: dict, out: Path) -> None:
    """One row per (source, tick): source, tick, sim_time_s, wall_time_s, then one column
    per series (``plant/q[1]`` ...); a source's rows leave the other's columns empty."""
    n_of = {name: s.values.shape[1] for name, s in series.items()}
    columns = [f"{name}[{j + 1}]" for name in series for j in range(n_of[name])]
    buf = io.StringIO()
    buf.write("source,tick,sim_time_s,wall_time_s," + ",".join(columns) + "\n")
    groups: dict[str, list] = {}
    for name in series:
        groups.setdefault(name.split("/", 1)[0], []).append(name)
    start = 0
    offsets = {}
    for name in series:
        offsets[name] = start
        start += n_of[name]
    for source, names in groups.items():
        base = series[names[0]]
        tick = base.tick
        block = np.full((len(tick), len(columns)), np.nan)
        for name in names:
            s = series[name]
            rows = _rows_at(tick, s.tick) if not np.array_equal(s.tick, tick) else np.arange(len(tick))
            ok = rows >= 0
            block[rows[ok], offsets[name]:offsets[name] + n_of[name]] = s.values[ok]
        for i in range(len(tick)):
            cells = [_cell(base.sim_time_s[i]), _cell(base.wall_time_s[i])]
            cells += [_cell(v) for v in block[i]]
            buf.write(f"{source},{int(tick[i])}," + ",".join(cells) + "\n")
    out.write_text(buf.getvalue(), encoding="utf-8")
