"""Real-time settings of a process and its threads: the garbage collector out of the loop,
CPU pinning and SCHED_FIFO for the one time-critical thread of each program.

A realtime session runs two time-critical threads: the controller's tick thread and the
plant's physics thread. Each program builds a :class:`Plan` from its config keys at start-up
(``controller.cpu`` / ``plant.cpu``, ``controller.rt_priority`` / ``plant.rt_priority``,
``controller.gc`` / ``plant.gc``; :func:`plan` validates them against the machine) and its
time-critical thread calls :meth:`Plan.enter_critical` once, as it starts:

* **CPU pinning** (``cpu``: "auto" | a CPU number | "none"). "auto": with >= 2 CPUs in the
  process's affinity mask, both time-critical threads share the last one, the realtime CPU
  (both at ``rt_priority`` 10: at one SCHED_FIFO level neither preempts the other, each
  runs until it sleeps); with one CPU nothing is pinned. Every other thread of the process (the admin
  server, the recorder's writer, the plant's asyncio loop) goes, under SCHED_FIFO, to the
  realtime CPU too, at SCHED_FIFO 1 (below): it runs only while both time-critical threads
  sleep, so it never holds the GIL in parallel with them (on the other CPU the admin
  thread serving a status poll every 0.3 s made an overrun every 0.3 s: every system call
  of a tick gave the GIL away for up to the switch interval); under normal scheduling off
  it. With CPUs given apart (``cpu`` numbers), the spare CPUs (off both time-critical
  ones), with none spare its own time-critical thread's CPU under SCHED_FIFO (see
  :meth:`Plan._side`), else off it; threads created later by them inherit that. Why one
  shared CPU: on the 2-vCPU VMs this is built on, the host
  stalls the VM's vCPUs far more often when both are busy (two spinning threads: 37 stalls
  over 5 ms in 20 s; one: 0-4), so only one CPU may be kept awake (below), and the two
  threads together use about a third of it (docs/benchmarks.md, "Realtime settings").
* **Polling idle** (``cpu_idle``: "poll" | "os"). "poll": while the session runs, the
  time-critical thread's CPU polls instead of halting when it has nothing to run (Linux PM
  QoS, :class:`PollWhenIdle`: the CPU's ``pm_qos_resume_latency_us`` set to "n/a", as
  cyclictest and PREEMPT_RT set-ups keep an RT core out of deep idle states; root only,
  restored at exit; where it has no effect (no cpuidle driver) or may not be written, an
  idle spinner: a SCHED_IDLE process spinning on that CPU; one log line when neither can
  be had). On a VM a halted vCPU wakes late and
  with cold caches: here a firmware tick costs 140 us after a halt and 46 us on a polling
  CPU, and the plant's frames were up to 8 ms late (stale-data e-stops) when its CPU
  halted.
* **SCHED_FIFO** (``rt_priority``: 1-99; 0 = normal scheduling) for the time-critical
  thread where the OS permits it (Linux as root or with CAP_SYS_NICE); one log line says
  when it does not. A SCHED_FIFO thread must sleep every cycle: a thread that spins
  without sleeping is throttled by the kernel (``sched_rt_runtime_us``: 50 ms of every
  second) and starves everything else on its core, so :meth:`Plan.spin_cap` bounds the
  busy-wait of the clock to :data:`FIFO_MAX_SPIN_FRACTION` of the period under it. The
  process's other Python threads (the admin server, the recorder's writer, the plant's
  asyncio loop; they all block between events, none spins) get SCHED_FIFO 1, below it: the
  GIL has no priority inheritance, and one of them preempted by an ordinary process while
  it holds the GIL would hold the time-critical thread up for a time slice (milliseconds).
* **The garbage collector** (``gc``: "between_deadlines" | "python"). "between_deadlines":
  at :meth:`Plan.enter_critical` everything allocated so far (modules, the model, the JIT's
  objects) is collected once and frozen (``gc.freeze``: never scanned again), automatic
  collection is disabled, and the time-critical loop collects the young generation itself,
  between deadlines, when there is slack for it (:class:`GcBetweenDeadlines`). "python":
  CPython's automatic collector, which runs whenever allocations cross its threshold, i.e.
  in the middle of a tick.

Everything here is best effort outside Linux (no affinity, no SCHED_FIFO: the plan says so
and the program runs as before).
"""

