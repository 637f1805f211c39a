"""The machine's own floor: how often the OS / hypervisor stops a running thread.

A bare loop reads ``time.perf_counter()`` as fast as it can and records every gap between
two consecutive readings longer than ``threshold_s`` (1 ms), with the time the gap began.
A thread that never sleeps is stalled only by the machine (a preemption, a vCPU the host
took away, an interrupt storm), so the gaps are the floor that every realtime figure of
the same minutes must be read against.

The probe spins: it takes a whole core for as long as it runs (on a 2-vCPU machine, half
the machine). :func:`start` runs it in its own process; ``python -m hil.bench.floor
SECONDS [THRESHOLD_S [CPU]]`` prints ``ready`` when its record begins, then its JSON
result (with CPU: the sleeper below).

A second probe, :func:`sleeper`, is the cyclictest of the realtime CPU: a SCHED_FIFO 99
thread pinned to that CPU wakes every ``SLEEPER_PERIOD_S`` (0.5 ms) on absolute deadlines
and records every wake more than ``threshold_s`` late. On a CPU kept polling when idle
(``cpu_idle = 'poll'``) such a thread is woken within tens of microseconds, before anything
of the session's, unless the machine itself stops the CPU; so its late wakes are the VM's
stalls of the session's own CPU at that moment, measured during the session at a cost of
~2 % of that CPU (a spinning probe would take a core, and a core elsewhere does not see
this one's stalls). A late wake of ``g`` beyond its period is recorded as a gap of ``g``: a
lower bound of the stall (which may have begun up to a period before).

The sleeper also measures how fast its CPU runs: at every wake it times one fixed unit of
work (``WORK_LOOPS`` iterations of a Python loop, ~10 us on a polling CPU) and records each
unit that took more than ``SLOW_FACTOR`` times the median of the last 1024 as
``[start, ratio]`` in ``slow``. A vCPU that keeps running but slower (a busy hyperthread
sibling or host work beside it) does not show as a late wake; on the idle 2-vCPU VM a unit
took over 2x its median 0.9 % of the time, over 5x 0.1 % (2026-12-18, polling CPU).

Times are ``time.perf_counter()`` readings; on Linux that is ``CLOCK_MONOTONIC``, the same
clock in every process, so a gap's time compares directly with another process's
``perf_counter`` readings (the soak pairs them with the controller's trips).
"""

from __future__ import annotations

import bisect
import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

from hil.errors import UserError

THRESHOLD_S = 1e-3
LEVELS_MS = (1, 2, 5, 10)
SLEEPER_PERIOD_S = 0.5e-3
SLEEPER_PRIORITY = 99
WORK_LOOPS = 300          # the sleeper's unit of work at each wake (module docstring)
SLOW_FACTOR = 2.0         # a unit slower than this many times the running median: recorded
SLOW_KEPT = 1_000_000     # at most this many slow units recorded (~9 h at 30 a second)
READY = "ready"           # the probe's first line: its record has begun (then its JSON)


def _unit(n: int = WORK_LOOPS) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def spin(seconds: float, threshold_s: float = THRESHOLD_S, stop=lambda: False,
         ready=lambda: None) -> dict:
    """Spin for ``seconds`` (or until ``stop()``, checked every 2**16 readings); the gaps
    longer than ``threshold_s`` as ``[start, length]`` in seconds, and the totals.
    ``ready()`` is called once the record has begun."""
    pc = time.perf_counter
    gaps: list[list[float]] = []
    wall0, t0 = time.time(), pc()
    ready()
    t_end = t0 + seconds
    prev = t0
    loops = 0
    while True:
        now = pc()
        if now - prev > threshold_s:
            gaps.append([prev, now - prev])
        prev = now
        loops += 1
        if not loops & 0xFFFF and (now >= t_end or stop()):
            break
    return {"t0": t0, "t1": prev, "wall_t0": wall0, "loops": loops,
            "threshold_s": threshold_s, "gaps": gaps}


