"""``hil bench soak --minutes N``: a realtime session held for N minutes, read against the floor.

One ``hil up --mode realtime --duration N*60 --json`` session with the default configuration
(two processes, their time-critical threads sharing one polling CPU) while this process acts as an
operator would: a ``status`` poll every 0.3 s as ``hil up`` does on a terminal, a gain
changed every ~20 s and put back 20 s later (``set``, with the session token), the scenario
started again when it has ended (``--hold``: let it hold), and after a stale-data e-stop a
``reset`` and a ``start``, so that the soak goes on and counts the trips.

Around it the machine's own floor (:mod:`hil.bench.floor`): a bare spin loop in its own
process records every gap over 1 ms, i.e. every time the OS or the hypervisor stopped a
running thread. The probe takes a whole core while it runs, so by default it runs for half
the soak's length before the session and half after (``--floor-separately``): on 2 vCPUs a
probe during the session doubled the session's overruns and stale-data trips and mostly
measured its own contention with the session (docs/benchmarks.md, "soak").
``--floor-during`` runs it during the session instead, and pairs each stale-data trip with
it: was the probe stalled by more than 5 ms while the frames were missing (and how often
is it at a moment picked at random)?

During the session, whatever the spin probe does, the sleeper of :mod:`hil.bench.floor`
runs on the session's realtime CPU (the controller's tick CPU): a SCHED_FIFO 99 thread
that wakes every 0.5 ms, the cyclictest of that CPU, and times a ~10 us unit of work at
each wake (the CPU running slow). It costs ~4 % of the CPU, at SCHED_FIFO 99, and sees
the VM's stalls of the very CPU the session runs on, at the moment they happen: each
stale-data trip is paired with it ("floor": "stalled" when it was kept more than 5 ms
from a wake while the frames were missing).

    hil bench soak --minutes 60                # text table
    hil bench soak --minutes 2 --json          # one JSON object
    hil bench soak --minutes 10 --record       # and record the session (rerun)

Every figure comes with the load average (start, during, end): the machine may be shared.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.admin_client import request
from hil.bench import floor
from hil.errors import UserError
from hil.runners.launcher import _die_with_parent

POLL_S = 0.3            # hil up's status line polls as often
GAIN_EVERY_S = 20.0
LOAD_EVERY_S = 10.0     # the 1-min load average is sampled this often during the session
GAIN_JOINT = 2          # joint number (from 1) whose kp is stepped
GAIN_FACTOR = 1.1
START_TIMEOUT_S = 120.0
TRIP_MARGIN_S = 0.002   # a floor stall pairs with a trip if it overlaps [frame age + this, this]
FAULT_STATES = ("ESTOP", "SAFE_STOP")
MS_VALUED = ("stale_data", "drives_off")   # events whose value is a time in ms
FLOOR_NOTE = ("the floor probe is a bare spin loop in its own process: it takes a whole core "
              "while it runs")


@dataclass
class Operator:
    """What the soak does through the admin port, and what it saw."""

    admin: tuple[str, int]
    token_file: str | None
    hold: bool = False
    gain_every_s: float = GAIN_EVERY_S
    end_s: float = float("inf")        # the session's length: no answer after it is no error
    polls: int = 0
    poll_errors: int = 0
    reply_ms: list = field(default_factory=list)
    anchor: float | None = None        # perf_counter() at the controller's t_s = 0 (its loop start)
    gain_sets: int = 0
    gain_refused: int = 0
    resets: int = 0
    restarts: int = 0                  # start after the scenario ended (looping)
    recover_errors: list = field(default_factory=list)
    poll_error_texts: list = field(default_factory=list)   # (t_s, why) of the first 20
    minutes: list = field(default_factory=list)   # one status timing row per minute
    loads: list = field(default_factory=list)
    _kp0: float | None = None
    _stepped: bool = False
    _next_gain: float = 0.0
    _next_minute: float = 0.0
    _next_load: float = 0.0
    _t_begin: float = 0.0
    _t_s: float = 0.0
    _why: str | None = None

    def begin(self) -> None:
        self._t_begin = time.perf_counter()
        self._next_gain = self._t_begin + self.gain_every_s
        self._next_minute = self._t_begin + 60.0
        self._next_load = self._t_begin + LOAD_EVERY_S

    def _ask(self, req: dict, timeout_s: float = 2.0) -> dict | None:
        self._why = None
        try:
            return request(self.admin, req, timeout_s=timeout_s, token_file=self.token_file)
        except UserError as exc:
            self._why = str(exc)
            return None

    def poll(self) -> None:
        t_send = time.perf_counter()
        st = self._ask({"cmd": "status"}, timeout_s=1.0)
        t_recv = time.perf_counter()
        if st is None or not st.get("ok"):
            if self._t_s < self.end_s - 1.0:
                self.polls += 1
                self.poll_errors += 1
                if len(self.poll_error_texts) < 20:
                    why = self._why if st is None else st.get("error", "refused")
                    self.poll_error_texts.append(
                        (round(self._t_s, 3), f"{why} (after {(t_recv - t_send) * 1e3:.0f} ms)"))
            return
        self.polls += 1
        self._t_s = st["t_s"]
        self.reply_ms.append((t_recv - t_send) * 1e3)
        if "snapshot_age_s" not in st:
            # the snapshot's t_s is a release time before the reply: its smallest distance
            # to a reply is the loop's start on this process's perf_counter
            a = t_recv - st["t_s"]
            self.anchor = a if self.anchor is None else min(self.anchor, a)
        if self._kp0 is None and st.get("gains"):
            self._kp0 = st["gains"]["kp"][GAIN_JOINT - 1]
        self._act(st, t_recv)
        if t_recv >= self._next_load:
            self._next_load += LOAD_EVERY_S
            self.loads.append(os.getloadavg()[0])
        if t_recv >= self._next_minute:
            self._next_minute += 60.0
            self.minutes.append(_timing_row(st, t_recv - self._t_begin))

    def _act(self, st: dict, now: float) -> None:
        state = st["state"]
        last = st.get("last_transition") or {}
        if state == "SAFE_STOP":
            r = self._ask({"cmd": "reset"})
            self.resets += r is not None and bool(r.get("ok"))
            if r is None or not r.get("ok"):
                self.recover_errors.append({"cmd": "reset", "reply": r})
        elif state == "READY":
            r = self._ask({"cmd": "start"})
            if r is None or not r.get("ok"):
                self.recover_errors.append({"cmd": "start", "reply": r})
        elif (state == "HOLD" and not self.hold and last.get("event") == "trajectory_done"):
            r = self._ask({"cmd": "start"})
            self.restarts += r is not None and bool(r.get("ok"))
        if now >= self._next_gain and self._kp0 is not None and state not in FAULT_STATES:
            self._next_gain += self.gain_every_s
            kp = self._kp0 if self._stepped else self._kp0 * GAIN_FACTOR
            r = self._ask({"cmd": "set", "kp": {str(GAIN_JOINT): kp}})
            if r is not None and r.get("ok"):
                self.gain_sets += 1
                self._stepped = not self._stepped
            else:
                self.gain_refused += 1

    def restore_gain(self) -> None:
        if self._stepped and self._kp0 is not None:
            self._ask({"cmd": "set", "kp": {str(GAIN_JOINT): self._kp0}})


def _timing_row(st: dict, t: float) -> dict:
    tm = st.get("timing") or {}
    return {"t_s": round(t, 1), "state": st["state"], "ticks": tm.get("ticks"),
            "overruns": tm.get("overruns"), "stale_ticks": tm.get("stale_ticks"),
            "load1": os.getloadavg()[0]}


def _pct(values: list[float]) -> dict:
    import numpy as np
    if not values:
        return {"count": 0, "p50": None, "p99": None, "max": None}
    a = np.asarray(values)
    return {"count": len(a), "p50": round(float(np.percentile(a, 50)), 3),
            "p99": round(float(np.percentile(a, 99)), 3), "max": round(float(a.max()), 3)}


def _read_admin(workdir: Path, proc: subprocess.Popen, timeout_s: float,
                err_path: Path | None = None) -> dict:
    path = workdir / "admin.json"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists():
            try:
                return json.loads(path.read_text())
            except ValueError:
                pass   # being written
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    try:
        said = [ln for ln in (err_path or workdir / "hil_up.err").read_text().splitlines()
                if ln.strip()]
    except OSError:
        said = []
    raise UserError(f"the soak session did not start (hil up exited with {proc.poll()}"
                    + (f": {said[-1]}" if said else "") + ")", exit_code=1)


def _stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)   # hil up stops the controller first (drives off)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def run_session(seconds: float, workdir: Path, *, record: Path | None, hold: bool,
                gain_every_s: float, sets: list[str] = ()) -> tuple[dict, Operator, dict]:
    """``hil up --mode realtime`` for ``seconds`` with an operator on its admin port; returns
    (hil up's JSON report, the operator, the session's perf_counter span)."""
    session = workdir / "session"
    session.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "hil", "up", "--mode", "realtime", "--duration", f"{seconds:g}",
           "--json", "--workdir", str(session), "--port", "0", "--admin-port", "0"]
    if record is not None:
        cmd += ["--record", str(record)]
    for kv in sets:
        cmd += ["--set", kv]
    # files, not pipes: hil up prints its report at the end, and a report larger than a pipe
    # buffer would block it while this process is still polling
    out_path, err_path = workdir / "hil_up.json", workdir / "hil_up.err"
    with open(out_path, "w", encoding="utf-8") as out, open(err_path, "w", encoding="utf-8") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, start_new_session=True,
                                preexec_fn=_die_with_parent)
    span = {"t0": time.perf_counter()}
    give_up = span["t0"] + START_TIMEOUT_S + seconds + 60.0
    try:
        info = _read_admin(session, proc, START_TIMEOUT_S, err_path)
        host, _, port = info["admin"].rpartition(":")
        op = Operator((host, int(port)), info.get("token_file"), hold=hold,
                      gain_every_s=gain_every_s, end_s=seconds)
        op.begin()
        next_poll = time.perf_counter()
        try:
            while proc.poll() is None and time.perf_counter() < give_up:
                op.poll()
                next_poll = max(next_poll + POLL_S, time.perf_counter())
                time.sleep(max(0.0, next_poll - time.perf_counter()))
        except KeyboardInterrupt:
            op.restore_gain()
    finally:
        _stop(proc)
    span["t1"] = time.perf_counter()
    try:
        rep = json.loads(out_path.read_text())
    except (OSError, ValueError):
        raise UserError(f"hil up printed no report (exit {proc.returncode}); see "
                        f"{err_path}", exit_code=1) from None
    rep["hil_up_exit_code"] = proc.returncode
    try:
        c = json.loads((session / "controller_report.json").read_text())
        rep["states_dropped"] = c.get("states_dropped", 0)
    except (OSError, ValueError):
        rep["states_dropped"] = None
    rep["realtime_settings"] = realtime_settings(session / "session.toml")
    return rep, op, span


def realtime_settings(path: Path) -> dict | None:
    """The session's real-time keys (hil_timing/realtime.py, the plant's physics pacing), as
    the session's effective config file has them; None if it cannot be read."""
    from hil_config.schema import ConfigError, load
    try:
        cfg = load(path)
    except (ConfigError, OSError):
        return None
    keys = ("cpu", "rt_priority", "gc", "cpu_idle")
    return {"controller": {k: getattr(cfg.controller, k) for k in keys},
            "plant": {**{k: getattr(cfg.plant, k) for k in keys},
                      "physics_pacing": cfg.plant.physics_pacing}}


