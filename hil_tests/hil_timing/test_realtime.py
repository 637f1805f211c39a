"""Real-time settings (hil_timing/realtime.py): which CPU each time-critical thread gets, the
config keys' messages, SCHED_FIFO's refusal line, the collector between deadlines."""

from __future__ import annotations

import gc
import logging
import os
import subprocess
import sys
import threading
import time

import pytest

from hil_config.schema import ConfigError, loads
from hil_timing import realtime as R
from hil_timing.clock import SimClock
from hil_timing.pacing import Periodic
from hil_tests.programs import REPO

linux_2cpus = pytest.mark.skipif(not sys.platform.startswith("linux") or len(R.usable_cpus()) < 2,
                                 reason="per-thread affinity needs Linux and 2 CPUs")


@pytest.fixture
def gc_off():
    """Automatic collection off for the test (what the plan does), back on after it."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def test_auto_gives_both_programs_the_last_cpu_and_the_side_threads_a_place_beside_it():
    two, four = [0, 1], [0, 1, 2, 3]
    assert R.critical_cpu("auto", "controller", two) == 1
    assert R.critical_cpu("auto", "plant", two) == 1    # one realtime CPU, kept polling
    for cpus in (two, four):
        c = R.plan("controller", "auto", 0, "python", other_cpu="auto", cpus=cpus)
        p = R.plan("plant", "auto", 0, "python", other_cpu="auto", cpus=cpus)
        assert c.cpu == p.cpu == cpus[-1] and not c.side_cpus and not p.side_cpus
        assert c._side() == set(cpus) - {cpus[-1]}      # normal scheduling: off it
        c.fifo = True
        # SCHED_FIFO: beside it, below it: they run only while both critical threads sleep,
        # never contending for the GIL in parallel (a status poll every 0.3 s was an
        # overrun every 0.3 s with them on the other CPU)
        assert c._side() == {cpus[-1]}
    # two CPUs given apart, none spare: the side threads beside their own under SCHED_FIFO
    c = R.plan("controller", 1, 0, "python", other_cpu=0, cpus=two)
    assert (c.cpu, set(c.side_cpus), c._side()) == (1, set(), {0})
    c.fifo = True
    assert c._side() == {1}                             # SCHED_FIFO: beside it (the GIL)
    assert R.plan("plant", 3, 0, "python", other_cpu=2, cpus=four).side_cpus == {0, 1}


def test_one_cpu_or_none_pins_nothing():
    assert R.critical_cpu("auto", "controller", [0]) is None
    assert R.critical_cpu("none", "plant", [0, 1]) is None
    p = R.plan("plant", "none", 0, "python", cpus=[0, 1])
    assert p.cpu is None and not p.side_cpus


def test_a_cpu_the_process_may_not_use_is_refused_with_the_key_and_the_usable_cpus():
    with pytest.raises(ValueError, match=r"controller\.cpu = 7: this process may run on CPU\(s\) "
                                         r"0, 1 only"):
        R.plan("controller", 7, 0, "python", cpus=[0, 1])


@pytest.mark.parametrize("text, why", [
    ("[controller]\ncpu = -1", r"controller\.cpu = -1: expected 'auto', 'none' or a CPU number"),
    ("[plant]\ncpu = 'any'", r"plant\.cpu = 'any': expected 'auto', 'none' or a CPU number"),
    ("[plant]\ncpu = true", r"plant\.cpu = True: expected"),
    ("[controller]\nrt_priority = 100", r"controller\.rt_priority = 100: expected a value <= 99"),
    ("[plant]\ngc = 'off'", r"plant\.gc = 'off': expected one of 'between_deadlines', 'python'"),
])
def test_the_keys_are_validated_with_clear_messages(text, why):
    with pytest.raises(ConfigError, match=why):
        loads(text)


def test_the_keys_default_to_auto_fifo_10_polling_and_the_collector_between_deadlines():
    cfg = loads("[controller]\ncpu = 1\n[plant]\ncpu = 'none'\nrt_priority = 0\ncpu_idle = 'os'")
    assert (cfg.controller.cpu, cfg.plant.cpu, cfg.plant.rt_priority, cfg.plant.cpu_idle) == \
        (1, "none", 0, "os")
    d = loads("")
    assert (d.controller.cpu, d.controller.rt_priority, d.controller.gc, d.controller.cpu_idle) \
        == ("auto", 10, "between_deadlines", "poll")
    # level with the controller: on their shared CPU neither preempts the other
    assert (d.plant.cpu, d.plant.rt_priority, d.plant.gc, d.plant.cpu_idle) == \
        ("auto", 10, "between_deadlines", "poll")


def test_a_bad_cpu_idle_is_refused_with_the_key_and_the_choices():
    with pytest.raises(ConfigError, match=r"plant\.cpu_idle = 'halt': expected one of 'poll', 'os'"):
        loads("[plant]\ncpu_idle = 'halt'")
    with pytest.raises(ValueError, match=r"controller\.cpu_idle = 'x': expected one of 'poll'"):
        R.plan("controller", "auto", 0, "python", idle="x", cpus=[0, 1])


def _qos(tmp_path, value="0"):
    """A stand-in for /sys/devices/system/cpu/cpu1/power/pm_qos_resume_latency_us, on a
    machine with a cpuidle driver (``DRIVER``: the setting reaches the idle loop)."""
    f = tmp_path / "cpu1" / "pm_qos_resume_latency_us"
    f.parent.mkdir()
    f.write_text(value + "\n")
    _driver(tmp_path)
    return str(tmp_path / "cpu{cpu}" / "pm_qos_resume_latency_us"), f


def _driver(tmp_path, name="haltpoll"):
    """A stand-in for /sys/devices/system/cpu/cpuidle/current_driver."""
    d = tmp_path / "current_driver"
    d.write_text(name + "\n")
    return str(d)


def _poll(tmp_path, template, name="haltpoll"):
    """PollWhenIdle(cpu) as the plan makes it, on the stand-ins."""
    real, driver = R.PollWhenIdle, _driver(tmp_path, name)
    return lambda cpu: real(cpu, template, tmp_path / "s", driver)


def test_pm_qos_counts_only_through_a_cpuidle_driver(tmp_path):
    assert R.pm_qos_effective(_driver(tmp_path, "haltpoll"))
    assert R.pm_qos_effective(_driver(tmp_path, "acpi_idle"))
    assert not R.pm_qos_effective(_driver(tmp_path, "none"))    # Firecracker: HLT regardless
    assert not R.pm_qos_effective(str(tmp_path / "missing"))


def _spinner_of(pid):
    """(policy, affinity) of a running spinner, or None once it has ended."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                return None
        return os.sched_getscheduler(pid), os.sched_getaffinity(pid)
    except (FileNotFoundError, ProcessLookupError):
        return None


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling classes")
def test_without_a_cpuidle_driver_an_idle_spinner_keeps_the_cpu_polling(tmp_path):
    """The setting would change nothing: a process spins on the CPU at SCHED_IDLE instead
    (it runs only when nothing else there can), the sysfs file is left alone, and the
    spinner ends at release."""
    template, f = _qos(tmp_path, "0")
    cpu = R.usable_cpus()[-1]
    hold = R.PollWhenIdle(cpu, template, tmp_path / "s", _driver(tmp_path, "none"))
    assert hold.hold() is None and hold.how == "spinner"
    try:
        assert _spinner_of(hold.spinner) == (os.SCHED_IDLE, {cpu})
        assert f.read_text() == "0\n"
    finally:
        pid = hold.spinner
        hold.release()
    assert _spinner_of(pid) is None and hold.spinner is None
    hold.release()   # twice (the loop's end, then atexit)


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling classes")
def test_the_idle_spinner_ends_with_a_killed_holder(tmp_path):
    code = ("import sys; from hil_timing import realtime as R; "
            f"h = R.PollWhenIdle({R.usable_cpus()[-1]}, driver={str(tmp_path / 'none')!r}); "
            "assert h.hold() is None; print(h.spinner, flush=True); sys.stdin.read()")
    holder = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        pid = int(holder.stdout.readline())
        assert _spinner_of(pid) is not None
    finally:
        holder.kill()
        holder.wait()
    deadline = time.monotonic() + 5.0   # it looks for its parent every few milliseconds
    while _spinner_of(pid) is not None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert _spinner_of(pid) is None


