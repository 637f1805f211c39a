"""The stale-data rows' reset -> READY wait (hil/faults/rows.py) without processes: READY
reached after the reset counts even when a trip of the session's own left it before a poll
saw it; such a trip is reported with the machine's floor."""

import pytest

from hil.bench import floor
from hil.faults import rows
from hil.faults.rig import RowFailed


class ScriptedRig:
    """Answers status polls from a script; wait_until polls without sleeping."""

    def __init__(self, statuses):
        self.statuses = list(statuses)
        self.polls = 0

    def status(self):
        self.polls += 1
        return self.statuses.pop(0) if len(self.statuses) > 1 else self.statuses[0]

    def wait_until(self, done, timeout_s):
        return any(done() for _ in range(20))

    def log_tails(self):
        return "plant: (nothing)"


def st(state, t_last, t_s=5.0):
    return {"state": state, "t_s": t_s, "last_transition": {"t_s": t_last, "state": state}}


T_RESET = 4.0


def test_ready_seen_by_a_poll_ends_the_wait():
    rig = ScriptedRig([st("SAFE_STOP", 3.5), st("INIT_CHECK", 4.001), st("READY", 4.004)])
    rows._past_reset(rig, T_RESET)
    assert rig.polls == 3


def test_a_trip_after_ready_that_the_polls_missed_ends_the_wait_too():
    # SAFE_STOP -> INIT_CHECK -> READY -> ESTOP -> SAFE_STOP between two polls
    rig = ScriptedRig([st("SAFE_STOP", 3.5), st("SAFE_STOP", 4.2)])
    rows._past_reset(rig, T_RESET)
    assert rig.polls == 2


def test_the_safe_stop_before_the_reset_does_not_end_the_wait():
    rig = ScriptedRig([st("SAFE_STOP", 3.5)])
    with pytest.raises(RowFailed, match=r"did not get past the reset within 5 s \(last state "
                                        r"SAFE_STOP"):
        rows._past_reset(rig, T_RESET)


def test_a_trip_after_ready_is_reported_with_the_floor(monkeypatch):
    probed = []
    monkeypatch.setattr(floor, "measure", lambda s: probed.append(s) or
                        {"t0": 0.0, "t1": s, "loops": 1000, "threshold_s": 1e-3,
                         "gaps": [[0.5, 0.007], [1.0, 0.0015]]})
    report = {"states": [
        {"t_s": 4.001, "state": "INIT_CHECK", "event": "reset"},
        {"t_s": 4.004, "state": "READY", "event": "init_ok"},
        {"t_s": 6.25, "state": "ESTOP", "event": "stale_data", "value": 7.0},
        {"t_s": 6.26, "state": "SAFE_STOP", "event": "duty_zero"},
        {"t_s": 9.0, "state": "ESTOP", "event": rows.SHUTDOWN_EVENT}]}
    trip = rows._trip_after(report, 4.004)
    assert probed == [rows.FLOOR_PROBE_S]
    assert (trip["t_s"], trip["event"], trip["value"]) == (6.25, "stale_data", 7.0)
    assert trip["floor_after"]["over_ms"]["5"] == 1 and trip["floor_after"]["max_ms"] == 7.0
    report["states"] = report["states"][:2] + report["states"][-1:]   # only the shutdown e-stop
    assert rows._trip_after(report, 4.004) is None and len(probed) == 1
