"""``hil replay --summary``: the report ``hil up`` printed, recomputed from the recording."""

from __future__ import annotations

import math

import numpy as np

import hil_recording as REC
from hil_recording.reader import SessionRecording

from hil import report as R
from hil.replay.common import need_controller, rows_at


def summary(rec: SessionRecording) -> dict:
    """The ``hil up`` report recomputed from the recording, plus a ``recording`` section."""
    from controller_target.metrics import streamed_tracking_metrics
    from hil_timing.stats import LatencyStats

    need_controller(rec, "the summary")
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
    rows = rows_at(q.tick, k[sampled]) if q is not None else np.array([], dtype=int)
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
