"""The multi-rate task table: releases per rate, held outputs, overrun accounting."""

import numpy as np
import pytest

from controller_target.hal import ParameterError
from controller_target.scheduler import RateTable, Task, divisor
from hil_config.schema import from_dict


def test_each_task_is_released_on_its_own_period():
    cfg = from_dict({"controller": {"rates": {"position_hz": 500.0, "trajectory_hz": 100.0}}})
    table = RateTable(cfg.controller.rates, 1e-3)
    pos, traj = table["position"], table["trajectory"]
    assert (pos.every_ticks, traj.every_ticks) == (2, 10)
    assert [k for k in range(25) if traj.due(k)] == [0, 10, 20]
    assert sum(pos.due(k) for k in range(1000)) == 500


@pytest.mark.parametrize("rate", [300.0, 2000.0, 0.0])
def test_a_rate_that_is_not_a_whole_fraction_of_the_timer_is_refused(rate):
    with pytest.raises(ParameterError, match="divided by a whole number"):
        divisor(rate, 1e-3, "position")


def test_an_execution_longer_than_the_period_is_an_overrun():
    t = Task("trajectory", 10, 0.01)
    for s in (0.002, 0.011, 0.009, 0.05):
        t.account(s)
    summary = t.summary()
    assert (summary["releases"], summary["overruns"]) == (4, 2)
    assert summary["exec_us"]["max"] == pytest.approx(50_000.0)


def run(rates, ticks=1500):
    from hil_tests.conftest import run_lockstep
    cfg = from_dict({"controller": {"rates": rates}, "scenario": {"duration_s": ticks * 1e-3}})
    duties = []
    s = run_lockstep(cfg, on_step=lambda k, f, c: duties.append(c.duty.copy()))
    return s.firmware, np.array(duties)


def test_the_firmware_counts_releases_per_rate_and_holds_the_duty_between_them():
    fw, duties = run({"position_hz": 100.0, "trajectory_hz": 50.0})
    tasks = {t["task"]: t for t in fw.report()["tasks"]}
    assert tasks["position"]["releases"] == 150 and tasks["trajectory"]["releases"] == 75
    assert 0 <= tasks["position"]["overruns"] <= 150   # wall-clock exec times: a VM stall may count
    moving = duties[300:1500]          # RUNNING: the duty changes only at position releases
    changes = np.flatnonzero(np.any(np.diff(moving, axis=0) != 0, axis=1)) + 1 + 300
    assert len(changes) > 50 and np.all(changes % 10 == 0)


def test_a_100_hz_task_loop_tracks_as_well_as_a_1_khz_one():
    slow, _ = run({"trajectory_hz": 100.0})
    fast, _ = run({"trajectory_hz": 1000.0})
    a, b = slow.record.data, fast.record.data
    # the constant-jerk hold reproduces the plan's reference to within its own grid's error
    assert np.abs(a[:, 1:7] - b[:, 1:7]).max() < 1e-5
    rmse = lambda f: np.array([j["rmse_rad"] for j in f.report()["joints"]])  # noqa: E731
    assert np.all(rmse(slow) < rmse(fast) + 1e-4)