from __future__ import annotations

import atexit
import gc
import logging
import os
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("realtime")

CPU_CHOICES = ("auto", "none")
GC_MODES = ("between_deadlines", "python")
IDLE_MODES = ("poll", "os")
ROLES = ("controller", "plant")
# "auto": the time-critical thread of each role on this CPU of the sorted usable ones (both
# on the last: one realtime CPU, kept polling; the module docstring says why)
_AUTO_INDEX = {"controller": -1, "plant": -1}

PM_QOS_RESUME_LATENCY = "/sys/devices/system/cpu/cpu{cpu}/power/pm_qos_resume_latency_us"
NO_RESUME_LATENCY = "n/a"   # no idle state that takes time to leave: the CPU polls
CPUIDLE_DRIVER = "/sys/devices/system/cpu/cpuidle/current_driver"

# The idle spinner (PollWhenIdle without a cpuidle driver): a bare loop pinned to the CPU at
# SCHED_IDLE, which ends when its parent does (checked every few milliseconds).
_SPINNER = """
import os, sys
cpu, parent = int(sys.argv[1]), int(sys.argv[2])
try:
    os.sched_setaffinity(0, {cpu})
except OSError:
    sys.exit(3)
try:   # SCHED_IDLE or nothing: a nice-19 spinner could still delay a tick at normal priority
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
except (AttributeError, OSError):
    sys.exit(4)
os.write(1, b"ready\\n")   # (one write: the parent may read and close at once)
os.close(1)
while os.getppid() == parent:
    for _ in range(100000):
        pass
"""


def pm_qos_effective(driver: str = CPUIDLE_DRIVER) -> bool:
    """Does a CPU's PM QoS resume latency reach its idle loop? Only through a cpuidle
    driver: without one (``current_driver`` "none" or absent, as on Firecracker and other
    minimal VMs) the idle loop halts the CPU whatever the setting."""
    try:
        return Path(driver).read_text().strip() not in ("", "none")
    except OSError:
        return False


SAVED_SUFFIX = "-pm_qos_resume_latency_us"


def _state_dir(state_dir: Path | None = None) -> Path:
    return state_dir if state_dir is not None else (
        Path(tempfile.gettempdir()) / f"hil-workbench-{os.getuid()}")


def restore_leftovers(state_dir: Path | None = None,
                      template: str = PM_QOS_RESUME_LATENCY) -> list[int]:
    """After a session whose programs may have been killed (``hil up`` calls it when both
    have ended; the test suite at its end): every CPU a holder left polling gets its saved
    value back. Returns those CPUs. A holder that ended normally left nothing to do."""
    restored = []
    try:
        saved = sorted(_state_dir(state_dir).glob(f"cpu*{SAVED_SUFFIX}"))
    except OSError:
        return restored
    for f in saved:
        cpu = f.name[3:-len(SAVED_SUFFIX)]
        if not cpu.isdigit():
            continue
        try:
            value = f.read_text().strip()
            path = Path(template.format(cpu=int(cpu)))
            if value and value != NO_RESUME_LATENCY and path.read_text().strip() == NO_RESUME_LATENCY:
                path.write_text(value)
                restored.append(int(cpu))
            f.unlink()
        except OSError:
            pass
    return restored


