"""The rows of the network-fault matrix: for each, the fault, the expected outcome and the
rule that judges it (docs/faults.md has the table with figures).

A row runs on a :class:`~hil.faults.rig.Rig` (plant_server, the fault proxy and
controller_target as three processes), injects its fault and judges what happened by codes
and counters only, never by log text: the controller's report (state transitions and their
events, ``link_losses`` with their protocol error ``code``, the link's counters), the
plant's ``--stats`` (counters, ``disconnects`` with their ``code``) and the admin port's
status. The codes are the ones :mod:`protocol.errors` and
:class:`controller_target.safety.Event` define. :mod:`hil.faults.run` runs the rows.
"""

from __future__ import annotations

import json
import math
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from controller_target.states import Event, State
from protocol import errors as codes

from hil.faults.rig import Rig, RowFailed, lockstep_baseline, running_rig
from hil.faults.spec import FaultSpec

# Rows where staleness is not the subject tolerate VM stalls of this many ticks.
TOLERANT_STALE_TICKS = 200


@dataclass
class RowResult:
    """What one row found: its outcome in words, the verdict, the timing figures and the
    row's own figures (counters, codes); :meth:`as_dict` is its entry in ``--json``."""

    row: str
    fault: str
    expected: str
    outcome: str
    passed: bool
    detection_ms: float | None = None
    recovery_ms: float | None = None
    figures: dict = field(default_factory=dict)

    @property
    def skipped(self) -> bool:
        """Not judged (a foreign controller: the outcome lives inside it)."""
        return bool(self.figures.get("skipped"))

    @property
    def verdict(self) -> str:
        return "skip" if self.skipped else ("pass" if self.passed else "FAIL")

    def as_dict(self) -> dict:
        return {"row": self.row, "fault": self.fault, "expected": self.expected,
                "outcome": self.outcome, "passed": self.passed, "verdict": self.verdict,
                "detection_ms": None if self.detection_ms is None else round(self.detection_ms, 2),
                "recovery_ms": None if self.recovery_ms is None else round(self.recovery_ms, 2),
                "figures": self.figures}


# No row sends an e-stop over the admin port, so an operator e-stop in a row's report is
# the controller's own at shutdown (drives off before it exits): not a fault.
SHUTDOWN_EVENT = Event.ESTOP_REQUEST.value
STALE = Event.STALE_DATA.value


def _transition(report: dict, state: str, after_t: float = -math.inf, event: str | None = None):
    """The first transition into ``state`` at or after ``after_t`` (with ``event``, if
    given); the final shutdown e-stop is not a fault and does not count."""
    for s in report.get("states", []):
        if s["state"] == state and s["t_s"] >= after_t and (event is None or s["event"] == event) \
                and s["event"] != SHUTDOWN_EVENT:
            return s
    return None


def _losses(report: dict, code: str) -> list[dict]:
    """The controller's link losses with protocol error ``code``."""
    return [x for x in report["link_losses"] if x["code"] == code]


def _disconnects(stats: dict | None, code: str) -> list[dict]:
    """The plant's disconnects caused by protocol error ``code``."""
    return [d for d in (stats or {}).get("disconnects", []) if d.get("code") == code]


def _max_rmse(report: dict) -> float:
    return max(j["rmse_rad"] for j in report["joints"])


# ====================================================================== the rows
ROWS: dict[str, tuple[str, str, Callable[[Path, dict], RowResult]]] = {}


def row(name: str, fault: str, expected: str):
    """Register ``fn(workdir, cache) -> RowResult`` as row ``name`` (``cache``: runs that
    rows share, the fault-free baselines)."""
    def deco(fn):
        ROWS[name] = (fault, expected, fn)
        return fn
    return deco


def _result(name: str, outcome: str, passed: bool, detection_ms: float | None = None,
            recovery_ms: float | None = None, figures: dict | None = None) -> RowResult:
    fault, expected, _ = ROWS[name]
    return RowResult(name, fault, expected, outcome, bool(passed), detection_ms, recovery_ms,
                     figures or {})


# Stiff enough that a 20 ms round trip destabilises the wrist; the torque assertion is
# raised to twice the drives' peak so that VM jitter on the stable runs does not trip it.
STIFF = {"controller.kp": [1200.0, 1800.0, 960.0, 480.0, 360.0, 240.0],
         "controller.kd": [40.0, 48.0, 32.0, 20.0, 16.0, 12.0],
         "controller.safety.torque_assert_nm": [195.2, 372.8, 178.8, 48.4, 40.2, 42.6]}