def test_poll_when_idle_writes_na_and_restores_the_value_it_found(tmp_path):
    template, f = _qos(tmp_path, "0")
    hold = R.PollWhenIdle(1, template, state_dir=tmp_path / "state",
                          driver=_driver(tmp_path))
    assert hold.hold() is None and hold.how == "pm_qos" and hold.spinner is None
    assert f.read_text() == "n/a"
    assert (tmp_path / "state" / "cpu1-pm_qos_resume_latency_us").read_text().strip() == "0"
    hold.release()
    assert f.read_text() == "0"
    assert not (tmp_path / "state" / "cpu1-pm_qos_resume_latency_us").exists()
    hold.release()                                      # twice (the loop's end, then atexit)
    assert f.read_text() == "0"


def test_poll_when_idle_after_a_killed_holder_restores_the_original_value(tmp_path):
    template, f = _qos(tmp_path, "0")
    state = tmp_path / "state"
    R.PollWhenIdle(1, template, state_dir=state, driver=_driver(tmp_path)).hold()   # never released: SIGKILL
    assert f.read_text() == "n/a"
    nxt = R.PollWhenIdle(1, template, state_dir=state, driver=_driver(tmp_path))
    assert nxt.hold() is None and f.read_text() == "n/a"
    nxt.release()
    assert f.read_text() == "0"                           # what the first one found


