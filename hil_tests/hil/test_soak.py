"""`hil bench soak`: a realtime session held for minutes, read against the machine's
floor (a bare spin loop's stalls). The pairing and the floor arithmetic are checked on
made-up records; one short soak runs end to end for the report's shape (its figures depend
on the machine and are never asserted)."""

import json
import os
import subprocess
import sys
import time

import pytest

from hil.bench import floor
from hil.bench.soak import Operator, chance_of_stall, summarize
from hil.commands.bench_soak import render
from hil_tests.programs import REPO


def _probe(t0, t1, gaps):
    return {"t0": t0, "t1": t1, "wall_t0": 0.0, "loops": int((t1 - t0) * 1e6),
            "threshold_s": 1e-3, "gaps": [list(g) for g in gaps]}


def test_floor_counts_gaps_over_each_level_and_the_time_covered():
    p = _probe(100.0, 160.0, [(101.0, 0.0015), (102.0, 0.003), (103.0, 0.006), (104.0, 0.012)])
    s = floor.summarize(p)
    assert s["over_ms"] == {"1": 4, "2": 3, "5": 2, "10": 1}
    assert s["over_ms_per_min"] == {"1": 4.0, "2": 3.0, "5": 2.0, "10": 1.0}
    assert s["covered_s"] == 60.0 and s["max_ms"] == 12.0
    assert abs(s["stalled_s"] - 0.0225) < 1e-9


def test_the_spin_loop_records_only_gaps_over_its_threshold():
    r = floor.spin(0.05, threshold_s=1e-3)
    assert r["t1"] - r["t0"] >= 0.05 and r["loops"] > 0
    assert all(g > 1e-3 and r["t0"] <= t < r["t1"] for t, g in r["gaps"])


def test_a_started_probe_covers_what_the_caller_does_next():
    # the soak starts the session right after the probe: the probe's record must already
    # have begun (a process start takes up to half a second on a busy machine)
    probe = floor.start(30.0)
    after_start = time.perf_counter()
    rec = probe.result()
    assert rec["t0"] <= after_start <= rec["t1"]


def test_a_ctrl_c_while_the_probe_starts_ends_the_probe(monkeypatch):
    class Stdout:
        def readline(self):
            raise KeyboardInterrupt

    class Proc:
        stdout, killed, kwargs = Stdout(), False, None

        def __init__(self, argv, **kwargs):
            Proc.kwargs = kwargs

        def kill(self):
            Proc.killed = True

        def wait(self, timeout=None):
            return -9

    monkeypatch.setattr(floor.subprocess, "Popen", Proc)
    with pytest.raises(KeyboardInterrupt):
        floor.start(30.0)
    assert Proc.killed
    assert Proc.kwargs["start_new_session"]   # a terminal's Ctrl-C is the soak's, not the probe's


def _report(trip_times):
    states = [{"tick": 0, "t_s": 0.0, "from": "BOOT", "state": "INIT_CHECK", "event": "link_up"}]
    for t in trip_times:
        states += [{"tick": int(t * 1000), "t_s": t, "from": "RUNNING", "state": "ESTOP",
                    "event": "stale_data", "value": 6.0},
                   {"tick": int(t * 1000), "t_s": t, "from": "ESTOP", "state": "SAFE_STOP",
                    "event": "duty_zeroed"}]
    lat = {"count": 10, "p50": 1.0, "p99": 2.0, "p999": 3.0, "max": 4.0}
    return {"mode": "realtime", "scenario": "default", "exit": "ok", "hil_up_exit_code": 0,
            "timing": {"ticks": 59_000, "overruns": 1_000, "stale_ticks": len(trip_times),
                       "watchdog_trips": 0, "lateness_us": lat, "compute_us": lat,
                       "physics_lateness_us": lat, "state_frames_dropped": 0, "reconnects": 0},
            "states": states, "gain_changes": [], "link_losses": [], "states_dropped": 0}