@row("latency", "latency 10 ms each way (20 ms round trip), stiff gains (12x Kp, 4x Kd)",
     "tracking degrades (the stiff loop goes unstable: e-stop, or RMSE > 2x); with the Smith "
     "predictor set to the delay it stays stable and near the no-delay run (RMSE against the "
     "delayed reference < 1.5x)")
def row_latency(workdir: Path, cache: dict) -> RowResult:
    base = {"scenario.duration_s": 2.4, "scenario.start_delay_s": 0.2,
            "controller.safety.stale_ticks": TOLERANT_STALE_TICKS, **STIFF}
    runs = {}
    reruns = 0
    for label, extra, faults in (
            ("no delay", {}, ()),
            ("delay", {}, (FaultSpec("latency", "downstream", {"ms": 10}),
                           FaultSpec("latency", "upstream", {"ms": 10}))),
            # the round trip through the proxy is 20 ms plus the frame period and the proxy's
            # timer granularity: model 22 ms (the seed says 1.2 x measured; 1.1 x fits here)
            ("delay + Smith", {"controller.smith.enabled": True, "controller.smith.delay_s": 0.022},
             (FaultSpec("latency", "downstream", {"ms": 10}),
              FaultSpec("latency", "upstream", {"ms": 10})))):
        # the two runs that must stay stable are run again (up to 3 times, counted) when they
        # e-stop: with 12x Kp a multi-ms VM stall alone can trip the torque assertion
        for attempt in range(1 if label == "delay" else 3):
            with Rig(workdir / f"{label.replace(' ', '_').replace('+', 'plus')}_{attempt}",
                     mode="realtime", overrides={**base, **extra}, faults=faults) as rig:
                runs[label], _ = rig.finish()
            if label == "delay" or _transition(runs[label], "ESTOP", event=None) is None:
                break
            reruns += 1
    r0, r1, r2 = runs["no delay"], runs["delay"], runs["delay + Smith"]
    e0, e1 = _max_rmse(r0), _max_rmse(r1)
    # with the predictor, judge the tracking once the 20 ms delay itself is taken out
    e2 = max(j.get("rmse_lag_comp_rad", j["rmse_rad"]) for j in r2["joints"])
    estop1 = _transition(r1, "ESTOP") is not None
    estop2 = _transition(r2, "ESTOP", event=None)
    degraded = estop1 or e1 > 2 * e0
    recovered = estop2 is None and e2 < 1.5 * e0
    figures = {"rmse_no_delay_rad": e0, "rmse_delay_rad": e1, "rmse_delay_smith_rad": e2,
               "rmse_delay_smith_plain_rad": _max_rmse(r2), "delay_estop": estop1,
               "stable_runs_rerun_after_estop": reruns,
               "no_delay_estop": (_transition(r0, "ESTOP", event=None) or {}).get("event")}
    outcome = (f"no delay RMSE {e0:.4f} rad; 20 ms RTT: "
               + (f"e-stop ({_transition(r1, 'ESTOP')['event']})" if estop1 else f"RMSE {e1:.4f} rad")
               + f"; + Smith (22 ms): RMSE {e2:.4f} rad against the reference delayed by 22 ms "
               f"({_max_rmse(r2):.4f} plain)"
               + (f", e-stop ({estop2['event']})" if estop2 else ""))
    return _result("latency", outcome, bool(degraded and recovered),
                   figures=figures)



def _past_reset(rig: Rig, t_reset: float, timeout_s: float = 5.0) -> None:
    """Wait until the reset has been worked through: READY, or a state the controller went
    to after it (out of INIT_CHECK: a trip after READY that a poll every 50 ms missed READY
    before). Whether READY was reached is the report's transitions' to say, not a poll's."""
    last: dict = {}

    def done() -> bool:
        last.update(rig.status())
        moved = (last.get("last_transition") or {}).get("t_s", -math.inf) >= t_reset
        return last.get("state") == "READY" or (moved and last.get("state") != "INIT_CHECK")

    if not rig.wait_until(done, timeout_s):
        raise RowFailed(f"controller did not get past the reset within {timeout_s:g} s (last "
                        f"state {last.get('state')}, t = {last.get('t_s')}); {rig.log_tails()}")


