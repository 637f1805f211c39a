"""Simulated-realtime in-process runs with the proxy's fault models on the link
(``link.faults``, what ``hil sweep`` uses for fault campaigns)."""

import json
import subprocess
import sys

import pytest

from hil.errors import UserError
from hil.inprocess import run_lockstep
from hil.inprocess_rt import run_realtime_sim, run_session
from hil.sweep_run import session_report
from hil_tests.programs import REPO
from protocol.config import ConfigError, from_dict


def report(faults, duration_s=3.0, **extra):
    cfg = from_dict({"link": {"faults": faults}, **extra})
    s = run_realtime_sim(cfg, duration_s)
    return session_report(s, s.firmware.tick_k), s


def estops(rep):
    return [(s["t_s"], s["event"]) for s in rep["states"] if s["state"] == "ESTOP"]


def test_the_same_faults_and_seed_give_the_same_run():
    faults = ["latency:downstream,ms=2,jitter_ms=1", "drop:upstream,every=20"]
    a, _ = report(faults, 2.0)
    b, _ = report(faults, 2.0)
    assert a["joints"] == b["joints"] and a["states"] == b["states"] and a["link"] == b["link"]


def test_without_faults_it_tracks_like_lockstep():
    """The same cores on both runners: the realtime semantics (commands applied at the
    substep after their release) change the tracking by little."""
    cfg = from_dict({})
    lock = run_lockstep(cfg, 3.0)
    lrep = session_report(lock, lock.firmware.tick_k)
    rrep, s = report([], 3.0)
    assert s.link_stats.state_frames_received == 3000 and s.link_stats.watchdog_trips == 0
    assert not estops(rrep)
    for a, b in zip(lrep["joints"], rrep["joints"]):
        assert b["rmse_rad"] == pytest.approx(a["rmse_rad"], rel=0.1, abs=2e-3)


def test_a_downstream_stall_trips_the_stale_data_estop_after_5_ms():
    rep, s = report(["stall:downstream,ms=50,start_s=1"], 1.5)
    (t, event), *_ = estops(rep)
    assert event == "stale_data"
    # the last frame before the stall is the one of t = 1.000 s; the seed's limit is 5 ms
    assert 1.005 <= t <= 1.0065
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


def test_closing_faults_and_bad_specs_are_refused_with_a_reason():
    with pytest.raises(UserError, match="reconnect"):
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