def test_each_stale_trip_is_paired_with_a_floor_stall_at_that_moment():
    # the controller's loop started at perf_counter 100.0; trips at t_s 10, 20 and 50
    op = Operator(("127.0.0.1", 1), None)
    op.anchor = 100.0
    probe = _probe(100.0, 140.0, [(109.995, 0.007),    # the frames stopped at 109.994: paired
                                  (119.9, 0.02),       # ended 80 ms before the 2nd trip: not
                                  (119.999, 0.003)])   # overlaps, but not > 5 ms
    r = summarize(_report([10.0, 20.0, 50.0]), op, {"t0": 99.0, "t1": 161.0}, [probe], minutes=1,
                  floor_mode="during", record=None, hold=False,
                  loads=([1.0, 1.0, 1.0], [1.5], [2.0, 1.0, 1.0]))
    first, second, third = r["trips"]
    assert first["floor"] == "stalled" and first["floor_stall_ms"] == 7.0
    assert second["floor"] == "running" and second["floor_stall_ms"] is None
    assert second["last_floor_gap_end_s_before"] == 0.0   # the 3 ms gap: over the trip
    assert third["floor"] == "not running"                           # after the probe ended
    assert r["trips_with_floor_stall"] == 1 and r["stale_estops"] == 3
    assert 0 <= r["chance_of_floor_stall"] < 0.01
    text = render(r)
    assert "stale-data e-stops" in text and "1 of 3 with the probe stalled > 5 ms" in text
    assert "takes a whole core" in text and "load average" in text
    # a report without the count (saved before it existed) says so instead of "None"
    holds = next(line for line in text.splitlines() if "velocity held" in line)
    assert r["velocity_holds"] is None
    assert holds.endswith("not counted (a result saved before the count existed)"), holds
    rep = _report([10.0])
    rep["timing"]["velocity_holds"] = 7
    r = summarize(rep, op, {"t0": 99.0, "t1": 161.0}, [probe], minutes=1, floor_mode="during",
                  record=None, hold=False, loads=([1.0, 1.0, 1.0], [1.5], [2.0, 1.0, 1.0]))
    assert r["velocity_holds"] == 7 and "not counted" not in render(r)


def test_a_failed_status_poll_is_counted_with_its_reason():
    import socket

    with socket.socket() as s:   # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    op = Operator(("127.0.0.1", port), None)
    op.poll()
    assert op.polls == 1 and op.poll_errors == 1 and op.reply_ms == []
    (t_s, why), = op.poll_error_texts
    assert t_s == 0.0 and f"127.0.0.1:{port}" in why and "after" in why, why
    probe = _probe(100.0, 140.0, [])
    r = summarize(_report([]), op, {"t0": 99.0, "t1": 161.0}, [probe], minutes=1,
                  floor_mode="during", record=None, hold=False,
                  loads=([1.0, 1.0, 1.0], [1.5], [2.0, 1.0, 1.0]))
    assert r["operator"]["status_errors"] == 1
    line = next(l for l in render(r).splitlines() if "status poll failed at t = 0 s" in l)
    assert why in line


def test_a_drives_off_trip_is_paired_with_the_stall_that_starved_the_plants_watchdog():
    """The plant's drive watchdog trips when no command reached it for 50 ms, and the
    firmware e-stops (drives_off) once it has seen no torque for its value in ms: the stall
    that did it lies up to value + 50 ms before the trip, and is listed with its length."""
    op = Operator(("127.0.0.1", 1), None)
    op.anchor = 100.0
    rep = _report([])
    rep["states"] += [{"tick": 30_000, "t_s": 30.0, "from": "RUNNING", "state": "ESTOP",
                       "event": "drives_off", "value": 8.0},
                      {"tick": 40_000, "t_s": 40.0, "from": "RUNNING", "state": "ESTOP",
                       "event": "drives_off", "value": 8.0}]
    probe = _probe(100.0, 150.0, [(129.94, 0.0516),      # 51.6 ms, ending 8.4 ms before
                                  (139.80, 0.0516)])     # ended 148 ms before: not this one
    r = summarize(rep, op, {"t0": 99.0, "t1": 151.0}, [probe], minutes=1, floor_mode="during",
                  record=None, hold=False, loads=([1.0] * 3, [1.0], [1.0] * 3))
    first, second = r["trips"]
    assert (first["event"], first["floor"], first["floor_stall_ms"]) == ("drives_off", "stalled", 51.6)
    assert second["floor"] == "running"
    assert r["trips_with_floor_stall"] == 1 and r["stale_trips_with_floor_stall"] == 0
    assert "drives_off (8.0 ms)  probe stalled 51.6 ms" in render(r)