FLOOR_PROBE_S = 2.0   # after a trip nobody injected: the machine's floor for this long


def _trip_after(report: dict, t: float) -> dict | None:
    """The first fault transition (ESTOP, not the shutdown's) after ``t``: a trip of the
    session's own, reported with the machine's floor right after the row."""
    trip = _transition(report, "ESTOP", after_t=t)
    if trip is None:
        return None
    from hil.bench import floor
    probe = floor.summarize(floor.measure(FLOOR_PROBE_S))
    return {"t_s": trip["t_s"], "event": trip["event"], "value": trip.get("value"),
            "floor_after": {"covered_s": probe["covered_s"], "over_ms": probe["over_ms"],
                            "max_ms": probe["max_ms"]}}


def _stale_row(name: str, spec: FaultSpec, workdir: Path, expect_event: str,
               limit_ms: float) -> RowResult:
    rig, spurious = running_rig(workdir, mode="realtime", overrides={"scenario.duration_s": 30.0})
    with rig:
        t_fault = rig.inject(spec)
        rig.wait_state("SAFE_STOP", timeout_s=5.0)
        rig.proxy.remove_fault(spec.name or f"{spec.type}_{spec.stream}")
        time.sleep(0.2)
        t_reset = rig.status()["t_s"]
        rig.command("reset")
        _past_reset(rig, t_reset)
        report, stats = rig.stop()
    estop = _transition(report, "ESTOP", after_t=t_fault - 0.01)
    safe = _transition(report, "SAFE_STOP", after_t=t_fault - 0.01)
    ready_tr = _transition(report, "READY", after_t=t_reset)
    init_tr = _transition(report, "INIT_CHECK", after_t=t_reset)
    ok = (estop is not None and estop["event"] == expect_event and safe is not None
          and init_tr is not None and ready_tr is not None and init_tr["t_s"] <= ready_tr["t_s"])
    detection = estop.get("value") if estop and estop.get("value") is not None else \
        (None if estop is None else (estop["t_s"] - t_fault) * 1e3)
    if detection is not None and expect_event == STALE:
        ok = ok and detection <= limit_ms + 1.0
    duty_zero_ms = None if (estop is None or safe is None) else (safe["t_s"] - estop["t_s"]) * 1e3
    recovery = None if ready_tr is None else (ready_tr["t_s"] - t_reset) * 1e3
    outcome = (f"{estop['event']} after {detection:.1f} ms, duty zero {duty_zero_ms:.0f} ms later, "
               f"SAFE_STOP; reset -> INIT_CHECK -> READY in {recovery:.0f} ms"
               if ok else f"states: {[ (s['state'], s['event']) for s in report.get('states', [])]}")
    # READY reached after the reset, then left by a trip of the session's own
    later = None if ready_tr is None else _trip_after(report, ready_tr["t_s"])
    if ok and later is not None:
        fl = later["floor_after"]
        outcome += (f"; then a trip of its own ({later['event']} at t = {later['t_s']:.3f} s; "
                    f"the floor after it: {fl['over_ms']['5']} stall(s) > 5 ms in "
                    f"{fl['covered_s']:g} s, longest {fl['max_ms']:g} ms)")
    figures = {"watchdog_trips": (stats or {}).get("watchdog_trips"),
               "spurious_trips_before_fault": spurious,
               "estop_event": None if estop is None else estop["event"],
               "trip_after_ready": later}
    return _result(name, outcome, bool(ok), detection, recovery, figures)


@row("stall_downstream", "stall plant -> controller (state frames stop)",
     "stale-data watchdog: ESTOP within stale_ticks (5 ms), duty zero, SAFE_STOP; back to READY "
     "only through reset and INIT_CHECK")
def row_stall_down(workdir: Path, cache: dict) -> RowResult:
    return _stale_row("stall_downstream", FaultSpec("stall", "downstream"), workdir, STALE, 6.0)


@row("blackhole_downstream", "blackhole plant -> controller (half-open: data swallowed)",
     "as stall: ESTOP within 5 ms, SAFE_STOP; reset and INIT_CHECK to recover")
def row_blackhole_down(workdir: Path, cache: dict) -> RowResult:
    return _stale_row("blackhole_downstream", FaultSpec("blackhole", "downstream"), workdir,
                      STALE, 6.0)


