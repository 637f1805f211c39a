"""``hil bench soak --minutes N``: the verb (arguments and printing) of the soak benchmark
(:mod:`hil.bench.soak`: a realtime session held for N minutes, read against the machine's
floor)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.bench.soak import GAIN_EVERY_S, GAIN_FACTOR, GAIN_JOINT, run_soak
from hil.errors import UserError


def _q(d: dict | None, keys=("p50", "p99", "p999", "max")) -> str:
    d = d or {}
    return "/".join("-" if d.get(k) is None else f"{d[k]:g}" for k in keys)


def render(r: dict) -> str:
    la = r["load_average"]
    during = la["during_1min_every_10s"]
    load = (f"load average (1/5/15 min) {' '.join(map(str, la['start']))} at the start, "
            f"{' '.join(map(str, la['end']))} at the end"
            + (f"; 1-min load during: mean {during['mean']}, max {during['max']}" if during else ""))
    rec = r["recorded"]
    fl = r["floor"]
    om = fl["over_ms"]
    pm = fl["over_ms_per_min"]
    op = r["operator"]
    rows = [
        ("ticks", f"{r['ticks']:,} ({r['overruns']:,} overruns: cycles skipped)"),
        ("stale-data e-stops", f"{r['stale_estops']} (all e-stops {r['estops']}; "
                               f"recovered by {op['resets']} reset + start)"),
        ("drive-watchdog trips (plant)", f"{r['watchdog_trips']}"),
        ("velocity held after a late release",
         f"{r['velocity_holds']}" if r.get("velocity_holds") is not None
         else "not counted (a result saved before the count existed)"),
        ("release lateness [us] p50/p99/p99.9/max", _q(r["release_lateness_us"])),
        ("tick compute [us] p50/p99/p99.9/max", _q(r["compute_us"])),
        ("plant physics lateness [us] p50/p99/p99.9/max", _q(r["plant_physics_lateness_us"])),
        ("state frames dropped (plant)", f"{r['state_frames_dropped']}"),
        ("reconnects / link losses", f"{r['reconnects']} / {r['link_losses']}"),
        ("recorded", "no" if not rec else f"yes, {rec['path']} ({(rec['bytes'] or 0) / 1e6:.1f} "
                                          f"MB{'' if rec.get('kept', True) else ', removed'})"),
        ("status polls (every 0.3 s)", f"{op['status_polls']} ({op['status_errors']} failed), "
                                       f"reply p50/p99/max {_q(op['status_reply_ms'], ('p50', 'p99', 'max'))} ms"),
        *((f"  status poll failed at t = {t:g} s", why)
          for t, why in op.get("status_error_texts", [])[:5]),
        ("gain changes (kp, and back)", f"{op['gain_changes']} ({op['gain_changes_refused']} "
                                        "refused)"),
        (f"floor: bare spin loop, {fl['mode']}", f"{fl['covered_s']:g} s covered, "
                                                  f"{fl['loops_per_s']:,} readings/s"),
        ("floor: stalls > 1 / 2 / 5 / 10 ms", f"{om['1']} / {om['2']} / {om['5']} / {om['10']} "
                                             f"({pm['1']:g} / {pm['2']:g} / {pm['5']:g} / "
                                             f"{pm['10']:g} per min)"),
        ("floor: longest stall, time stalled", f"{fl['max_ms']:g} ms, {fl['stalled_s']:g} s"),
    ]
    rc = r.get("realtime_cpu_floor")
    if rc:
        ro = rc["over_ms"]
        rows.append((f"realtime CPU {rc['cpu']} during the session: wakes late > 1 / 2 / 5 / 10 ms",
                     f"{ro['1']} / {ro['2']} / {ro['5']} / {ro['10']} (longest {rc['max_ms']:g} "
                     f"ms; SCHED_FIFO 99 sleeper{'' if rc['sched_fifo'] else ' NOT PERMITTED'})"))
    of = r.get("overruns_against_floor")
    if of:
        rows.append(("overrun cycles with the realtime CPU stalled > 1 ms",
                     f"{of['cycles_with_cpu_stall']:,} of {of['cycles_listed']:,} (the program's "
                     f"own: {of['cycles_without']:,}; {of['events']:,} overrun events"
                     + (f", the newest {of['events_listed']:,} listed" if of['events_listed']
                        < of['events'] else "") + ")"))
        if "cycles_with_cpu_slowed" in of:
            rows.append((f"... of the rest, with the CPU running > 2x slow",
                         f"{of['cycles_with_cpu_slowed']:,} (left: {of['cycles_own']:,}; a "
                         f"window at random meets a slow unit {of['chance_of_slowed_window']:.1%}"
                         " of the time)"))
    pl = r.get("plant_late_against_floor")
    if pl:
        trips = pl["watchdog_trips"]
        rows.append(("plant physics late > 5 ms: with the CPU stalled / beyond it",
                     f"{pl['over_5ms'] - pl['beyond_floor']} / {pl['beyond_floor']} (the "
                     f"program's own part at most {pl['own_ms_max']:g} ms"
                     + (f"; {pl['beyond_floor_with_cpu_slowed']} of those with the CPU > 2x slow"
                        if pl.get("slowdowns_measured", True) else "")
                     + (f"; the newest {pl['events_listed']:,} of "
                        f"{pl['events_over_2ms_total']:,} late frames listed"
                        if (pl.get("events_over_2ms_total") or 0) > pl.get("events_listed", 0)
                        else "") + ")"
                     + (f"; watchdog trips with the CPU stalled " + ", ".join(
                         f"{t['cpu_stalled_ms_in_the_55ms_before']:g}" for t in trips[:10])
                        + " ms in the 55 ms before" if trips else "")))
    w = max(len(k) for k, _ in rows)
    lines = [f"hil bench soak: {r['minutes']:g} min realtime, scenario {r['scenario']!r} "
             f"({r['scenario_handling']}), exit: {r['exit']}", load]
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    paired = fl["mode"] == "during" or bool(rc)
    if r["trips"] and not paired:
        shown = ", ".join(f"{t['t_s']:.3f}" for t in r["trips"][:40])
        more = f", ... {len(r['trips']) - 40} more (--json)" if len(r["trips"]) > 40 else ""
        lines.append(f"e-stops at t [s]: {shown}{more} (the probe ran before and after "
                     "the session; --floor-during pairs each trip with it)")
    elif r["trips"]:
        chance = r["chance_of_floor_stall"]
        lines.append(f"e-stops against the floor: {r['trips_with_floor_stall']} of "
                     f"{len(r['trips'])} with the "
                     + ("realtime CPU's sleeper" if rc else "probe")
                     + " stalled > 5 ms while the frames (stale data) or the commands (drives"
                     " off) were missing" + (f" (a moment picked at random: {chance:.0%})"
                                             if chance is not None else "") + ":")
        for t in r["trips"][:30]:
            what = t["floor"]
            if what == "stalled":
                what = f"probe stalled {t['floor_stall_ms']:g} ms"
            elif what == "running":
                gap = t.get("last_floor_gap_end_s_before")
                what = "probe ran" + (f" (its last gap > 1 ms ended {gap * 1e3:.0f} ms before)"
                                      if gap is not None else "")
            why = (f"frame age {t['frame_age_ms']} ms" if t.get("event") == "stale_data"
                   else f"{t.get('event')} ({t.get('value_ms')} ms)" if "value_ms" in t
                   else f"{t.get('event')} ({(t.get('cause') or '').split(':')[0]})")
            lines.append(f"  t={t['t_s']:9.3f} s  {why}  {what}")
        if len(r["trips"]) > 30:
            lines.append(f"  ... {len(r['trips']) - 30} more (--json)")
    if r["trips"] and r["states_dropped"]:
        lines.append(f"  (the controller's report keeps the first and the newest transitions: "
                     f"{r['states_dropped']} in between are not listed; the count above is "
                     "its stale-data counter)")
    if r["per_minute"]:
        lines.append("minute by minute (status at the end of each minute): "
                     "t [s], state, ticks, overruns, stale ticks, 1-min load")
        for m in r["per_minute"]:
            lines.append(f"  {m['t_s']:7.1f}  {m['state']:<10} {m['ticks']:>9} {m['overruns']:>8} "
                         f"{m['stale_ticks']:>6}  {m['load1']:.2f}")
    lines.append(f"note: {fl['note']}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, required=True, metavar="N",
                   help="length of the realtime session in minutes")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--record", nargs="?", const="", metavar="PATH",
                   help="record the session (rerun) to PATH (default: in the work directory, "
                        "removed at the end unless --workdir is given)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--floor-separately", dest="floor_during", action="store_false",
                   help="run the floor probe (a spin loop: it takes a core) for half the soak's "
                        "length before the session and half after (default)")
    g.add_argument("--floor-during", dest="floor_during", action="store_true",
                   help="run the floor probe during the session, to pair each stale-data trip "
                        "with it (the probe's core is then missing from the session)")
    p.set_defaults(floor_during=False)   # (store_false's own default would be True)
    p.add_argument("--floor-minutes", type=float, metavar="M",
                   help="with --floor-separately: probe for M minutes in all, half before and "
                        "half after (default: as long as the soak; an hour's soak then takes "
                        "two hours)")
    p.add_argument("--hold", action="store_true",
                   help="let the scenario hold its last pose when it ends (default: start it "
                        "again)")
    p.add_argument("--gain-every", type=float, default=GAIN_EVERY_S, metavar="S",
                   help=f"change joint {GAIN_JOINT}'s kp by x{GAIN_FACTOR:g} every S s, and back "
                        f"S s later (default {GAIN_EVERY_S:g})")
    p.add_argument("--workdir", metavar="DIR", help="keep the session files in DIR")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", default=[],
                   help="override a config key of the session (passed to hil up), e.g. "
                        "--set controller.rt_priority=0 (repeatable; A/B runs)")


def run(args: argparse.Namespace) -> int:
    if args.minutes <= 0:
        raise UserError(f"--minutes {args.minutes:g}: expected a length > 0 minutes, e.g. "
                        "--minutes 10", exit_code=2)
    if args.floor_minutes is not None and (args.floor_minutes <= 0 or args.floor_during):
        raise UserError(f"--floor-minutes {args.floor_minutes:g}: expected a length > 0 minutes, "
                        "with --floor-separately (the default), not --floor-during",
                        exit_code=2)
    from hil.scenarios.assemble import effective_config, parse_set
    # the session's config as hil up will build it: a bad --set is refused now, not after
    # the first half of the floor probe (ConfigError: one line, exit 2)
    effective_config(None, "default", parse_set(args.set))
    say = (lambda text: None) if args.json else (
        lambda text: print(f"hil bench soak: {text}", file=sys.stderr, flush=True))
    result = run_soak(args.minutes, record=args.record, floor_separately=not args.floor_during,
                      floor_minutes=args.floor_minutes,
                      hold=args.hold, gain_every_s=args.gain_every, sets=args.set,
                      workdir=Path(args.workdir) if args.workdir else None, log=say)
    from hil.bench import machine
    result["machine"] = machine()
    print(json.dumps(result, indent=1) if args.json else render(result))
    code = result["hil_up_exit_code"]
    return code if code in (0, 130) else 1