def test_a_torque_trip_is_listed_with_its_cause_not_as_milliseconds():
    """torque_assert's value is a torque: the row carries it as ``value`` with the
    firmware's cause (the joint, the torque, the limit), and the text names the cause."""
    op = Operator(("127.0.0.1", 1), None)
    op.anchor = 100.0
    rep = _report([])
    cause = ("torque command of joint 5 is -46.5 N m, beyond the assertion |tau_cmd| <= "
             "40.0 N m (check the gains and the reference): drives disabled")
    rep["states"].append({"tick": 30_000, "t_s": 30.0, "from": "RUNNING", "state": "ESTOP",
                          "event": "torque_assert", "value": -46.5, "cause": cause})
    r = summarize(rep, op, {"t0": 99.0, "t1": 151.0}, [_probe(100.0, 150.0, [])], minutes=1,
                  floor_mode="during", record=None, hold=False,
                  loads=([1.0] * 3, [1.0], [1.0] * 3))
    (row,) = r["trips"]
    assert row["event"] == "torque_assert" and row["value"] == -46.5 and "value_ms" not in row
    assert row["cause"] == cause
    assert ("torque_assert (torque command of joint 5 is -46.5 N m, beyond the assertion "
            "|tau_cmd| <= 40.0 N m (check the gains and the reference))") in render(r)


def test_overrun_cycles_are_split_into_the_machines_and_the_programs():
    """An overrun whose iteration met a stall of the realtime CPU (its sleeper > 1 ms late
    within [release - 1 ms, release + (skipped + 1) ms]) is the machine's; the rest the
    program's own long iterations."""
    op = Operator(("127.0.0.1", 1), None)
    op.anchor = 100.0
    rep = _report([])
    rep["timing"]["overrun_events"] = [[10.0, 3], [20.0, 1], [30.0, 2]]
    rep["timing"]["overrun_events_total"] = 3
    sleeper = _probe(100.0, 150.0, [(110.0005, 0.0031),   # during the first: the machine's
                                    (119.990, 0.0012),    # ended 8.8 ms before the second
                                    (130.0015, 0.0008)])  # under 1 ms: not a stall
    r = summarize(rep, op, {"t0": 99.0, "t1": 151.0}, [sleeper], minutes=1, floor_mode="during",
                  record=None, hold=False, loads=([1.0] * 3, [1.0], [1.0] * 3), sleepers=[sleeper])
    of = r["overruns_against_floor"]
    assert (of["cycles_listed"], of["cycles_with_cpu_stall"], of["cycles_without"]) == (6, 3, 3)
    text = render(r)
    assert "overrun cycles with the realtime CPU stalled > 1 ms" in text
    assert "3 of 6 (the program's own: 3; 3 overrun events)" in text