class PollWhenIdle:
    """Keep one CPU polling instead of halting while held: Linux per-CPU PM QoS where a
    cpuidle driver applies it, else an idle spinner.

    PM QoS: :meth:`hold` reads the CPU's ``pm_qos_resume_latency_us`` (normally "0": no
    constraint), keeps it in a small file in the runtime directory and writes "n/a"; the
    cpuidle governor then never picks a halting state for that CPU. :meth:`release` (at
    the end of the loop, else at exit) writes the old value back. The sysfs setting
    outlives a process killed by SIGKILL: :func:`restore_leftovers` (``hil up`` when both
    programs have ended) writes the saved value back, and so does the next holder when it
    ends. Two sessions on one machine share the setting: the first
    to end restores it.

    The idle spinner: without a cpuidle driver (:func:`pm_qos_effective`; the 2-vCPU
    Firecracker VMs this is built on have none) the setting changes nothing and the CPU
    halts between deadlines; so does a CPU whose setting this user may not write. Then
    :meth:`hold` starts a process that spins on that CPU at SCHED_IDLE: it runs only when
    nothing else there can, the session's threads preempt it at once, and the CPU never
    halts. It ends at :meth:`release` or with this process (a SIGKILL included). Measured
    here: the same firmware tick took 6.7 us back to back, 15.6-33 us after a 1 ms sleep on
    a halting CPU, 10.5 us beside the spinner (docs/benchmarks.md, "A CPU that halts")."""

    def __init__(self, cpu: int, template: str = PM_QOS_RESUME_LATENCY,
                 state_dir: Path | None = None, driver: str = CPUIDLE_DRIVER) -> None:
        self.cpu = cpu
        self.path = Path(template.format(cpu=cpu))
        self.saved = _state_dir(state_dir) / f"cpu{cpu}{SAVED_SUFFIX}"
        self.driver = driver
        self.previous: str | None = None   # the value to restore (None: not held)
        self.spinner: int | None = None    # the idle spinner's pid (None: none)
        self.how: str | None = None        # "pm_qos" or "spinner" while held

    def hold(self) -> str | None:
        """Make the CPU poll; None on success, else why not (one line)."""
        why = self._hold_pm_qos() if pm_qos_effective(self.driver) else None
        if why is None and self.previous is not None:
            self.how = "pm_qos"
            return None
        spun = self._spin()
        if spun is None:
            self.how = "spinner"
            return None
        return "; ".join(w for w in (why, spun) if w)

    def _spin(self) -> str | None:
        """Start the idle spinner on the CPU; None once it runs there, else why not. It is
        spawned at normal scheduling (``posix_spawn``'s scheduler; glibc refuses SCHED_IDLE
        there, the spinner takes it itself): a child of this (SCHED_FIFO, pinned) thread
        would otherwise start at its priority on the shared realtime CPU, and its
        interpreter's start-up would hold the other program's thread up. It inherits this
        thread's CPU (the spinner pins itself again)."""
        import select
        import sys
        r, w = os.pipe()
        try:
            try:
                pid = os.posix_spawn(
                    sys.executable, [sys.executable, "-S", "-c", _SPINNER, str(self.cpu),
                                     str(os.getpid())], os.environ,
                    file_actions=[(os.POSIX_SPAWN_OPEN, 0, os.devnull, os.O_RDONLY, 0),
                                  (os.POSIX_SPAWN_DUP2, w, 1),
                                  (os.POSIX_SPAWN_OPEN, 2, os.devnull, os.O_WRONLY, 0)],
                    setsid=True,   # a terminal's Ctrl-C is ours, not the spinner's
                    scheduler=(os.SCHED_OTHER, os.sched_param(0)))
            except (AttributeError, OSError, TypeError, ValueError) as exc:   # (no executable)
                return f"no idle spinner: {_why(exc)}"
            os.close(w)
            w = -1
            ready = select.select([r], [], [], 10.0)[0] and os.read(r, 16).strip() == b"ready"
        finally:
            os.close(r)
            if w >= 0:
                os.close(w)
        if not ready:
            _end(pid)
            return f"no idle spinner: it could not run on CPU {self.cpu} at SCHED_IDLE"
        self.spinner = pid
        atexit.register(self.release)
        return None

    def _hold_pm_qos(self) -> str | None:
        try:
            current = self.path.read_text().strip()
            previous = current
            if current == NO_RESUME_LATENCY:
                try:   # a holder that was killed, or another session: the original value
                    previous = self.saved.read_text().strip() or current
                except OSError:
                    pass
            else:
                self.saved.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
                self.saved.write_text(current + "\n")
            self.path.write_text(NO_RESUME_LATENCY)
        except OSError as exc:
            return _why(exc)
        self.previous = previous
        atexit.register(self.release)
        return None

    def release(self) -> None:
        """Stop the spinner, write the old value back (once; nothing if not held or it was
        "n/a" already)."""
        self.how = None
        spinner, self.spinner = self.spinner, None
        if spinner is not None:
            _end(spinner)
        previous, self.previous = self.previous, None
        if previous is None:
            return
        try:
            if previous != NO_RESUME_LATENCY:
                self.path.write_text(previous)
            self.saved.unlink(missing_ok=True)
        except OSError:
            pass