def _trip_window(age_ms: float | None) -> tuple[float, float]:
    """(before, after) a trip at which a floor stall counts as "at that moment": the frame
    stopped coming ``age_ms`` before the trip; plus the anchor's error (a tick or two)."""
    return (age_ms or 6.0) * 1e-3 + TRIP_MARGIN_S, TRIP_MARGIN_S


DRIVE_WATCHDOG_S = 0.05   # plant.cmd_timeout_s by default: a drives_off trip looks back this far


def _event_window(e: dict) -> tuple[float, float]:
    """The window of :func:`_trip_window` for any e-stop: a stale-data trip's frame age; a
    drives_off trip (the plant's drive watchdog tripped: no command reached it for 50 ms)
    the time the plant applied no torque plus the watchdog's 50 ms; otherwise a tick or two."""
    if e.get("event") == "stale_data":
        return _trip_window(e.get("value"))
    if e.get("event") == "drives_off":
        return (e.get("value") or 0.0) * 1e-3 + DRIVE_WATCHDOG_S + TRIP_MARGIN_S, TRIP_MARGIN_S
    return _trip_window(None)


def _trips(rep: dict, op: Operator, probes: list[dict]) -> list[dict]:
    """Each e-stop the session met (stale data, drives off after the plant's watchdog, any
    other), with the floor probe's stalls over 5 ms at that moment."""
    out = []
    for e in rep.get("states", []):
        if e.get("state") != "ESTOP":
            continue
        row = {"t_s": e["t_s"], "from": e["from"], "event": e.get("event")}
        if e.get("event") in MS_VALUED:   # the firmware's figure behind the trip, in ms
            row["value_ms"] = e.get("value")
        else:                              # e.g. torque_assert's torque [N m]: the cause says
            row["value"] = e.get("value")
        row["cause"] = e.get("cause")
        if e.get("event") == "stale_data":
            row["frame_age_ms"] = e.get("value")
        if op.anchor is None:
            row["floor"] = "no time anchor (no status reply)"
        else:
            t = op.anchor + e["t_s"]
            probe = next((p for p in probes if floor.covers(p, t)), None)
            if probe is None:
                row["floor"] = "not running"
            else:
                near = floor.stalls_near(probe, t, *_event_window(e))
                row["floor"] = "stalled" if near else "running"
                row["floor_stall_ms"] = round(max(g for _, g in near) * 1e3, 2) if near else None
                ahead = [max(0.0, t - (s + g)) for s, g in probe["gaps"] if s <= t]
                row["last_floor_gap_end_s_before"] = round(min(ahead), 4) if ahead else None
        out.append(row)
    return out