def test_of_the_rest_the_overruns_that_met_the_cpu_running_slow_are_told_apart():
    """The sleeper also times a unit of work at each wake: an overrun with no stall whose
    iteration met a unit over 2x its usual time is the CPU running slow; the chance that a
    window put at random meets one is given beside it."""
    op = Operator(("127.0.0.1", 1), None)
    op.anchor = 100.0
    rep = _report([])
    rep["timing"]["overrun_events"] = [[10.0, 3], [20.0, 1], [30.0, 2]]
    rep["timing"]["overrun_events_total"] = 3
    sleeper = _probe(100.0, 150.0, [(110.0005, 0.0031)])   # the first: a stall
    sleeper["slow"] = [[110.001, 4.0],        # inside the first too: counted as the stall's
                       [120.0012, 2.6],       # the second's iteration: the CPU slow
                       [129.990, 3.0]] + \
        [[140.0 + 0.1037 * i, 2.5] for i in range(50)]   # 10 ms before the third: not it; more
    r = summarize(rep, op, {"t0": 99.0, "t1": 151.0}, [sleeper], minutes=1, floor_mode="during",
                  record=None, hold=False, loads=([1.0] * 3, [1.0], [1.0] * 3), sleepers=[sleeper])
    of = r["overruns_against_floor"]
    assert (of["cycles_with_cpu_stall"], of["cycles_with_cpu_slowed"], of["cycles_own"]) == (3, 1, 2)
    # 53 slow units in 50 s, each met by a 3 ms window in 3 ms of the 50 s: 0.32 %
    assert of["chance_of_slowed_window"] == pytest.approx(53 * 3e-3 / 50, abs=0.0015)
    assert "... of the rest, with the CPU running > 2x slow" in render(r)


def test_the_sleeper_times_its_unit_of_work_and_keeps_the_slow_ones():
    """A short real run of the sleeper on this machine's last CPU: a unit's usual time is
    measured (a few to tens of microseconds), and every unit kept as slow is over 2x it."""
    import os
    cpu = max(os.sched_getaffinity(0))
    r = floor.start(0.3, sleeper_cpu=cpu).result(timeout_s=30.0, stop=False)  # its own process
    assert 1e-7 < r["work_unit_s"] < 1e-2 and r["loops"] > 100
    assert all(ratio >= floor.SLOW_FACTOR for _, ratio in r["slow"])   # (ratios to 0.01)
    assert all(r["t0"] <= t <= r["t1"] + 0.01 for t, _ in r["slow"])   # timed after each wake


def test_a_unit_of_work_that_ran_slow_is_kept_with_its_ratio(monkeypatch):
    """Every 100th unit of the sleeper's work made 1 ms long (the others ~microseconds):
    each of those is kept as slow, with its ratio to the running median."""
    calls = []
    real = floor._unit

    def unit(n=floor.WORK_LOOPS):
        calls.append(None)
        if len(calls) > 1024 and len(calls) % 100 == 0:   # not during the calibration
            time.sleep(1e-3)
        return real(n)

    monkeypatch.setattr(floor, "_unit", unit)
    r = floor.sleeper(0.3, 0, pin=False)
    slowed = (len(calls) - 1) // 100 - 1024 // 100
    assert r["slow_total"] == len(r["slow"]) >= slowed
    # each 1 ms unit (against microseconds) kept; a preempted ordinary one may be kept too
    assert sum(ratio > 5 for _, ratio in r["slow"]) >= slowed > 0


