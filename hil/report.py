"""The session report: one JSON object (``hil up --json``) and its text rendering.

Schema (docs/architecture.md has the full list):
``mode``, ``scenario``, ``duration_s``, ``joints`` (per joint: ``joint``, ``rmse_rad``,
``max_abs_err_rad``, ``ss_err_rad``, ``ise``, ``overshoot_pct``), ``timing`` (``ticks``,
``overruns``, ``lateness_us`` {p50, p99, p999, max, count}, ``compute_us``, ``rtt_us``,
``stale_ticks``, ``watchdog_trips``, ``reconnects``, ``physics_lateness_us``), ``states``
(transitions: ``tick``, ``t_s``, ``from``, ``state``, ``event``, ``cause``),
``gain_changes``, ``plant`` (the plant's counters), ``exit`` (``ok`` or the reason).
"""

from __future__ import annotations

import math


def merge(controller: dict | None, plant: dict | None, *, mode: str, scenario: str,
          exit_reason: str | None = None) -> dict:
    """One session report from the controller's report and the plant's statistics. Their
    ``recording`` status (protocol.record.RecordWriter.status) is reported only when a part
    stopped early (``recording_stopped``: role -> status), so that a healthy session's report
    is what ``hil replay`` recomputes from the recording."""
    c = controller or {}
    p = {k: v for k, v in (plant or {}).items() if k != "recording"}
    stopped = {role: st for role, st in (("controller", c.get("recording")),
                                         ("plant", (plant or {}).get("recording")))
               if st and not st.get("ok", True)}
    t = dict(c.get("timing") or {})
    t.setdefault("ticks", 0)
    t.setdefault("overruns", 0)
    t.setdefault("lateness_us", {"count": 0, "p50": None, "p99": None, "p999": None, "max": None})
    t["watchdog_trips"] = p.get("watchdog_trips", 0)
    t["physics_lateness_us"] = p.get("physics_lateness_us")
    t["state_frames_dropped"] = p.get("state_frames_dropped", 0)
    exit_ = exit_reason or c.get("exit") or ("ok" if c else "no controller report")
    return {"mode": mode, "scenario": scenario, "duration_s": c.get("duration_s", 0.0),
            "joints": c.get("joints", []), "timing": t, "states": c.get("states", []),
            "gain_changes": c.get("gain_changes", []), "refusals": c.get("refusals", []),
            "link_losses": c.get("link_losses", []), "final_state": c.get("final_state"),
            "plant": p, "exit": exit_, **({"recording_stopped": stopped} if stopped else {})}


def _f(x, fmt: str = ".4g") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, fmt)


def render(rep: dict) -> str:
    lines = [f"scenario {rep['scenario']!r}, mode {rep['mode']}, {rep['duration_s']:.3f} s simulated, "
             f"exit: {rep['exit']}"]
    if rep["joints"]:
        lines.append("joint   rmse [rad]  max|e| [rad]  ss err [rad]   ISE [rad^2 s]  overshoot [%]")
        for j in rep["joints"]:
            lines.append(f"{j['joint']:>5}  {_f(j['rmse_rad']):>11}  {_f(j['max_abs_err_rad']):>12}  "
                         f"{_f(j['ss_err_rad'], '+.3e'):>12}  {_f(j['ise']):>14}  "
                         f"{_f(j['overshoot_pct'], '.3g'):>13}")
    t = rep["timing"]
    lat = t.get("lateness_us") or {}
    line = f"timing: {t['ticks']} ticks, {t['overruns']} overruns"
    if lat.get("count"):
        line += f", release lateness p50/p99/max {lat['p50']}/{lat['p99']}/{lat['max']} us"
    rtt = t.get("rtt_us") or {}
    if rtt.get("count"):
        line += f", round trip p50/p99 {rtt['p50']}/{rtt['p99']} us"
    comp = t.get("compute_us") or {}
    if comp.get("count"):
        line += f", tick compute p99 {comp['p99']} us"
    lines.append(line)
    lines.append(f"        stale ticks {t.get('stale_ticks', 0)}, drive-watchdog trips "
                 f"{t.get('watchdog_trips', 0)}, reconnects {t.get('reconnects', 0)}")
    if rep["states"]:
        lines.append("states:")
        for s in rep["states"]:
            lines.append(f"  t={s['t_s']:9.3f} s  {s['from']:>10} -> {s['state']:<10} {s['event']}: {s['cause']}")
    for g in rep.get("gain_changes", []):
        for key, ch in g["applied"].items():
            lines.append(f"gain change at t={g['t_s']:.3f} s (tick {g['tick']}): {key} {ch['old']} -> {ch['new']}")
    for role, st in rep.get("recording_stopped", {}).items():
        at = st.get("stopped_at_s")
        lines.append(f"recording: the {role}'s part stopped early, at "
                     f"{'t = %.3f s simulated' % at if at is not None else 'its start'}: {st['error']}")
    return "\n".join(lines)


def render_variants(variants: list[tuple[str, dict]]) -> str:
    """Side-by-side steady-state errors (the gravity-comp / payload comparison)."""
    names = [name for name, _ in variants]
    lines = ["steady-state error per joint [rad] (mean of q_ref - q over the last 0.2 s):",
             "joint  " + "  ".join(f"{n:>24}" for n in names)]
    n = max(len(r["joints"]) for _, r in variants)
    for j in range(n):
        cells = []
        for _, r in variants:
            js = r["joints"]
            cells.append(f"{_f(js[j]['ss_err_rad'], '+.3e') if j < len(js) else '-':>24}")
        lines.append(f"{j + 1:>5}  " + "  ".join(cells))
    return "\n".join(lines)
