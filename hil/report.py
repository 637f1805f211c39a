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
    ``recording`` status (hil_recording.writer.RecordWriter.status) is reported only when a part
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
    for key in ("physics_late_events", "physics_late_events_total", "watchdog_events",
                "watchdog_events_total"):
        if key in p:
            t[key] = p[key]
    t["state_frames_dropped"] = p.get("state_frames_dropped", 0)
    exit_ = exit_reason or c.get("exit") or ("ok" if c else "no controller report")
    return {"mode": mode, "scenario": scenario, "duration_s": c.get("duration_s", 0.0),
            "joints": c.get("joints", []), "timing": t, "states": c.get("states", []),
            "gain_changes": c.get("gain_changes", []), "refusals": c.get("refusals", []),
            "link_losses": c.get("link_losses", []), "final_state": c.get("final_state"),
            "tasks": c.get("tasks", []),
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
    for task in rep.get("tasks") or []:
        ex = task.get("exec_us") or {}
        lines.append(f"        task {task['task']:<10} {task['rate_hz']:g} Hz: {task['releases']} "
                     f"releases, {task['overruns']} overruns (exec > period), exec p99/max "
                     f"{_f(ex.get('p99'))}/{_f(ex.get('max'))} us")
    holds = t.get("velocity_holds")
    lines.append(f"        stale ticks {t.get('stale_ticks', 0)}, "
                 + (f"velocity holds {holds}, " if holds is not None else "")
                 + f"drive-watchdog trips {t.get('watchdog_trips', 0)}, "
                 f"reconnects {t.get('reconnects', 0)}")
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


def fixed_point(cfg) -> dict | None:
    """The analytic rest point of a hold scenario (every waypoint = q0), per joint, or None.

    ``ss_err_rad``: e = q_ref - q where the law comes to rest, from
    :func:`controller_target.control.pd.hold_fixed_point` on the TRUE arm's gravity (the
    plant's model, payload included) against the law's nominal compensation;
    ``band_rad``: with plant friction on, the interval [lo, hi] in which a joint stuck by its
    Coulomb friction (+-Tc of the true drive) may rest instead; None without friction.
    """
    import numpy as np

    from controller_target.control.friction import FrictionCompParams, friction_compensation
    from controller_target.control.pd import hold_fixed_point
    from controller_target.gains import default_gains
    from controller_target.program import nominal_model
    from hil_config.schema import joint_vector
    from robot_model import RobotModel

    true = RobotModel.from_config(cfg.robot)
    sc = cfg.scenario
    q_ref = true.pose(sc.q0)
    if any(isinstance(w, dict) or not np.allclose(true.pose(w), q_ref) for w in sc.waypoints):
        return None
    c = cfg.controller
    n = true.n
    nominal = nominal_model(cfg)
    if c.law == "pid" and any(joint_vector(c.ki, n, "controller.ki")):
        zero = [0.0] * n
        return {"ss_err_rad": zero, "band_rad": None, "law": "PID: the integral removes it"}
    kp = np.array(joint_vector(c.kp, n, "controller.kp", default_gains(nominal)[0]))
    comp = None
    if c.friction.compensation == "nominal":
        fp = FrictionCompParams.from_config(c.friction, nominal.drive)
        temp = np.full(n, cfg.plant.thermal.ambient_c)
        comp = lambda e: friction_compensation(e, np.zeros(n), np.zeros(n), temp, fp)  # noqa: E731
    g_comp = nominal.gravload if c.gravity_comp else None
    solve = lambda off: hold_fixed_point(q_ref, kp, true.gravload, g_comp, comp, off)  # noqa: E731
    clean = lambda e: [0.0 if abs(x) < 1e-12 else float(x) for x in e]  # noqa: E731
    band = None
    if cfg.plant.friction != "none":
        # stuck while the net torque -Tc- <= tau_law - g <= Tc+ (the true drive's levels)
        tc = np.abs(true.drive.coulomb_joint_nm)
        band = [list(b) for b in zip(clean(solve(-tc[:, 1])), clean(solve(tc[:, 0])))]
    return {"ss_err_rad": clean(solve(0.0)), "band_rad": band,
            "law": ("PD" + (" + G" if g_comp else "") + (" + friction comp" if comp else ""))}


VARIANT_METRICS = (("rmse_rad", "rmse [rad]", ".3e"), ("ss_err_rad", "ss err [rad]", "+.3e"),
                   ("overshoot_pct", "overshoot [%]", ".3g"), ("max_abs_err_rad", "max|e| [rad]", ".3e"))


def _ending(rep: dict) -> str:
    """How the variant's run ended: its state at the end (before the shutdown at the end of a
    fixed-length run), or the fault that e-stopped it."""
    states = [s for s in rep.get("states", [])
              if not (s.get("event") == "estop_request" and "shutting down" in s.get("cause", ""))]
    fault = next((s for s in states if s.get("state") == "ESTOP"), None)
    if fault is None:
        final = states[-1]["state"] if states else (rep.get("final_state") or "-")
        return f"{final}, exit {rep.get('exit', '-')}"
    return (f"e-stopped: {fault['event']} at t = {fault['t_s']:.3f} s "
            "(metrics cover the ticks until then)")


def render_variants(variants: list[tuple[str, dict]]) -> str:
    """The variants side by side: one row per variant and metric, one column per joint.

    A variant whose report carries ``fixed_point`` (a hold scenario) gets its analytic rest
    point (and, with plant friction, the band a stuck joint may rest in) under its measured
    steady-state error: the gravity-comp comparison of seed 000."""
    n = max(len(r["joints"]) for _, r in variants)
    holds = all(r.get("fixed_point") for _, r in variants)
    metrics = [m for m in VARIANT_METRICS if not (holds and m[0] in ("overshoot_pct", "rmse_rad"))]
    width = max(len(name) for name, _ in variants) + 2
    head = " " * width + f"{'':<15}" + "".join(f"{'joint ' + str(j + 1):>12}" for j in range(n))
    lines = ["comparison per joint (ss err = mean of q_ref - q over the last 0.2 s"
             + ("; analytic = the law's rest point on the true arm" if holds else "") + "):", head]
    for name, r in variants:
        js = r["joints"]
        label = name
        for key, title, fmt in metrics:
            cells = "".join(f"{_f(js[j].get(key), fmt) if j < len(js) else '-':>12}" for j in range(n))
            lines.append(f"{label:<{width}}{title:<15}{cells}")
            label = ""
        lag = [js[j].get("rmse_lag_comp_rad") for j in range(len(js))]
        if any(x is not None for x in lag):
            lines.append(f"{'':<{width}}{'rmse lag-comp':<15}"
                         + "".join(f"{_f(x, '.3e'):>12}" for x in lag))
        lines.append(f"{'':<{width}}{'ended':<15}{_ending(r)}")
        fp = r.get("fixed_point")
        if fp:
            cells = "".join(f"{fp['ss_err_rad'][j]:>+12.3e}" for j in range(n))
            lines.append(f"{'':<{width}}{'analytic':<15}{cells}")
            if fp.get("band_rad"):
                lines.append(f"{'':<{width}}{'rest band':<15}" + "".join(
                    f"{'%+.3f' % fp['band_rad'][j][0]:>12}" for j in range(n)))
                lines.append(f"{'':<{width}}{'  (lo..hi)':<15}" + "".join(
                    f"{'%+.3f' % fp['band_rad'][j][1]:>12}" for j in range(n)))
    return "\n".join(lines)