def overruns_against_floor(rep: dict, op: Operator, sleepers: list[dict],
                           period_s: float = 1e-3) -> dict | None:
    """The overrun cycles whose iteration met a stall of the realtime CPU (the sleeper late
    by more than 1 ms within [release - 1 ms, release + (skipped + 1) periods]): what the
    machine took, against what the program's own long iterations cost."""
    events = (rep.get("timing") or {}).get("overrun_events")
    if not sleepers or op.anchor is None or events is None:
        return None
    s = sleepers[0]
    slow = [t for t, _ in s.get("slow") or []]
    with_stall = with_slow = cycles = 0
    for t_s, skipped in events:
        t = op.anchor + t_s
        cycles += skipped
        if not floor.covers(s, t):
            continue
        if floor.stalls_near(s, t, period_s, (skipped + 1) * period_s, over_s=1e-3):
            with_stall += skipped
        elif floor.any_between(slow, t - period_s, t + (skipped + 1) * period_s):
            with_slow += skipped
    total = (rep.get("timing") or {}).get("overrun_events_total", len(events))
    out = {"events": total, "events_listed": len(events), "cycles_listed": cycles,
           "cycles_with_cpu_stall": with_stall, "cycles_without": cycles - with_stall,
           "note": "overrun cycles of the listed events whose iteration met a stall > 1 ms of "
                   "the realtime CPU's sleeper (the machine's), and the rest (the program's)"}
    if "slow" in s:
        # a window of an overrun's length (the median: most skip one cycle) put at random
        span = s["t1"] - s["t0"]
        n = 4000
        hits = sum(floor.any_between(slow, s["t0"] + (i + 0.5) * span / n - period_s,
                                s["t0"] + (i + 0.5) * span / n + 2 * period_s) for i in range(n))
        out.update(cycles_with_cpu_slowed=with_slow,
                   cycles_own=cycles - with_stall - with_slow,
                   chance_of_slowed_window=round(hits / n, 4),
                   note_slowed=f"of the rest, those whose iteration met a unit of the sleeper's "
                               f"work {floor.SLOW_FACTOR:g}x slower than usual (the CPU running "
                               "slow, not stopped); chance_of_slowed_window: how often a 3 ms "
                               "window put at random meets one")
    return out