def test_what_a_killed_holder_left_polling_is_restored_after_the_session(tmp_path):
    template, f = _qos(tmp_path, "0")
    state = tmp_path / "state"
    R.PollWhenIdle(1, template, state_dir=state, driver=_driver(tmp_path)).hold()   # never released: SIGKILL
    assert f.read_text() == "n/a"
    assert R.restore_leftovers(state, template) == [1]
    assert f.read_text() == "0" and not list(state.iterdir())
    assert R.restore_leftovers(state, template) == []     # nothing left the second time
    hold = R.PollWhenIdle(1, template, state_dir=state, driver=_driver(tmp_path))   # a clean holder leaves nothing
    hold.hold()
    hold.release()
    assert R.restore_leftovers(state, template) == [] and f.read_text() == "0"


def test_poll_when_idle_leaves_a_setting_of_the_users_own_alone(tmp_path):
    template, f = _qos(tmp_path, "n/a")                   # set by hand, nothing saved
    hold = R.PollWhenIdle(1, template, state_dir=tmp_path / "state", driver=_driver(tmp_path))
    assert hold.hold() is None
    hold.release()
    assert f.read_text().strip() == "n/a"


def test_poll_when_idle_not_permitted_is_one_warning_naming_the_key(tmp_path, monkeypatch, caplog):
    """PM QoS not permitted and no idle spinner either (it could not run there)."""
    template = str(tmp_path / "missing{cpu}" / "pm_qos_resume_latency_us")
    monkeypatch.setattr(R.PollWhenIdle, "_spin",
                        lambda self: "no idle spinner: it could not run on CPU 1")
    monkeypatch.setattr(R, "PollWhenIdle", _poll(tmp_path, template))
    monkeypatch.setattr(R, "_set_affinity", lambda *a: True)
    p = R.plan("plant", 1, 0, "python", idle="poll", cpus=[0, 1])
    with caplog.at_level(logging.WARNING, logger="realtime"):
        p.enter_critical()
    try:
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 1 and "plant: CPU 1 not kept polling when idle" in lines[0]
        assert "plant.cpu_idle = 'os'" in lines[0]
        assert p.polling is None and p.as_dict()["cpu_idle"] == "os"
    finally:
        p.leave_critical()


def test_the_plan_holds_polling_while_critical_and_gives_it_back_at_the_end(tmp_path, monkeypatch):
    template, f = _qos(tmp_path, "0")
    monkeypatch.setattr(R, "PollWhenIdle", _poll(tmp_path, template))
    monkeypatch.setattr(R, "_set_affinity", lambda *a: True)
    p = R.plan("controller", 1, 0, "python", idle="poll", cpus=[0, 1])
    p.enter_critical()
    try:
        assert f.read_text() == "n/a" and p.as_dict()["cpu_idle"] == "poll"
        assert "its CPU polling when idle" in p.describe()
    finally:
        p.leave_critical()
    assert f.read_text() == "0"


def test_fifo_refused_says_so_once_and_the_thread_keeps_normal_scheduling(monkeypatch, caplog):
    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(R.os, "sched_setscheduler", refuse, raising=False)
    p = R.plan("plant", "none", 20, "python", cpus=[0, 1])
    with caplog.at_level(logging.WARNING, logger="realtime"):
        p.enter_critical()
    assert not p.fifo
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 1 and "SCHED_FIFO 20 not permitted (Operation not permitted)" in lines[0]
    assert "plant.rt_priority = 0" in lines[0]
    assert p.spin_cap(1e-3, 200e-6) == 1e-3     # no FIFO: the busy-wait as configured


def test_under_fifo_the_busy_wait_leaves_most_of_the_period_asleep():
    p = R.Plan("plant", fifo=True)
    assert p.spin_cap(1e-3, 200e-6) == pytest.approx(R.FIFO_MAX_SPIN_FRACTION * 200e-6)
    assert p.spin_cap(1e-4, 1e-3) == 1e-4      # already short enough


def beside_a_side_thread(critical) -> None:
    """Run ``critical(side)`` in a thread of its own while another thread (``side``) waits."""
    side_ready, stop = threading.Event(), threading.Event()
    side = threading.Thread(target=lambda: (side_ready.set(), stop.wait(10)), name="side")
    side.start()
    side_ready.wait(5)
    try:
        t = threading.Thread(target=critical, args=(side,))
        t.start()
        t.join(10)
    finally:
        stop.set()
        side.join(5)