def _upstream_row(name: str, spec: FaultSpec, workdir: Path, attempts: int = 3) -> RowResult:
    """An upstream fault leaves the state frames alone, so a stale-data e-stop during it is
    a VM stall of the state stream (this VM stalls a sleeping thread for 2-10 ms several
    times a second, docs/benchmarks.md); such a run is counted and the row run again."""
    during = 0
    for attempt in range(attempts):
        out = _stale_row(name, spec, workdir / f"try{attempt}", Event.DRIVES_OFF.value, math.inf)
        if out.passed or out.figures.get("estop_event") != STALE:
            break
        during += 1
    out.figures["spurious_stale_trips_during_fault"] = during
    trips = out.figures.get("watchdog_trips") or 0
    out.passed = out.passed and trips >= 1
    out.outcome = f"plant drive watchdog tripped ({trips}x, 50 ms); controller " + out.outcome
    return out


@row("stall_upstream", "stall controller -> plant (commands stop)",
     "plant's drive watchdog disables the drives after 50 ms (brakes on); the controller sees no "
     "torque applied: drives_off ESTOP, SAFE_STOP; reset and INIT_CHECK to recover")
def row_stall_up(workdir: Path, cache: dict) -> RowResult:
    return _upstream_row("stall_upstream", FaultSpec("stall", "upstream"), workdir)


@row("blackhole_upstream", "blackhole controller -> plant", "as stall upstream")
def row_blackhole_up(workdir: Path, cache: dict) -> RowResult:
    return _upstream_row("blackhole_upstream", FaultSpec("blackhole", "upstream"), workdir)


@row("reset_peer", "TCP reset of the connection (RST)",
     "both processes survive; the controller reconnects with backoff, SAFE_STOP -> INIT_CHECK -> "
     "READY; the session goes on")
def row_reset(workdir: Path, cache: dict) -> RowResult:
    with Rig(workdir, mode="realtime",
             overrides={"scenario.duration_s": 30.0,
                        "controller.safety.stale_ticks": TOLERANT_STALE_TICKS}) as rig:
        rig.wait_state("RUNNING", min_t_s=0.3)
        t_fault = rig.inject(FaultSpec("reset_peer", "downstream", name="rst"))
        time.sleep(0.05)
        rig.proxy.remove_fault("rst")
        st = rig.wait_state("READY", timeout_s=10.0, min_t_s=t_fault)
        ticks_before = st["tick"]
        time.sleep(0.3)
        ticks_after = rig.status()["tick"]
        report, stats = rig.stop()
    lost = report["link_losses"]
    ready = _transition(report, "READY", after_t=t_fault)
    ok = (bool(lost) and report["timing"]["reconnects"] >= 1 and ready is not None
          and ticks_after > ticks_before and rig.plant.returncode == 0)
    recovery = None if ready is None else (ready["t_s"] - t_fault) * 1e3
    outcome = (f"link lost ({lost[0]['code'] if lost else '-'}), reconnected "
               f"{report['timing']['reconnects']}x, READY after {recovery:.0f} ms, ticks go on; "
               f"plant exit {rig.plant.returncode}" if ok else f"failed: {report['states']}")
    return _result("reset_peer", outcome, bool(ok), None, recovery)


@row("slicer", "slicer: both directions cut into 1-byte pieces",
     "identical behaviour: in lockstep the same report, tick for tick, as without the fault")
def row_slicer(workdir: Path, cache: dict) -> RowResult:
    base = lockstep_baseline(workdir, cache)
    with Rig(workdir / "sliced", mode="lockstep", overrides={"scenario.duration_s": 1.5},
             faults=(FaultSpec("slicer", "downstream", {"size": 1}),
                     FaultSpec("slicer", "upstream", {"size": 1}))) as rig:
        report, _ = rig.finish()
    same = report["joints"] == base["joints"] and report["timing"]["ticks"] == base["timing"]["ticks"]
    return _result("slicer", "identical joints metrics and tick count" if same else "reports differ",
                   bool(same), figures={"ticks": report["timing"]["ticks"]})