LATE_OVER_S = 5e-3       # the bound: physics late by more than this ...
STALL_LOOKBACK_S = 5e-3  # ... counting the CPU's stalls from this long before the deadline


def plant_late_against_floor(rep: dict, sleepers: list[dict],
                             stop_t: float | None = None) -> dict | None:
    """The plant's physics against the realtime CPU's sleeper: each frame deadline released
    more than ``LATE_OVER_S`` late (the drive watchdog, applied at every substep in
    simulated time, acts that late in wall-clock time), with how long the sleeper saw the
    CPU taken from ``STALL_LOOKBACK_S`` before the deadline to the release, and the rest,
    the program's own part; each drive-watchdog trip with the CPU's stalls in the
    watchdog's window before it. Times are CLOCK_MONOTONIC in both processes. Those after
    ``stop_t`` (the session's stop: the controller e-stopped on request, drives off, and
    winds down) are only counted."""
    t = rep.get("timing") or {}
    events = t.get("physics_late_events")
    if not sleepers or events is None:
        return None
    s = sleepers[0]
    late = []
    after_stop = trips_after_stop = 0
    for deadline, late_ms in events:
        if late_ms * 1e-3 <= LATE_OVER_S or not floor.covers(s, deadline):
            continue
        if stop_t is not None and deadline > stop_t:
            after_stop += 1
            continue
        stalled = floor.stalled_s(s, deadline - STALL_LOOKBACK_S, deadline + late_ms * 1e-3)
        late.append({"t": deadline, "late_ms": late_ms, "cpu_stalled_ms": round(stalled * 1e3, 2),
                     "own_ms": round(max(0.0, late_ms - stalled * 1e3), 2)})
    trips = []
    for (when,) in t.get("watchdog_events") or []:
        if not floor.covers(s, when):
            continue
        if stop_t is not None and when > stop_t:
            trips_after_stop += 1
        else:
            window = DRIVE_WATCHDOG_S + STALL_LOOKBACK_S
            trips.append({"t": when, "cpu_stalled_ms_in_the_55ms_before": round(
                floor.stalled_s(s, when - window, when) * 1e3, 2)})
    beyond = [e for e in late if e["own_ms"] > LATE_OVER_S * 1e3]
    slow = [t for t, _ in s.get("slow") or []]
    for e in beyond:
        if "slow" in s:   # the CPU running slow (not stopped) meanwhile: the sleeper's units
            e["cpu_slowed"] = floor.any_between(slow, e["t"] - STALL_LOOKBACK_S,
                                           e["t"] + e["late_ms"] * 1e-3)
    t0 = s["t0"]
    for e in late + trips:
        e["t"] = round(e["t"] - t0, 4)   # from the sleeper's start
    return {"over_5ms": len(late), "beyond_floor": len(beyond), "after_stop": after_stop,
            "watchdog_trips_after_stop": trips_after_stop,
            "events_listed": len(events), "slowdowns_measured": "slow" in s,
            "beyond_floor_with_cpu_slowed": sum(bool(e.get("cpu_slowed")) for e in beyond),
            "own_ms_max": max((e["own_ms"] for e in late), default=0.0),
            "events_over_2ms_total": t.get("physics_late_events_total"),
            "late": late[:50], "watchdog_trips": trips,
            "note": "frame deadlines of the plant's physics released > 5 ms late; cpu_stalled_ms: "
                    "the realtime CPU's sleeper late in [deadline - 5 ms, release] (the "
                    "machine's), own_ms the rest (the program's); beyond_floor: own_ms > 5 ms"}