FIFO_MAX_SPIN_FRACTION = 0.5
"""Under SCHED_FIFO the clock busy-waits at most this fraction of the period before a
release: the thread then sleeps the rest of every period (no RT throttling, the core's other
threads run)."""


def usable_cpus() -> list[int]:
    """The CPUs this process may run on (sorted; the calling thread's mask, so ask before
    pinning); [] where the OS does not say."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):   # pragma: no cover - not Linux
        return []


def critical_cpu(setting, role: str, cpus: list[int] | None = None) -> int | None:
    """The CPU ``role``'s time-critical thread is pinned to, for the config value
    ``setting`` ("auto", "none" or a CPU number), or None (not pinned). ValueError, with
    the key and the usable CPUs, for a CPU this process may not run on."""
    cpus = usable_cpus() if cpus is None else cpus
    if setting == "none" or not cpus:
        return None
    if setting == "auto":
        return cpus[_AUTO_INDEX[role]] if len(cpus) >= 2 else None
    if setting not in cpus:
        raise ValueError(f"{role}.cpu = {setting!r}: this process may run on CPU(s) "
                         f"{', '.join(map(str, cpus))} only (its affinity mask); give one of "
                         "them, 'auto' or 'none'")
    return int(setting)


class GcBetweenDeadlines:
    """Young-generation collections, run by the time-critical loop between deadlines.

    With automatic collection disabled the loop calls :meth:`maybe_collect` with the time
    left before its next deadline; a collection runs when the young generation holds
    ``threshold`` new objects (CPython's own default, 700) and the slack exceeds the
    longest collection seen so far plus ``margin_s``: a collection never makes a deadline
    late. Generation 1 is collected instead of 0 every ``gen1_every`` collections (as
    CPython does); the old generation never (what start-up made is frozen; what the
    running session leaves as cyclic garbage is young). If there is never slack (an
    overloaded machine), a collection runs anyway once ``force_factor`` x ``threshold``
    objects wait, so that memory stays bounded.
    """

    __slots__ = ("threshold", "gen1_every", "margin_s", "force_at", "collections",
                 "forced", "longest_s", "_young", "_perf")

    def __init__(self, threshold: int = 700, gen1_every: int = 10, margin_s: float = 50e-6,
                 force_factor: int = 100) -> None:
        self.threshold = threshold
        self.gen1_every = gen1_every
        self.margin_s = margin_s
        self.force_at = threshold * force_factor
        self.collections = 0
        self.forced = 0
        self.longest_s = 100e-6      # until measured: a young collection takes ~10-100 us
        self._young = 0
        self._perf = time.perf_counter

    def maybe_collect(self, slack_s: float) -> bool:
        """Collect if due and ``slack_s`` (time to the next deadline) allows; True if it did."""
        pending = gc.get_count()[0]
        if pending < self.threshold:
            return False
        if slack_s < self.longest_s + self.margin_s:
            if pending < self.force_at:
                return False
            self.forced += 1
        gen = 1 if self._young >= self.gen1_every else 0
        self._young = 0 if gen else self._young + 1
        t = self._perf()
        gc.collect(gen)
        took = self._perf() - t
        if took > self.longest_s:
            self.longest_s = took
        self.collections += 1
        return True


@dataclass
class Plan:
    """One program's real-time settings, resolved; :meth:`enter_critical` applies them."""

    role: str
    cpu: int | None = None                 # the time-critical thread's CPU (None: not pinned)
    side_cpus: frozenset = frozenset()     # spare CPUs for the other threads (see _side)
    rt_priority: int = 0                   # SCHED_FIFO priority (0: normal scheduling)
    gc_mode: str = "python"
    all_cpus: frozenset = frozenset()      # the process's affinity mask before the plan
    fifo: bool = False                     # SCHED_FIFO in force (after enter_critical)
    pinned: bool = False                   # the critical thread is pinned (after enter_critical)
    gc: GcBetweenDeadlines | None = None   # "between_deadlines": the loop's collector
    notes: list = field(default_factory=list)   # what could not be applied, and why
    side_in_force: frozenset = frozenset()  # the other threads' CPUs (after enter_critical)
    side_priority: int = 1                 # the other Python threads' SCHED_FIFO (0: none)
    idle: str = "os"                       # cpu_idle: "poll" keeps the CPU polling
    polling: PollWhenIdle | None = None    # held (after enter_critical)
    _moved: list = field(default_factory=list)  # native ids whose affinity was changed
    _side_fifo: list = field(default_factory=list)   # native ids given side_priority
    _gc_was_enabled: bool = False

    def enter_critical(self) -> "Plan":
        """Called by the time-critical thread itself, once: the collector out of the loop
        (a full collection first, still at normal priority), SCHED_FIFO (the process's other
        Python threads just below it), pin it (the process's other threads to the CPUs of
        :meth:`_side`)."""
        tid = threading.get_native_id()
        # the full collection first, at normal priority: in a process with numba and
        # Pinocchio loaded it takes 0.1-0.2 s, which under SCHED_FIFO on the shared realtime
        # CPU held the other program's time-critical thread up (the plant's physics 150 ms
        # late as the controller started)
        if self.gc_mode == "between_deadlines":
            self._gc_was_enabled = gc.isenabled()
            gc.collect()
            gc.freeze()
            gc.disable()
            self.gc = GcBetweenDeadlines()
        if self.rt_priority > 0:
            self.fifo = _set_fifo(tid, self.rt_priority, self.notes, self.role)
        if self.cpu is not None:
            self.pinned = _set_affinity(tid, {self.cpu}, self.notes, "the time-critical thread")
            if self.pinned:
                self._moved.append(tid)
                self.side_in_force = self._side()
                for native in _other_threads(tid):
                    if _set_affinity(native, self.side_in_force, None, ""):
                        self._moved.append(native)
            if self.pinned and self.idle == "poll":
                hold = PollWhenIdle(self.cpu)
                why = hold.hold()
                if why is None:
                    self.polling = hold
                else:
                    self.notes.append(f"{self.role}: CPU {self.cpu} not kept polling when idle "
                                      f"({why}); it may halt between deadlines (run as root "
                                      f"with /sys writable, or set {self.role}.cpu_idle = "
                                      "'os' to silence this)")
                    log.warning("%s", self.notes[-1])
        if self.fifo and self.side_priority > 0:
            # the GIL has no priority inheritance: a thread of ours holding it must not be
            # preempted by an ordinary process while the time-critical one waits for it
            for t in threading.enumerate():
                if t.native_id not in (None, tid) and t.is_alive() and _fifo(
                        t.native_id, min(self.side_priority, self.rt_priority - 1)):
                    self._side_fifo.append(t.native_id)
        log.debug("%s", self.describe())
        return self

    def _side(self) -> frozenset:
        """The other threads' CPUs: the spare ones (neither program's time-critical CPU,
        when the two are apart); with none (2 CPUs given apart, or one CPU shared by both
        time-critical threads), under SCHED_FIFO this thread's own CPU: one of them holding
        the GIL then runs as soon as this thread waits for it (on the other program's CPU it
        would wait behind that program's time-critical thread: a 6 ms tick held the plant's
        frames up by as much); under normal scheduling the other CPU (on its own, a pinned
        thread at normal priority would share its core with them)."""
        if self.side_cpus:
            return self.side_cpus
        return frozenset({self.cpu}) if self.fifo else self.all_cpus - {self.cpu}

    def leave_critical(self) -> None:
        """Called by the time-critical thread when its loop has ended (a process that goes
        on, e.g. an in-process bench): normal scheduling, every thread moved back to all
        usable CPUs, the CPU's idle states back, automatic collection as it was."""
        if self.polling is not None:
            self.polling.release()
            self.polling = None
        if self.fifo:
            for native in [threading.get_native_id()] + self._side_fifo:
                try:
                    os.sched_setscheduler(native, os.SCHED_OTHER, os.sched_param(0))
                except OSError:   # the thread has ended
                    pass
            self._side_fifo.clear()
            self.fifo = False
        cpus = set(self.all_cpus)
        for native in self._moved:
            try:
                os.sched_setaffinity(native, cpus)
            except OSError:   # the thread has ended
                pass
        self._moved.clear()
        if self.gc is not None:
            g = self.gc
            log.debug("%s: %d young collections between deadlines (%d forced, longest %.0f us), "
                     "%d objects waiting", self.role, g.collections, g.forced, g.longest_s * 1e6,
                     gc.get_count()[0])
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            self.gc = None

    def spin_cap(self, spin_s: float, period_s: float) -> float:
        """The clock's busy-wait for a loop of ``period_s``: ``spin_s``, bounded under
        SCHED_FIFO to :data:`FIFO_MAX_SPIN_FRACTION` of the period (module docstring)."""
        return min(spin_s, FIFO_MAX_SPIN_FRACTION * period_s) if self.fifo else spin_s

    def describe(self) -> str:
        cpu = f"cpu {self.cpu}" if self.pinned else "not pinned"
        side = (f", other threads on {','.join(map(str, sorted(self.side_in_force)))}"
                if self.pinned and self.side_in_force else "")
        sched = f"SCHED_FIFO {self.rt_priority}" if self.fifo else "normal scheduling"
        gcm = "gc frozen, young generation between deadlines" if self.gc is not None else "gc automatic"
        idle = "" if self.polling is None else (
            ", its CPU polling when idle" + (" (an idle spinner: PM QoS has no effect without a "
                                             "cpuidle driver, or is not permitted)"
                                             if self.polling.how == "spinner" else ""))
        return f"{self.role} time-critical thread: {cpu}{idle}{side}, {sched}, {gcm}"

    def as_dict(self) -> dict:
        return {"cpu": self.cpu if self.pinned else None, "fifo_priority": self.rt_priority
                if self.fifo else 0, "gc": self.gc_mode,
                "gc_collections": self.gc.collections if self.gc is not None else None,
                "cpu_idle": "poll" if self.polling is not None else "os",
                "cpu_idle_by": self.polling.how if self.polling is not None else None,
                "notes": list(self.notes)}


def plan(role: str, cpu, rt_priority: int, gc_mode: str, *, other_cpu=None,
         cpus: list[int] | None = None, idle: str = "os") -> Plan:
    """The plan for ``role`` ("controller" or "plant") from its keys; ``other_cpu``: the
    other program's ``cpu`` setting (the side threads keep off its CPU too if that leaves
    one); ``idle``: ``cpu_idle`` ("poll" applies only to a pinned thread). ValueError for a
    CPU the process may not use or an unknown gc or idle mode."""
    if role not in ROLES:
        raise ValueError(f"role {role!r}: expected one of {', '.join(ROLES)}")
    if gc_mode not in GC_MODES:
        raise ValueError(f"{role}.gc = {gc_mode!r}: expected one of "
                         + ", ".join(repr(m) for m in GC_MODES))
    if idle not in IDLE_MODES:
        raise ValueError(f"{role}.cpu_idle = {idle!r}: expected one of "
                         + ", ".join(repr(m) for m in IDLE_MODES))
    cpus = usable_cpus() if cpus is None else cpus
    mine = critical_cpu(cpu, role, cpus)
    side: frozenset = frozenset()
    other = _other_cpu(other_cpu, role, cpus)
    if mine is not None and other != mine:   # (one shared CPU: beside it, see _side)
        side = frozenset(cpus) - {mine, other}
    return Plan(role, mine, side, int(rt_priority), gc_mode, frozenset(cpus), idle=idle)


def plan_for(role: str, own, other) -> Plan:
    """:func:`plan` from config sections: ``own`` (``cfg.controller`` or ``cfg.plant``: its
    ``cpu``, ``rt_priority``, ``gc``, ``cpu_idle``) and ``other`` (the other program's
    section)."""
    return plan(role, own.cpu, own.rt_priority, own.gc, other_cpu=other.cpu, idle=own.cpu_idle)


def _other_cpu(setting, role: str, cpus: list[int]) -> int | None:
    other = ROLES[1 - ROLES.index(role)]
    try:
        return critical_cpu(setting, other, cpus) if setting is not None else None
    except ValueError:
        return None   # the other program says so itself


def _other_threads(tid: int) -> list[int]:
    """The native ids of the process's other threads: every task of the process on Linux
    (also those Python did not start: a library's worker threads), else Python's."""
    try:
        ids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        ids = [t.native_id for t in threading.enumerate() if t.native_id is not None]
    return [t for t in ids if t != tid]


def _set_affinity(tid: int, cpus: set | frozenset, notes: list | None, what: str) -> bool:
    try:
        os.sched_setaffinity(tid, cpus)
        return True
    except (AttributeError, OSError) as exc:   # (a thread that ended meanwhile: ESRCH)
        if notes is not None:
            notes.append(f"{what} not pinned to CPU(s) {sorted(cpus)}: {_why(exc)}")
            log.warning("%s", notes[-1])
        return False


def _fifo(tid: int, priority: int) -> bool:
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError, ValueError):   # (priority 0: the critical one is at 1)
        return False


