"""Simulated-realtime in-process runs with the proxy's fault models on the link
(``link.faults``, what ``hil sweep`` uses for fault campaigns)."""

import json
import subprocess
import sys

import pytest

from hil.errors import UserError
from hil.runners.inprocess import run_lockstep
from hil.runners.inprocess_rt import run_realtime_sim, run_session
from hil.sweep.run import session_report
from hil_tests.programs import REPO
from hil_config.schema import ConfigError, from_dict


def report(faults, duration_s=3.0, on_step=None, **extra):
    link = {"faults": faults, **extra.pop("link", {})}
    cfg = from_dict({"link": link, **extra})
    s = run_realtime_sim(cfg, duration_s, on_step=on_step)
    return session_report(s, s.firmware.tick_k), s


def estops(rep):
    return [(s["t_s"], s["event"]) for s in rep["states"] if s["state"] == "ESTOP"]


def test_the_same_faults_and_seed_give_the_same_run():
    faults = ["latency:downstream,ms=2,jitter_ms=1", "drop:upstream,every=20"]
    a, _ = report(faults, 2.0)
    b, _ = report(faults, 2.0)
    assert a["joints"] == b["joints"] and a["states"] == b["states"] and a["link"] == b["link"]


def test_without_faults_it_commands_what_lockstep_commands():
    """The same cores on both runners; lockstep applies a command after the firmware's
    latency inside the period (switch substeps), the simulated-realtime plant at the first
    substep after it arrives: the same instant. The duty traces agree to float noise (mean
    |difference| 2e-4); a one-substep shift gives 1e-3, a one-tick shift 2e-3. The seed's
    bare law: the default's error-driven friction compensation (stiff around e = 0) turns the
    same float noise into 5e-4."""
    import numpy as np
    bare = {"computed_torque_ff": False, "friction": {"compensation": "none"}}
    cfg = from_dict({"controller": bare})
    lock_duty, sim_duty = [], []
    lock = run_lockstep(cfg, 3.0, on_step=lambda k, f, c: lock_duty.append(c.duty.copy()))
    lrep = session_report(lock, lock.firmware.tick_k)
    rrep, s = report([], 3.0, on_step=lambda k, f, c: sim_duty.append(c.duty.copy()),
                     controller=bare)
    assert s.link_stats.state_frames_received == 3000 and s.link_stats.watchdog_trips == 0
    assert not estops(rrep)
    assert np.abs(np.array(lock_duty) - np.array(sim_duty)).mean() < 5e-4
    for a, b in zip(lrep["joints"], rrep["joints"]):
        assert b["rmse_rad"] == pytest.approx(a["rmse_rad"], rel=1e-3)


def test_a_downstream_stall_trips_the_stale_data_estop_after_5_ms():
    rep, s = report(["stall:downstream,ms=50,start_s=1"], 1.5)
    (t, event), *_ = estops(rep)
    assert event == "stale_data"
    # the stall holds the frame of t = 1.000 s on: the last one arrives at 0.999 s, and the
    # seed's 5 ms limit trips on the sixth tick without a new frame
    assert t == pytest.approx(1.005, abs=1e-9)
    assert rep["final_state"] == "SAFE_STOP"
    # SAFE_STOP: the firmware sends all-zero duty, the plant's standstill brake parks the
    # arm (its drive watchdog has no reason to trip: the commands keep coming)
    assert s.link_stats.watchdog_trips == 0 and not s.plant.drives_enabled


def test_a_stream_falling_behind_trips_the_stale_data_estop_though_frames_keep_coming():
    """10 kB/s for a 48 kB/s stream: the frames still come, 4.8 ms apart (under the 5 ms
    gap limit, for ever), each 3.8 ms older than the one before. The stream's rate check
    (0.9 frame owed per tick after the 10 % slack, one paid every 4.8 ticks) trips it once
    the frames are more than 5 ms' worth behind, 6 ticks in. Before that check the wrist was
    driven on ever older data into its end stop, and INIT_CHECK failed after the reset (the
    fault matrix's bandwidth row, now and then)."""
    gaps, run = [], [0]

    def on_step(k, frame, cmd):
        if k >= 1000:
            run[0] = 0 if frame is not None else run[0] + 1
            gaps.append(run[0])

    rep, s = report(["bandwidth:downstream,bytes_per_s=10000,start_s=1"], 1.5, on_step=on_step)
    (t, event), *_ = estops(rep)
    trip = next(x for x in rep["states"] if x["state"] == "ESTOP")
    assert event == "stale_data" and 1.0 < t <= 1.008
    assert 5.0 < trip["value"] < 6.0          # ms behind, over the 5 ms limit
    assert max(gaps[:int(round((t - 1.0) * 1000))]) <= 5   # the gap check alone: no trip
    assert rep["final_state"] == "SAFE_STOP"


def test_an_upstream_stall_trips_the_plants_drive_watchdog_after_50_ms():
    rep, s = report(["stall:upstream,ms=200,start_s=1"], 1.5)
    assert s.link_stats.watchdog_trips >= 1
    (t, event), *_ = estops(rep)
    assert event == "drives_off"            # the firmware sees the drives go off
    assert 1.05 <= t <= 1.05 + 0.012        # 50 ms watchdog + the loop delay + stale budget