def _stop_t(rep: dict, op: Operator) -> float | None:
    """When the session was stopped (``hil up``'s e-stop on request at its end), on the
    soak's clock, or None."""
    stops = [e["t_s"] for e in rep.get("states", [])
             if e.get("state") == "ESTOP" and e.get("event") == "estop_request"]
    return op.anchor + stops[-1] if stops and op.anchor is not None else None


def chance_of_stall(probes: list[dict], window: tuple[float, float], samples: int = 2000) -> float | None:
    """How often a moment picked at random (evenly over the probe's time) finds the probe
    stalled > 5 ms within ``window``: what the trips' pairing is to be compared with."""
    hits = n = 0
    for p in probes:
        span = p["t1"] - p["t0"]
        k = max(1, int(samples * span / sum(q["t1"] - q["t0"] for q in probes)))
        for i in range(k):
            t = p["t0"] + (i + 0.5) * span / k
            hits += bool(floor.stalls_near(p, t, *window))
            n += 1
    return round(hits / n, 3) if n else None


def _loads() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_soak(minutes: float, *, record: str | None = None,
             floor_separately: bool = True, floor_minutes: float | None = None,
             hold: bool = False,
             gain_every_s: float = GAIN_EVERY_S, workdir: Path | None = None,
             sets: list[str] = (), log=lambda text: None) -> dict:
    """The soak; returns the result (see :func:`render`). ``record``: a path, or "" for one
    in the work directory; ``sets``: config overrides of the session (``KEY=VALUE``)."""
    seconds = minutes * 60.0
    tmp = None
    if workdir is None:
        tmp = workdir = Path(tempfile.mkdtemp(prefix="hil-soak-"))
    workdir.mkdir(parents=True, exist_ok=True)
    rec_path = None if record is None else Path(record or workdir / "soak.rrd")
    load_start = _loads()
    probes: list[dict] = []
    try:
        alone_s = (seconds if floor_minutes is None else floor_minutes * 60.0) / 2
        if floor_separately:
            log(f"floor probe alone for {alone_s:g} s ...")
            probes.append(floor.measure(alone_s))
        probe = beside = None
        sleepers: list[dict] = []
        try:   # (a probe started is stopped whatever happens next: a Ctrl-C as the second starts)
            if not floor_separately:
                probe = floor.start(seconds + START_TIMEOUT_S + 60.0)
            rt_cpu = realtime_cpu(sets)
            if rt_cpu is not None:
                beside = floor.start(seconds + START_TIMEOUT_S + 60.0, sleeper_cpu=rt_cpu)
            log(f"realtime session for {seconds:g} s ...")
            rep, op, span = run_session(seconds, workdir, record=rec_path, hold=hold,
                                        gain_every_s=gain_every_s, sets=sets)
        finally:
            if probe is not None:
                probes.append(probe.result())
            if beside is not None:
                sleepers.append(beside.result())
        load_end = _loads()
        if floor_separately and rep.get("hil_up_exit_code") != 130:   # not after a Ctrl-C
            log(f"floor probe alone for {alone_s:g} s ...")
            probes.append(floor.measure(alone_s))
            load_end = _loads()
        result = summarize(rep, op, span, probes, minutes=minutes,
                           floor_mode="separately" if floor_separately else "during",
                           record=rec_path, hold=hold, loads=(load_start, op.loads, load_end),
                           sleepers=sleepers)
        if rec_path is not None and tmp is not None and record == "":
            result["recorded"]["kept"] = False   # the work directory goes
        elif rec_path is not None:
            result["recorded"]["kept"] = True
        result["workdir"] = None if tmp is not None else str(workdir)
        result["sets"] = list(sets)
        return result
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def realtime_cpu(sets=()) -> int | None:
    """The session's realtime CPU (its controller's tick thread's, from ``controller.cpu``
    as ``sets`` leave it), or None (not pinned, one CPU, or a value the session refuses)."""
    from hil.scenarios.assemble import parse_set
    from hil_timing.realtime import critical_cpu
    try:
        return critical_cpu(parse_set(list(sets)).get("controller.cpu", "auto"), "controller")
    except (ValueError, UserError):
        return None   # hil up says what is wrong with it