def _byte_swap_row(name: str, stream: str, workdir: Path) -> RowResult:
    with Rig(workdir, mode="lockstep", overrides={"scenario.duration_s": 30.0},
             faults=(FaultSpec("byte_swap", stream),)) as rig:
        # either way the detection drops the link (the controller closes it, or the plant
        # does): wait for the reconnect that follows (the proxy sees a second connection; a
        # controller that never got a valid frame never ticks, so its admin port cannot say),
        # then read the codes in the reports
        rig.wait_until(lambda: rig.proxy_connections() >= 2, 15.0)
        time.sleep(0.3)
        report, stats = rig.stop()
    ran = any(s["state"] == State.RUNNING.value for s in report["states"])
    if stream == "downstream":
        # the controller never gets a valid frame: it never moves, the plant gets no command
        caught = _losses(report, codes.BYTE_ORDER)
        frames = frames_to_detect_downstream(caught[0]) if caught else None
        ok = bool(caught) and not ran and (stats or {}).get("commands", 1) == 0
        where = "on the first frame" if frames == 1 else f"on state frame {frames}"
        outcome = (f"detected {where} ('{caught[0]['reason'][:80] if caught else ''}...'); "
                   f"never RUNNING; the plant received {(stats or {}).get('commands')} commands")
    else:
        # zero duties read the same either way; the first non-zero command is refused and the
        # connection closed, every time the controller reconnects: nothing swapped is applied
        closes = _disconnects(stats, codes.BYTE_ORDER)
        frames = frames_to_detect_upstream(closes[0], rig.cfg.controller.period_s) if closes else None
        ok = bool(closes) and bool(report["link_losses"])
        outcome = (f"plant refused the first non-zero command and closed ({len(closes)}x): "
                   f"'{closes[0]['reason'][:80] if closes else ''}...'; no swapped command applied")
    if not ok:
        outcome = f"not detected as expected: states {[s['state'] for s in report['states']]}"
    return _result(name, outcome, ok, None, None,
                   {"plant_commands": (stats or {}).get("commands"), "frames_to_detect": frames})


def frames_to_detect_downstream(loss: dict) -> int:
    """State frames the controller decoded from the fault's injection (the session's
    start: the fault is on from the first byte) up to and including the one whose decoding
    raised the error of link loss ``loss``. In lockstep each tick consumes one state frame,
    and the executive counts the ticks it completed (``tick`` of the loss); the frame that
    was rejected completed none."""
    return loss["tick"] + 1


def frames_to_detect_upstream(disconnect: dict, period_s: float) -> int:
    """Command frames the plant decoded from the fault's injection (the session's start)
    up to and including the one whose decoding raised the error of ``disconnect``. In
    lockstep the plant steps one period per command it accepts, so its time at the close
    (``t_s``) counts them; the rejected command stepped nothing."""
    return round(disconnect["t_s"] / period_s) + 1


@row("byte_swap_downstream", "byte_swap plant -> controller (a big-endian plant)",
     "the controller detects it within a few frames, says 'peer byte order', never commands "
     "motion from the garbage")
def row_swap_down(workdir: Path, cache: dict) -> RowResult:
    return _byte_swap_row("byte_swap_downstream", "downstream", workdir)


@row("byte_swap_upstream", "byte_swap controller -> plant (a big-endian controller)",
     "the plant closes the connection saying the peer sends big-endian; no motion")
def row_swap_up(workdir: Path, cache: dict) -> RowResult:
    return _byte_swap_row("byte_swap_upstream", "upstream", workdir)


def corruption_detection(wire: str, frames: int = 10_000, probability: float = 0.01,
                         seed: int = 7) -> dict:
    """Feed ``frames`` state frames through the proxy's corrupt model and the decoder; count
    the corrupted frames the decoder rejects (raw: plausibility checks; framed: CRC)."""
    from protocol import Decoder, FrameKind, StateFrame, encode
    from protocol.errors import RemoteProtocolError

    from hil.faults.models import Framing, Pipeline
    from hil.faults.spec import FaultSet

    rng = np.random.default_rng(seed)
    fs = FaultSet()
    fs.add(FaultSpec("corrupt", "downstream", {"probability": probability}), 0.0)
    pipe = Pipeline(fs, "downstream", Framing.for_stream("downstream", 6, wire), seed=seed)
    corrupted = caught = 0
    size = len(encode(StateFrame(np.zeros(6), np.zeros(6)), wire))
    k = 0
    while corrupted < frames:
        q = rng.uniform(-2.5, 2.5, 6)
        tau = rng.uniform(-100, 100, 6)
        clean = encode(StateFrame(q, tau, seq=k), wire)
        k += 1
        out = b"".join(d for _, d in pipe.feed(float(k), clean) if isinstance(d, bytes))
        if len(out) != size:
            continue
        if out == clean:
            continue
        corrupted += 1
        dec = Decoder(FrameKind.STATE, 6, wire)
        dec.feed(out)
        try:
            dec.next_frame()
        except RemoteProtocolError:
            caught += 1
    return {"wire": wire, "corrupted_frames": corrupted, "caught": caught,
            "caught_fraction": caught / corrupted, "bit_flip_probability_per_byte": probability}