def _set_fifo(tid: int, priority: int, notes: list, role: str,
              off: str | None = None) -> bool:
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (AttributeError, OSError) as exc:
        text = (f"{role}: SCHED_FIFO {priority} not permitted ({_why(exc)}); the time-critical "
                f"thread keeps normal scheduling (run as root or with CAP_SYS_NICE, or set "
                f"{off or role + '.rt_priority = 0'} to silence this)")
        notes.append(text)
        log.warning("%s", text)
        return False


def fifo_this_thread(priority: int, role: str, off: str) -> bool:
    """SCHED_FIFO ``priority`` for the calling thread, for a process that is event-driven
    (it blocks between events and never spins: the fault proxy on the data path); one
    warning line, naming ``off`` (how to turn it off), when not permitted. 0: nothing."""
    if priority <= 0:
        return False
    return _set_fifo(threading.get_native_id(), priority, [], role, off)


def _end(pid: int) -> None:
    """SIGKILL a child of ours and reap it."""
    import signal
    try:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    except OSError:   # gone already
        pass


def _why(exc: BaseException) -> str:
    if isinstance(exc, AttributeError):
        return "not supported on this OS"
    return getattr(exc, "strerror", None) or str(exc)


__all__ = ["CPU_CHOICES", "FIFO_MAX_SPIN_FRACTION", "GC_MODES", "GcBetweenDeadlines",
           "IDLE_MODES", "Plan", "PollWhenIdle", "critical_cpu", "pm_qos_effective", "restore_leftovers", "fifo_this_thread", "plan", "plan_for", "usable_cpus"]