@linux_2cpus
def test_enter_pins_the_thread_moves_the_others_off_and_leave_undoes_it():
    cpus = R.usable_cpus()
    p = R.plan("controller", "auto", 0, "between_deadlines", other_cpu="auto")
    seen = {}

    def critical(side):
        p.enter_critical()
        seen["mine"] = os.sched_getaffinity(0)
        seen["side"] = os.sched_getaffinity(side.native_id)
        seen["gc"] = gc.isenabled()
        p.leave_critical()
        seen["mine_after"] = os.sched_getaffinity(0)
        seen["side_after"] = os.sched_getaffinity(side.native_id)

    was = gc.isenabled()
    beside_a_side_thread(critical)
    assert seen["mine"] == {cpus[-1]} and cpus[-1] not in seen["side"]
    assert seen["gc"] is False and gc.isenabled() is was
    assert seen["mine_after"] == seen["side_after"] == set(cpus)
    assert "cpu %d" % cpus[-1] in p.describe()


def test_the_young_generation_is_collected_only_with_slack_for_it(gc_off):
    g = R.GcBetweenDeadlines(threshold=100)
    gc.collect()
    assert not g.maybe_collect(1.0)                 # nothing due
    junk = [[] for _ in range(200)]                 # 200 new containers: due
    assert not g.maybe_collect(g.longest_s)         # not enough slack: the deadline first
    assert g.maybe_collect(g.longest_s + g.margin_s + 1e-3)
    assert g.collections == 1 and gc.get_count()[0] < 100
    del junk


def test_without_slack_a_collection_is_forced_once_far_behind(gc_off):
    g = R.GcBetweenDeadlines(threshold=10, force_factor=5)
    gc.collect()
    junk = [[] for _ in range(60)]
    assert g.maybe_collect(0.0) and g.forced == 1
    del junk


def test_every_gen1_every_th_collection_is_of_generation_1(gc_off, monkeypatch):
    gens = []
    monkeypatch.setattr(R.gc, "collect", lambda gen=2: gens.append(gen) or 0)
    monkeypatch.setattr(R.gc, "get_count", lambda: (1000, 0, 0))
    g = R.GcBetweenDeadlines(gen1_every=3)
    for _ in range(8):
        g.maybe_collect(1.0)
    assert gens == [0, 0, 0, 1, 0, 0, 0, 1]


def test_periodic_collects_before_the_sleep_to_a_release(gc_off):
    class Collector:
        def __init__(self):
            self.slacks = []

        def maybe_collect(self, slack_s):
            self.slacks.append(slack_s)
            return False

    clock, col = SimClock(), Collector()
    p = Periodic(clock, 1e-3, gc=col)
    p.start()
    p.release(0)
    clock.advance(0.3e-3)
    p.release(1)
    assert col.slacks == [pytest.approx(0.0), pytest.approx(0.7e-3)]


def _fifo_permitted() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (AttributeError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO not permitted here")
def test_fifo_puts_the_other_python_threads_just_below_and_leave_restores_both():
    cpus = R.usable_cpus()
    p = R.plan("plant", "auto", 10, "python", other_cpu="auto")
    seen = {}

    def critical(side):
        me = threading.get_native_id()
        p.enter_critical()
        seen["cpus"] = (os.sched_getaffinity(me), os.sched_getaffinity(side.native_id))
        seen["mine"] = (os.sched_getscheduler(me), os.sched_getparam(me).sched_priority)
        seen["side"] = (os.sched_getscheduler(side.native_id),
                        os.sched_getparam(side.native_id).sched_priority)
        # the busy-wait under it is bounded: the thread sleeps every period
        seen["spin"] = p.spin_cap(1e-3, 200e-6)
        p.leave_critical()
        seen["after"] = (os.sched_getscheduler(me), os.sched_getscheduler(side.native_id))

    beside_a_side_thread(critical)
    assert seen["mine"] == (os.SCHED_FIFO, 10) and seen["side"] == (os.SCHED_FIFO, 1)
    assert seen["spin"] == pytest.approx(100e-6)
    assert seen["after"] == (os.SCHED_OTHER, os.SCHED_OTHER)
    if len(cpus) >= 2:   # the realtime CPU (the last) for both: the side just below it
        assert seen["cpus"] == ({cpus[-1]}, {cpus[-1]})


def test_an_event_driven_thread_asks_for_fifo_and_says_how_to_turn_it_off(monkeypatch, caplog):
    asked = []

    def refuse(tid, policy, param):
        asked.append(param.sched_priority)
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(R.os, "sched_setscheduler", refuse, raising=False)
    assert R.fifo_this_thread(0, "hil proxy", "--rt-priority 0") is False and asked == []
    with caplog.at_level(logging.WARNING, logger="realtime"):
        assert R.fifo_this_thread(5, "hil proxy", "--rt-priority 0") is False
    assert asked == [5]
    (line,) = [r.getMessage() for r in caplog.records]
    assert line.startswith("hil proxy: SCHED_FIFO 5 not permitted") and "--rt-priority 0" in line