def test_the_plants_late_physics_is_split_into_the_cpus_stall_and_its_own_part():
    """A frame deadline of the plant released more than 5 ms late is the machine's as far
    as the realtime CPU's sleeper saw that CPU taken from 5 ms before the deadline to the
    release; the rest is the program's own, and over 5 ms of it is beyond the floor. Each
    drive-watchdog trip is listed with the CPU's stalls in the 55 ms before it; what came
    after the session's stop is only counted. The plant's times are CLOCK_MONOTONIC, as the
    sleeper's: no anchor."""
    op = Operator(("127.0.0.1", 1), None)
    rep = _report([])
    rep["timing"]["physics_late_events"] = [[110.0, 16.7],   # stalls 4.1 + 11.7 ms: the machine's
                                            [120.0, 3.0],    # under 5 ms: not counted
                                            [130.0, 24.0],   # a 3 ms stall: 21 ms its own
                                            [140.0, 6.0],    # after the stop: only counted
                                            [160.0, 9.0]]    # the sleeper not running then
    rep["timing"]["physics_late_events_total"] = 5
    op.anchor = 100.0
    rep["states"] += [{"tick": 39_000, "t_s": 39.0, "from": "RUNNING", "state": "ESTOP",
                       "event": "estop_request", "value": None}]
    rep["timing"]["watchdog_events"] = [[130.05]]
    sleeper = _probe(100.0, 150.0, [(109.998, 0.0041), (110.0047, 0.0117),
                                    (130.010, 0.003)])
    sleeper["slow"] = [[130.02, 3.1]]      # the CPU > 2x slow during the third
    r = summarize(rep, op, {"t0": 99.0, "t1": 151.0}, [sleeper], minutes=1, floor_mode="during",
                  record=None, hold=False, loads=([1.0] * 3, [1.0], [1.0] * 3), sleepers=[sleeper])
    pl = r["plant_late_against_floor"]
    assert (pl["over_5ms"], pl["beyond_floor"], pl["own_ms_max"], pl["after_stop"]) == (2, 1, 21.0, 1)
    first, second = pl["late"]
    assert (first["t"], first["cpu_stalled_ms"], first["own_ms"]) == (10.0, 15.8, 0.9)
    assert (second["t"], second["cpu_stalled_ms"], second["own_ms"]) == (30.0, 3.0, 21.0)
    assert second["cpu_slowed"] and pl["beyond_floor_with_cpu_slowed"] == 1
    assert pl["watchdog_trips"] == [{"t": 30.05, "cpu_stalled_ms_in_the_55ms_before": 3.0}]
    text = render(r)
    assert "plant physics late > 5 ms: with the CPU stalled / beyond it" in text
    assert "1 / 1 (the program's own part at most 21 ms; 1 of those with the CPU > 2x slow); " \
           "watchdog trips with the CPU stalled 3 ms in the 55 ms before" in text


def test_chance_of_a_stall_is_the_share_of_moments_that_pair_with_one():
    # stalled 6 ms out of every 20 ms: with a window of 8 ms before, 0 after, a moment pairs
    # if a stall overlaps [t - 8 ms, t]: 14 ms of every 20
    gaps = [(100.0 + 0.02 * i, 0.006) for i in range(500)]
    chance = chance_of_stall([_probe(100.0, 110.0, gaps)], (0.008, 0.0), samples=5000)
    assert abs(chance - 0.7) < 0.02


def test_a_short_soak_end_to_end_reports_the_session_and_the_floor():
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "soak", "--minutes", "0.2", "--json",
                        "--gain-every", "4", "--floor-during"], cwd=REPO, capture_output=True, text=True,
                       timeout=240, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["mode"] == "realtime" and out["exit"] == "ok" and out["recorded"] is False
    # the session: every period either ticked or was skipped (an overrun), 12 s of them
    assert out["ticks"] > 0 and abs(out["ticks"] + out["overruns"] - 12_000) <= 240
    for key in ("release_lateness_us", "compute_us", "plant_physics_lateness_us"):
        assert {"p50", "p99", "p999", "max"} <= set(out[key]) and out[key]["count"] > 0
    assert out["watchdog_trips"] >= 0 and out["state_frames_dropped"] >= 0
    assert isinstance(out["velocity_holds"], int) and out["velocity_holds"] >= 0
    op = out["operator"]
    assert op["status_polls"] > 20 and op["gain_changes"] >= 1
    assert op["gain_changes_in_report"] == op["gain_changes"]
    assert out["stale_estops"] == sum(t["event"] == "stale_data" for t in out["trips"]) \
        or out["states_dropped"]
    assert all(t["floor"] in ("stalled", "running") for t in out["trips"])
    # the floor: nested counts, and it ran for the whole session
    fl = out["floor"]
    over = fl["over_ms"]
    assert over["10"] <= over["5"] <= over["2"] <= over["1"]
    assert fl["mode"] == "during" and fl["loops_per_s"] > 0
    assert fl["covered_s"] >= out["session_wall_s"] - 0.5
    assert fl["overlap_s"] >= out["session_wall_s"] - 0.5
    assert set(out["load_average"]) == {"start", "end", "during_1min_every_10s"}
    assert "takes a whole core" in fl["note"]