def sleeper(seconds: float, cpu: int, threshold_s: float = THRESHOLD_S, stop=lambda: False,
            period_s: float = SLEEPER_PERIOD_S, priority: int = SLEEPER_PRIORITY,
            pin: bool = True, ready=lambda: None) -> dict:
    """Wake every ``period_s`` on ``cpu`` at SCHED_FIFO ``priority`` for ``seconds`` (or
    until ``stop()``); the wakes more than ``threshold_s`` late as gaps ``[deadline, late]``
    (the record of :func:`spin`, plus ``cpu`` and ``fifo``: whether SCHED_FIFO was
    permitted; without it the late wakes are the scheduler's, not the machine's), and the
    slow units of work (module docstring). ``pin`` False (tests): neither pinned nor
    SCHED_FIFO, the calling process is left as it is. ``ready()`` as for :func:`spin`."""
    import os
    fifo = False
    if pin:
        os.sched_setaffinity(0, {cpu})
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            fifo = True
        except OSError:
            pass
    pc, sleep = time.perf_counter, time.sleep
    gaps: list[list[float]] = []
    slow: list[list[float]] = []
    slow_total = 0
    recent = [0.0] * 1024
    for i in range(len(recent)):
        u = pc()
        _unit()
        recent[i] = pc() - u
    ref = sorted(recent)[len(recent) // 2]
    wall0, t0 = time.time(), pc()
    ready()
    t_end = t0 + seconds
    deadline = t0
    loops = 0
    now = t0
    while now < t_end and not ((loops & 0x3FF) == 0 and stop()):
        deadline += period_s
        wait = deadline - pc()
        if wait > 0:
            sleep(wait)
        now = pc()
        if now - deadline > threshold_s:
            gaps.append([deadline, now - deadline])
            deadline = now       # the missed wakes are not owed
        u = pc()
        _unit()
        took = pc() - u
        recent[loops & 0x3FF] = took
        if took > SLOW_FACTOR * ref:
            slow_total += 1
            if len(slow) < SLOW_KEPT:
                slow.append([u, round(took / ref, 2)])
        loops += 1
        if (loops & 0x3FF) == 0:
            ref = sorted(recent)[len(recent) // 2]
    return {"t0": t0, "t1": now, "wall_t0": wall0, "loops": loops, "threshold_s": threshold_s,
            "gaps": gaps, "probe": "sleeper", "cpu": cpu, "fifo": fifo, "period_s": period_s,
            "slow": slow, "slow_total": slow_total, "work_unit_s": ref}


def summarize(result: dict, levels_ms=LEVELS_MS) -> dict:
    """Counts of gaps over each level, the time they took, the largest, the loop rate."""
    gaps = [g for _, g in result["gaps"]]
    span = result["t1"] - result["t0"]
    out = {"covered_s": round(span, 3), "loops_per_s": round(result["loops"] / span) if span else 0,
           "over_ms": {str(ms): sum(g > ms * 1e-3 for g in gaps) for ms in levels_ms},
           "stalled_s": round(sum(gaps), 4),
           "max_ms": round(max(gaps) * 1e3, 3) if gaps else 0.0}
    per_min = 60.0 / span if span else 0.0
    out["over_ms_per_min"] = {k: round(v * per_min, 2) for k, v in out["over_ms"].items()}
    return out


def stalls_near(result: dict, t: float, before_s: float, after_s: float,
                over_s: float = 5e-3) -> list[list[float]]:
    """The gaps longer than ``over_s`` overlapping ``[t - before_s, t + after_s]``."""
    lo, hi = t - before_s, t + after_s
    return [g for g in result["gaps"] if g[1] > over_s and g[0] < hi and g[0] + g[1] > lo]


def stalled_s(sleeper: dict, lo: float, hi: float) -> float:
    """How long the sleeper saw its CPU taken within ``[lo, hi]`` (its gaps' overlap)."""
    return sum(max(0.0, min(hi, a + g) - max(lo, a)) for a, g in sleeper["gaps"]
               if a < hi and a + g > lo)


def any_between(sorted_times: list[float], lo: float, hi: float) -> bool:
    """Whether one of ``sorted_times`` lies in ``[lo, hi]``."""
    i = bisect.bisect_left(sorted_times, lo)
    return i < len(sorted_times) and sorted_times[i] <= hi


def covers(result: dict, t: float) -> bool:
    return result["t0"] <= t <= result["t1"]


@dataclass
class Probe:
    """The spin loop in its own process; :meth:`result` stops it and returns its record."""

    proc: subprocess.Popen

    def result(self, timeout_s: float = 30.0, stop: bool = True) -> dict:
        """Its record; ``stop``: end it now (else wait for its ``max_seconds``)."""
        if stop and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
            return json.loads(out)
        except KeyboardInterrupt:
            self.proc.kill()
            self.proc.wait(5)
            raise
        except (subprocess.TimeoutExpired, ValueError):
            self.proc.kill()
            self.proc.wait(5)
            raise UserError(f"the floor probe ended without a record (exit {self.proc.returncode})",
                            exit_code=1) from None


def start(max_seconds: float, threshold_s: float = THRESHOLD_S, *,
          sleeper_cpu: int | None = None) -> Probe:
    """Start the probe (it ends after ``max_seconds`` or at :meth:`Probe.result`): the spin
    loop, or with ``sleeper_cpu`` the sleeper on that CPU. Returns once its record has
    begun, so that what starts next is covered from its first moment (the process takes
    up to half a second to start on a busy machine)."""
    argv = [sys.executable, "-m", "hil.bench.floor", str(max_seconds), str(threshold_s)]
    if sleeper_cpu is not None:
        argv.append(str(sleeper_cpu))
    # its own session: a terminal's Ctrl-C goes to the soak, which stops the probe (the
    # probe's SIGINT would land in its imports, before it can ignore it, as a traceback)
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline()
    except BaseException:   # a Ctrl-C while it starts: the soak's; end the probe here
        proc.kill()
        proc.wait(5)
        raise
    if line.strip() != READY:
        proc.kill()
        proc.wait(5)
        raise UserError(f"the floor probe ({' '.join(argv[1:])}) ended before it began its "
                        f"record (exit {proc.returncode})", exit_code=1)
    return Probe(proc)


def measure(seconds: float, threshold_s: float = THRESHOLD_S) -> dict:
    """Run the probe for ``seconds`` in its own process and wait for it."""
    return start(seconds, threshold_s).result(timeout_s=seconds + 30.0, stop=False)


def _main(argv: list[str]) -> None:
    stopped: list[bool] = []
    signal.signal(signal.SIGTERM, lambda *_: stopped.append(True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # a terminal's Ctrl-C: the soak decides
    seconds = float(argv[0])
    threshold = float(argv[1]) if len(argv) > 1 else THRESHOLD_S
    def ready() -> None:
        print(READY, flush=True)
    if len(argv) > 2:
        result = sleeper(seconds, int(argv[2]), threshold, lambda: bool(stopped), ready=ready)
    else:
        result = spin(seconds, threshold, lambda: bool(stopped), ready=ready)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    _main(sys.argv[1:])