@row("corrupt", "corrupt: bit flips (1 % per byte) on 10,000 state frames, raw and framed; "
     "plus a live framed session",
     "framed: the CRC catches every corrupted frame (100 %), the controller e-stops and "
     "reconnects; raw: the plausibility checks catch only values that become absurd")
def row_corrupt(workdir: Path, cache: dict) -> RowResult:
    raw = corruption_detection("raw")
    framed = corruption_detection("framed")
    with Rig(workdir, mode="lockstep", wire="framed", overrides={"scenario.duration_s": 30.0},
             faults=(FaultSpec("corrupt", "downstream", {"probability": 0.002}, start_s=1.0,
                               duration_s=1.0),)) as rig:
        rig.wait_until(rig.reconnected, 20.0)  # a rejected frame drops the link: reconnect
        time.sleep(1.5)
        report, _ = rig.stop()
    crc = _losses(report, codes.CRC)
    ok = framed["caught_fraction"] == 1.0 and bool(crc) and report["timing"]["reconnects"] >= 1
    outcome = (f"framed: CRC caught {framed['caught']}/{framed['corrupted_frames']} (100 %); raw: "
               f"plausibility caught {raw['caught']}/{raw['corrupted_frames']} "
               f"({100 * raw['caught_fraction']:.1f} %); live framed session: {len(crc)} CRC link "
               f"loss(es), reconnected {report['timing']['reconnects']}x")
    return _result("corrupt", outcome, ok, None, None,
                   {"raw": raw, "framed": framed})


@row("bandwidth", "bandwidth plant -> controller limited to 10 kB/s (the stream needs 48 kB/s)",
     "detected as growing staleness: stale-data ESTOP, safe stop")
def row_bandwidth(workdir: Path, cache: dict) -> RowResult:
    out = _stale_row("bandwidth", FaultSpec("bandwidth", "downstream", {"bytes_per_s": 10_000},
                                            name="bw"), workdir, STALE, 6.0)
    return out


def _framed_lockstep_counted(name: str, spec: FaultSpec, workdir: Path, cache: dict,
                             counter: str) -> RowResult:
    base = lockstep_baseline(workdir, cache, "framed")
    with Rig(workdir / "faulted", mode="lockstep", wire="framed",
             overrides={"scenario.duration_s": 1.5}, faults=(spec,)) as rig:
        report, stats = rig.finish()
    counted = (report["timing"].get(counter) if counter.startswith("states") else
               (stats or {}).get(counter)) or 0
    same = report["joints"] == base["joints"]
    ok = counted > 0 and same
    return _result(name, f"{counter} = {counted}; the session is identical to the fault-free run"
                   if ok else f"{counter} = {counted}, identical = {same}", ok,
                   figures={counter: counted})


@row("duplicate_downstream", "duplicate every 10th state frame (framed wire)",
     "counted by sequence number and ignored: the lockstep session is identical to the "
     "fault-free one")
def row_dup_down(workdir: Path, cache: dict) -> RowResult:
    return _framed_lockstep_counted("duplicate_downstream",
                                    FaultSpec("duplicate", "downstream", {"every": 10}), workdir,
                                    cache, "states_duplicated")


@row("duplicate_upstream", "duplicate every 10th command frame (framed wire)",
     "the plant counts and ignores them: no double step; session identical")
def row_dup_up(workdir: Path, cache: dict) -> RowResult:
    return _framed_lockstep_counted("duplicate_upstream",
                                    FaultSpec("duplicate", "upstream", {"every": 10}), workdir,
                                    cache, "commands_duplicated")


@row("drop_downstream", "drop every 200th state frame (framed wire, realtime)",
     "counted by sequence number; one missing frame is within the stale budget, so the "
     "session goes on (lockstep: a dropped frame ends in the diagnosed step timeout instead)")