def test_by_default_the_floor_probe_runs_before_and_after_the_session_not_during():
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "soak", "--minutes", "0.05"], cwd=REPO,
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "floor: bare spin loop, separately" in r.stdout and "before and after" in r.stdout
    covered = float(r.stdout.split("separately")[1].split()[0])
    assert 2.9 <= covered <= 3.5   # half the soak before, half after
    assert "floor probe alone for 1.5 s" in r.stderr


def test_set_overrides_reach_the_session_and_the_settings_are_reported(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "soak", "--minutes", "0.05", "--json",
                        "--floor-minutes", "0.01", "--workdir", str(tmp_path),
                        "--set", "controller.rt_priority=0", "--set", "plant.cpu=none",
                        "--set", "plant.physics_pacing=substeps"],
                       cwd=REPO, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["sets"] == ["controller.rt_priority=0", "plant.cpu=none",
                           "plant.physics_pacing=substeps"]
    rt = out["realtime_settings"]
    assert rt["controller"] == {"cpu": "auto", "rt_priority": 0, "gc": "between_deadlines",
                                "cpu_idle": "poll"}
    assert rt["plant"] == {"cpu": "none", "rt_priority": 10, "gc": "between_deadlines",
                           "cpu_idle": "poll", "physics_pacing": "substeps"}
    assert out["ticks"] > 0
    # the realtime CPU's sleeper ran beside the session on the controller's CPU (the last)
    rc = out["realtime_cpu_floor"]
    assert rc is not None and rc["cpu"] == max(os.sched_getaffinity(0))
    assert rc["overlap_s"] >= out["session_wall_s"] - 0.5 and rc["loops_per_s"] > 500
    assert rc["over_ms"]["10"] <= rc["over_ms"]["5"] <= rc["over_ms"]["2"] <= rc["over_ms"]["1"]


def test_a_session_that_cannot_start_says_why_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "soak", "--minutes", "0.01",
                        "--floor-minutes", "0.001", "--set", "controller.cpu=99"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    line = r.stderr.strip().splitlines()[-1]
    assert "the soak session did not start" in line and "controller.cpu = 99" in line


def test_a_bad_set_is_refused_before_the_floor_probe_starts():
    # the probe alone takes half the soak's floor time first: a typo must not wait for it
    r = subprocess.run([sys.executable, "-m", "hil", "bench", "soak", "--minutes", "10",
                        "--set", "record.nope=1"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        "hil bench: error: unknown config key 'record.nope' Known keys here: path, "
        "flush_interval_s, recording_id, viewer, grpc_port, web_port, arm_rate_hz"], r.stderr


def test_a_ctrl_c_as_the_second_probe_starts_stops_the_first(monkeypatch, tmp_path):
    # the spin probe runs in its own session and ignores SIGINT: left running, it would
    # spin a core for the whole soak's length after the soak was interrupted
    from hil.bench import soak

    started = []

    class FakeProbe:
        stopped = False

        def result(self):
            self.stopped = True
            return {"t0": 0.0, "t1": 1.0, "loops": 1, "gaps": []}

    def start(max_seconds, threshold_s=floor.THRESHOLD_S, *, sleeper_cpu=None):
        if sleeper_cpu is not None:
            raise KeyboardInterrupt
        started.append(FakeProbe())
        return started[-1]

    monkeypatch.setattr(soak.floor, "start", start)
    monkeypatch.setattr(soak, "realtime_cpu", lambda sets=(): 1)
    with pytest.raises(KeyboardInterrupt):
        soak.run_soak(0.05, floor_separately=False, workdir=tmp_path)
    assert len(started) == 1 and started[0].stopped