def summarize(rep: dict, op: Operator, span: dict, probes: list[dict], *, minutes: float,
              floor_mode: str, record: Path | None, hold: bool, loads,
              sleepers: list[dict] = ()) -> dict:
    t = rep["timing"]
    states = rep.get("states", [])
    stale = [e for e in states if e.get("event") == "stale_data"]
    estops = [e for e in states if e.get("state") == "ESTOP"]
    # a trip is paired with the probe that ran during the session on its CPU, if any
    pairing = list(sleepers) or (probes if floor_mode == "during" else [])
    trips = _trips(rep, op, pairing or probes)
    merged = {"t0": min(p["t0"] for p in probes), "t1": max(p["t1"] for p in probes),
              "loops": sum(p["loops"] for p in probes),
              "gaps": [g for p in probes for g in p["gaps"]]}
    fl = floor.summarize(merged)
    fl["covered_s"] = round(sum(p["t1"] - p["t0"] for p in probes), 3)
    fl["mode"] = floor_mode
    fl["note"] = FLOOR_NOTE + ("" if floor_mode == "during" else
                               "; run before and after the session, not during it")
    if floor_mode == "during":
        fl["overlap_s"] = round(min(span["t1"], merged["t1"]) - max(span["t0"], merged["t0"]), 3)
    size = record.stat().st_size if record is not None and record.exists() else None
    load_start, load_during, load_end = loads
    return {
        "minutes": minutes, "mode": rep.get("mode"), "scenario": rep.get("scenario"),
        "scenario_handling": "hold" if hold else "loop (start again when it ends)",
        "exit": rep.get("exit"), "hil_up_exit_code": rep.get("hil_up_exit_code"),
        "session_wall_s": round(span["t1"] - span["t0"], 2),
        "load_average": {"start": load_start, "end": load_end,
                         "during_1min_every_10s": {"mean": round(sum(load_during) / len(load_during), 2),
                                         "max": round(max(load_during), 2)} if load_during
                         else None},
        "ticks": t.get("ticks"), "overruns": t.get("overruns"),
        "stale_estops": max(len(stale), t.get("stale_ticks") or 0), "estops": len(estops),
        "stale_ticks": t.get("stale_ticks"), "watchdog_trips": t.get("watchdog_trips"),
        "velocity_holds": t.get("velocity_holds"),
        "states_dropped": rep.get("states_dropped"),
        "release_lateness_us": t.get("lateness_us"), "compute_us": t.get("compute_us"),
        "plant_physics_lateness_us": t.get("physics_lateness_us"),
        "state_frames_dropped": t.get("state_frames_dropped"),
        "reconnects": t.get("reconnects"), "link_losses": len(rep.get("link_losses", [])),
        "recorded": {"path": str(record), "bytes": size} if record is not None else False,
        "realtime_settings": rep.get("realtime_settings"),
        "operator": {"status_polls": op.polls, "status_errors": op.poll_errors,
                     "status_error_texts": op.poll_error_texts,
                     "status_reply_ms": _pct(op.reply_ms), "gain_changes": op.gain_sets,
                     "gain_changes_refused": op.gain_refused,
                     "gain_changes_in_report": len(rep.get("gain_changes", [])),
                     "resets": op.resets, "scenario_restarts": op.restarts,
                     "recover_errors": op.recover_errors[:20]},
        "per_minute": op.minutes,
        "floor": fl,
        "trips": trips,
        "realtime_cpu_floor": _sleeper_summary(sleepers, span),
        "overruns_against_floor": overruns_against_floor(rep, op, list(sleepers)),
        "plant_late_against_floor": plant_late_against_floor(rep, list(sleepers),
                                                             _stop_t(rep, op)),
        "trips_with_floor_stall": sum(r.get("floor") == "stalled" for r in trips),
        "stale_trips_with_floor_stall": sum(r.get("floor") == "stalled" for r in trips
                                            if r.get("event") == "stale_data"),
        "chance_of_floor_stall": chance_of_stall(pairing, _trip_window(None))
        if pairing else None,
    }


def _sleeper_summary(sleepers: list[dict], span: dict) -> dict | None:
    """The realtime CPU's sleeper during the session (module docstring), or None."""
    if not sleepers:
        return None
    s = sleepers[0]
    out = floor.summarize(s)
    out.update(cpu=s.get("cpu"), sched_fifo=s.get("fifo"), period_s=s.get("period_s"),
               overlap_s=round(min(span["t1"], s["t1"]) - max(span["t0"], s["t0"]), 3),
               note="a SCHED_FIFO 99 thread on the session's realtime CPU waking every "
                    "0.5 ms: its wakes late by more than the level (a lower bound of the "
                    "VM's stall of that CPU)" + ("" if s.get("fifo") else
                                                "; SCHED_FIFO was not permitted, so these "
                                                "are scheduling delays, not the machine's"))
    return out