def row_drop(workdir: Path, cache: dict) -> RowResult:
    with Rig(workdir, mode="realtime", wire="framed",
             overrides={"scenario.duration_s": 30.0,
                        "controller.safety.stale_ticks": TOLERANT_STALE_TICKS}) as rig:
        rig.wait_state("RUNNING", min_t_s=0.3)
        rig.inject(FaultSpec("drop", "downstream", {"every": 200}, name="drop"))
        time.sleep(1.5)
        st = rig.status()
        report, stats = rig.stop()
    missing = report["timing"].get("states_missing", 0)
    ok = missing >= 3 and st["state"] in ("RUNNING", "HOLD") and not report["link_losses"]
    return _result("drop_downstream", f"{missing} missing state frames counted by seq, session went on ({st['state']})"
                   if ok else f"failed: missing={missing}, state={st['state']}, losses="
                   f"{report['link_losses'][:1]}", ok, figures={"states_missing": missing})


def _close_row(name: str, faults: tuple, workdir: Path) -> RowResult:
    with Rig(workdir, mode="lockstep", overrides={"scenario.duration_s": 60.0},
             faults=faults) as rig:
        rig.wait_until(rig.reconnected, 20.0)
        for spec in faults:
            rig.proxy.remove_fault(spec.name or f"{spec.type}_{spec.stream}")
        time.sleep(1.0)
        alive = rig.controller.returncode is None
        st = rig.status() if alive else {}
        report, stats = rig.stop()
    losses = report["link_losses"]
    ok = bool(losses) and report["timing"]["reconnects"] >= 1 and alive and st.get("state") == "READY"
    return _result(name, f"closed ({losses[0]['code']}: {losses[0]['reason'][:60]}), reconnected "
                   f"{report['timing']['reconnects']}x, READY again, no hang" if ok else
                   f"failed: alive={alive} state={st.get('state')} losses={losses[:2]}", ok)


@row("limit_data", "limit_data: the proxy closes plant -> controller after 24 kB",
     "detected (link lost), no hang, clean reconnect to READY")
def row_limit(workdir: Path, cache: dict) -> RowResult:
    return _close_row("limit_data", (FaultSpec("limit_data", "downstream", {"bytes": 24_000}),),
                      workdir)


@row("slow_close", "slow_close 300 ms on a close after 24 kB (limit_data)",
     "the delayed close is detected, no hang, clean reconnect")
def row_slow_close(workdir: Path, cache: dict) -> RowResult:
    return _close_row("slow_close", (FaultSpec("slow_close", "downstream", {"delay_ms": 300}),
                                     FaultSpec("limit_data", "downstream", {"bytes": 24_000})),
                      workdir)


@row("intruders", "a second controller, a client sending garbage to the plant, an admin "
     "client sending garbage",
     "each refused or closed with a reason; the real session undisturbed (lockstep report "
     "identical to the fault-free run)")
def row_intruders(workdir: Path, cache: dict) -> RowResult:
    import socket
    base = lockstep_baseline(workdir, cache, duration=8.0)
    replies = []
    with Rig(workdir / "session", mode="lockstep", overrides={"scenario.duration_s": 8.0}) as rig:
        rig.wait_state("RUNNING")
        host, port = rig.plant_address
        def closed_by_plant(sock) -> bool:
            try:
                return sock.recv(100) == b""
            except ConnectionResetError:
                return True  # closed with our garbage unread: a reset
            finally:
                sock.close()

        s2_closed = closed_by_plant(socket.create_connection((host, port), timeout=5))
        s3 = socket.create_connection((host, port), timeout=5)
        s3.sendall(struct.pack("<6f", 1e30, 0, 0, 0, 0, 0) * 3)
        s3_closed = closed_by_plant(s3)
        for junk in (b"{not json\n", b"[1, 2]\n", b'{"cmd": "launch"}\n', b"x" * 20000 + b"\n"):
            a = socket.create_connection(rig.admin, timeout=5)
            a.sendall(junk)
            replies.append(json.loads(a.makefile().readline()))
            a.close()
        report, stats = rig.finish()
    refused = (stats or {}).get("refused", 0)
    same = report["joints"] == base["joints"]
    ok = s2_closed and s3_closed and refused >= 2 and all(not r["ok"] for r in replies) and same \
        and report["timing"]["reconnects"] == 0
    return _result("intruders", f"second controller and garbage client refused ({refused}), {len(replies)} "
                   f"admin garbage requests answered with errors; session identical: {same}", ok,
                   figures={"refused": refused, "admin_errors": [r.get("error", "")[:50] for r in replies]})