def test_a_latency_fault_is_the_same_as_a_transport_delay_of_that_length():
    """The proxy's latency model (each chunk held ms) against the runner's own fixed delay
    line (link.delay_ms, both directions): the same physics, the same report."""
    faulty, _ = report(["latency:downstream,ms=3", "latency:upstream,ms=3"], 2.0,
                       controller={"safety": {"stale_ticks": 20}})
    fixed, _ = report(["latency:downstream,ms=0"], 2.0, link={"delay_ms": 3.0},
                      controller={"safety": {"stale_ticks": 20}})
    plain, _ = report([], 2.0)
    assert not estops(faulty) and not estops(fixed)
    assert faulty["joints"] == fixed["joints"]
    assert faulty["joints"] != plain["joints"]


def test_dropped_state_frames_are_counted_and_tolerated():
    rep, s = report(["drop:downstream,every=10"], 2.0)
    assert s.link_stats.state_frames_received == 2000 - 200
    assert not estops(rep)


def test_a_byte_swapped_plant_is_diagnosed_and_the_link_dropped():
    rep, s = report(["byte_swap:downstream"], 0.2)
    assert ("ESTOP", "byte_order") in [(x["state"], x["event"]) for x in rep["states"]]
    assert s.link_stats.link_losses >= 1 and s.link_stats.undecodable >= 1
    assert rep["final_state"] in ("SAFE_STOP", "INIT_CHECK")
    assert s.link_stats.state_frames_received == 0


def test_corrupted_framed_data_ends_the_connection_and_the_link_recovers():
    """Framed wire: a CRC error closes the connection (either end) as over TCP; the
    controller reconnects and passes INIT_CHECK -> READY again."""
    for stream in ("downstream", "upstream"):
        rep, s = report([f"corrupt:{stream},probability=0.0005,start_s=0.5"], 1.5,
                        link={"wire": "framed"})
        L = s.link_stats
        assert L.link_losses >= 1 and L.reconnects >= 1 and L.undecodable >= 1, stream
        seq = [x["state"] for x in rep["states"]]
        assert seq.count("READY") >= 2, (stream, seq)   # back to READY after a reconnect


def test_duration_zero_ends_when_nothing_can_leave_safe_stop():
    cfg = from_dict({"link": {"faults": ["stall:downstream,ms=30,start_s=1"]},
                     "scenario": {"duration_s": 0.0}})
    s = run_realtime_sim(cfg)
    rep = session_report(s, s.firmware.tick_k)
    assert rep["final_state"] == "SAFE_STOP" and "stuck in SAFE_STOP" in s.exit_detail
    assert 1.005 + 2.0 <= rep["duration_s"] <= 1.005 + 2.01


def test_closing_faults_and_bad_specs_are_refused_with_a_reason():
    with pytest.raises(UserError, match="close handshake"):
        run_session(from_dict({"link": {"faults": ["reset_peer:downstream"]}}), 0.1)
    with pytest.raises(UserError, match=r"link.faults\[1\] = 'latency:sideways,ms=1'"):
        run_session(from_dict({"link": {"faults": ["latency:sideways,ms=1"]}}), 0.1)
    with pytest.raises(ConfigError, match="link.faults"):
        from_dict({"link": {"faults": [3]}})


def test_a_fault_campaign_sweep(tmp_path):
    spec = tmp_path / "campaign.toml"
    spec.write_text('''[sweep]
name = "campaign"
scenario = "default"
duration_s = 1.5

[grid]
"link.faults" = [[], ["stall:downstream,ms=30,start_s=1"], ["latency:downstream,ms=2,start_s=0.5"]]
''')
    r = subprocess.run([sys.executable, "-m", "hil", "sweep", str(spec), "--workers", "1",
                        "--out", str(tmp_path / "t.json")], cwd=REPO, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = json.loads((tmp_path / "t.json").read_text())
    rows = rows["runs"] if isinstance(rows, dict) else rows
    states = [row["final_state"] for row in rows]
    assert states[1] == "SAFE_STOP" and states[0] != "SAFE_STOP" and states[2] != "SAFE_STOP"


def test_hil_up_needs_the_proxy_for_link_faults():
    r = subprocess.run([sys.executable, "-m", "hil", "up", "--duration", "1", "--port", "0",
                        "--admin-port", "0", "--set", 'link.faults=["latency:downstream,ms=5"]'],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Traceback" not in r.stderr
    assert "--via-proxy" in r.stderr, r.stderr


def test_a_sweep_checks_link_faults_once_and_refuses_bad_grid_values_in_any_order():
    def dry(*grid):
        args = [sys.executable, "-m", "hil", "sweep", "--dry-run"]
        for g in grid:
            args += ["--grid", g]
        return subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=60)
    bad = dry('link.faults=[],["latency:sideways,ms=1"]')
    assert bad.returncode == 2 and "run 2: link.faults[1]" in bad.stderr, bad.stderr
    # a --grid gain the config refuses is bad usage, whatever the order of the runs
    for kp in ("controller.kp[2]=-5,80", "controller.kp[2]=80,-5"):
        refused = dry('link.faults=["latency:downstream,ms=2"]', kp)
        assert refused.returncode == 2, refused.stderr
        assert "--grid controller.kp[2]: value -5 is refused" in refused.stderr, refused.stderr
