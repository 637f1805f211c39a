"""The plant's one loop body: commands in, physics, state frames out, over one stream.

:class:`PlantLoop` is the data path of the plant whatever the pacing: it takes what the
stream decoded, hands it to the :class:`~plant_server.endpoint.PlantEndpoint` (which owns
every command rule, on simulated time), steps the physics and writes the state frames. The
pacing is a policy object that decides when: :class:`Lockstep` steps one control period per
command received, :class:`Realtime` steps physics substeps at absolute deadlines of the
clock it is given (a state frame every ``1 / plant.state_rate_hz``, deadlines skipped after
a stall). Both take the clock as an argument: ``RealClock`` in the server,
``SimClock`` in the tests, which then run without sleeping.

What the loop needs from its stream (``server._RealtimeStream`` over TCP, a fake in tests):
``receive(max_frames)`` -> ``[(CommandFrame | None, problem | None)]``, ``send(data)`` ->
bool (realtime: latest value, False = dropped), ``send_all(data, timeout_s)`` and
``wait(timeout_s, spin_s)`` (lockstep), and the attributes ``lost``, ``closed``,
``closing`` and ``conn.peer``. What it needs from its shell (the server), called from the
data-path thread: ``close_stream(rt, reason)`` and ``stream_lost(rt)`` (the connection is
closed by the thread that owns it), ``diverged(why)`` (the simulation cannot go on) and
``ended(why)`` (the plant source has nothing more: a recording played to its end).

The plant's pacing classes live here, not in ``hil_timing/pacing.py`` with the controller's:
they pace a stream of physics substeps with a state frame every few of them and carry the
lockstep step-timeout diagnosis, which the controller's policies have no use for.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from protocol import CommandFrame, StateFrame, encode

from plant_server.core import PlantDiverged, PlantEnded
from plant_server.endpoint import ControllerRanAhead, PlantEndpoint

log = logging.getLogger("plant")

IDLE_SPIN_S = 30e-6  # realtime, no controller connected: sleep to this before a substep
# lockstep: busy-poll this long for the next command before blocking (0: block at once).
# On the quiet 2-vCPU VM spinning ran 2-3x faster (5,880 / 4,409 against 1,935 / 1,920 raw
# steps/s); with other work on the cores blocking wins (1,650 against 1,075): see
# docs/architecture.md, lockstep
LOCKSTEP_SPIN_S = 0.001
STALL_SUBSTEPS = 10     # realtime: this far behind the clock (in substeps), skip deadlines
CATCH_UP_FRAMES = 200   # realtime: at most this many frame periods of catch-up substeps
# per physics substep / lockstep wait: decode at most this many frames (a flooding client
# cannot stall the data path; the rest waits in the socket)
RT_MAX_FRAMES = 64
LOCKSTEP_MAX_FRAMES = 8
# realtime: a deadline released later than this is logged with its time
# (PlantStats.late_events), for hil bench soak to pair with its probe of the CPU (on demand
# a frame's deadline, with the 5 kHz pacing any substep's)
LATE_EVENT_S = 0.002


class Realtime:
    """Pacing: physics substeps of ``h_s`` at the clock's absolute deadlines ``t0 + k h``;
    every ``per_frame``-th substep publishes a state frame. More than
    ``STALL_SUBSTEPS`` behind (a VM stall), whole frame periods of deadlines are skipped
    (counted as overruns) and caught up in simulated time, the drive rules applied at every
    substep. The clock busy-waits ``spin_s`` only while a controller is connected. With
    ``gc`` (``hil_timing.realtime.GcBetweenDeadlines``, automatic collection off) the young
    generation is collected before the sleep to a deadline when the slack allows."""

    def __init__(self, clock, h_s: float, per_frame: int, spin_s: float = 0.0,
                 idle_spin_s: float = IDLE_SPIN_S, gc=None) -> None:
        self.clock = clock
        self.h_s = h_s
        self.per_frame = per_frame
        self.spin_s = spin_s
        self.idle_spin_s = min(spin_s, idle_spin_s)
        self.gc = gc

    def run(self, body: "PlantLoop", stop) -> None:
        """Until ``stop()`` or the simulation fails."""
        clock, h, per_frame = self.clock, self.h_s, self.per_frame
        t0 = clock.now()
        k = 0
        lat = body.stats.physics_lateness
        gc = self.gc
        while not stop():
            deadline = t0 + k * h
            if gc is not None:
                gc.maybe_collect(deadline - clock.now())
            clock.spin_s = self.spin_s if body.stream is not None else self.idle_spin_s
            now = clock.sleep_until(deadline)
            lat.add(now - deadline)
            if now - deadline > LATE_EVENT_S:   # any substep: a stall may end on any
                body.late(deadline, now - deadline)
            index = None
            if k % per_frame == 0:
                passed = _sample_now(body, now - deadline, h, per_frame)
                if passed is None:
                    return
                k += passed
                deadline += passed * h
                index = k // per_frame
            if not body.realtime_substep(h, index, deadline):
                return
            k += 1
            skipped = _skip_stall(body, clock.now() - (t0 + k * h), h, per_frame)
            if skipped is None:
                return
            k += skipped


class OnDemand:
    """Pacing: the physics integrated on demand, on the same substep grid as
    :class:`Realtime` (substep ``k`` due at ``t0 + k h``, a state frame after every
    ``per_frame``-th): the thread sleeps until a command arrives or the substeps before the
    next frame are due.

    * a command arrives (the stream's ``wait`` says so): the substeps already due (deadline
      before now) are integrated with the command held so far, then the command is taken; it
      applies from the next substep, as :class:`Realtime` applies it at the first substep
      after its arrival;
    * the last substep before a frame is due: the substeps up to it are integrated (the
      commands that came with it taken first), then the clock busy-waits to the frame's
      deadline (at most one substep: ``spin_s`` <= ``h_s``), where the frame's substep
      is integrated and the frame sent, as soon after its deadline as :class:`Realtime`
      sends it. These frame-rate wake-ups are also the timer that applies the drive rules
      when no command comes: the watchdog, applied at each substep in simulated time, fires
      at its substep at most one frame period late in wall-clock time.

    So the thread wakes about twice per control period (the frame, the command) instead of
    at every substep, and sleeps in between. Stalls as :class:`Realtime`: more than
    ``STALL_SUBSTEPS`` behind after a frame, whole frame periods are skipped (counted as
    ``physics_overruns``) and caught up in simulated time. ``physics_lateness`` is the
    lateness of each frame deadline's release (one sample per frame, not per substep)."""

    def __init__(self, clock, h_s: float, per_frame: int, spin_s: float = 0.0,
                 idle_spin_s: float = IDLE_SPIN_S, gc=None) -> None:
        self.clock = clock
        self.h_s = h_s
        self.per_frame = per_frame
        self.spin_s = min(spin_s, h_s)
        self.idle_spin_s = min(self.spin_s, idle_spin_s)
        self.gc = gc
        self.wakes = 0          # command wake-ups

    def run(self, body: "PlantLoop", stop) -> None:
        """Until ``stop()`` or the simulation fails."""
        clock, h, per_frame = self.clock, self.h_s, self.per_frame
        t0 = clock.now()
        k = 0                   # the next substep to integrate
        lat = body.stats.physics_lateness
        gc = self.gc
        while not stop():
            kf = -(-k // per_frame) * per_frame      # the next frame's substep
            frame = k == kf                          # else: the substeps before it first
            target = t0 + (kf if frame else kf - 1) * h
            rt = body.stream
            spin = (self.spin_s if rt is not None else self.idle_spin_s) if frame else 0.0
            if gc is not None:
                gc.maybe_collect(target - clock.now() - spin)
            wait_s = target - clock.now() - spin
            if rt is not None and wait_s > 0 and _readable(rt, wait_s):
                self.wakes += 1
                # the substeps due before now, with the command held so far; then the command
                due = min(kf, int(math.ceil((clock.now() - t0) / h)))
                if due > k:
                    if not body.substeps(h, due - k):
                        return
                    k = due
                body.serve()
                continue
            clock.spin_s = spin
            now = clock.sleep_until(target)
            if not frame:
                # substeps k .. kf - 1: the last one's deadline is now, the others' are past
                if kf - 1 > k and not body.substeps(h, kf - 1 - k):
                    return
                if not body.realtime_substep(h, None, target):
                    return
                k = kf
                continue
            lat.add(now - target)
            if now - target > LATE_EVENT_S:
                body.late(target, now - target)
            passed = _sample_now(body, now - target, h, per_frame)
            if passed is None:
                return
            kf += passed
            if not body.realtime_substep(h, kf // per_frame, target + passed * h):
                return
            k = kf + 1
            skipped = _skip_stall(body, clock.now() - (t0 + k * h), h, per_frame)
            if skipped is None:
                return
            k += skipped


def _skip_stall(body: "PlantLoop", behind_s: float, h: float, per_frame: int) -> int | None:
    """``behind_s`` behind the next substep's deadline: more than ``STALL_SUBSTEPS`` (a VM
    stall) skips whole frame periods of deadlines, so that state frames stay on the
    1/state_rate grid, counted as overruns and caught up in simulated time. The substeps
    skipped (0: not behind), None if the plant failed."""
    if behind_s <= STALL_SUBSTEPS * h:
        return 0
    return _skip(body, -(-int(behind_s / h) // per_frame) * per_frame, h, per_frame)


def _sample_now(body: "PlantLoop", late_s: float, h: float, per_frame: int) -> int | None:
    """A state frame's release came ``late_s`` after its deadline (the thread was stalled):
    if whole frame periods have passed since, the commands that arrived are taken and those
    periods' substeps are integrated first (in simulated time, the drive rules at each,
    counted as ``physics_overruns``), so that the frame sent is the newest one of the
    1/state_rate grid whose deadline has passed: the arm's state less than a frame period
    before it leaves, as a sensor sampled then would report, not the state of the deadline
    the stall held up. A frame of the past sent late reads, on a wire without time stamps,
    as an arm that stood still and then jumped: the controller's next velocity estimate
    spikes (a 10 ms stall gave 8 rad/s on a wrist moving at 1.3 rad/s, and Kd times the
    difference passed its torque assertion). Returns the substeps integrated (0: less than
    a frame period late), None if the plant failed."""
    periods = int(late_s / (per_frame * h) + 1e-6)
    if periods <= 0:
        return 0
    body.serve()
    return _skip(body, periods * per_frame, h, per_frame)


def _skip(body: "PlantLoop", substeps: int, h: float, per_frame: int) -> int | None:
    """``substeps`` deadlines skipped: counted as ``physics_overruns`` and integrated in
    simulated time (at most ``CATCH_UP_FRAMES`` frame periods of them), the drive rules at
    each. Returns ``substeps``, None if the plant failed."""
    body.stats.physics_overruns += substeps
    if not body.catch_up(h, min(substeps, CATCH_UP_FRAMES * per_frame)):
        return None
    return substeps


def _readable(rt, timeout_s: float) -> bool:
    """The stream has bytes within ``timeout_s`` (False if the shell closed it meanwhile:
    its socket is closed on the loop thread, the next iteration sees ``rt.closed``)."""
    try:
        return bool(rt.wait(timeout_s, 0.0))
    except (OSError, ValueError):
        return False


class Lockstep:
    """Pacing: state k out, wait for command k, step one control period, state k + 1 out.
    No command within ``timeout_s`` of the last state frame sent (whatever trickles in
    meanwhile: a byte every 0.3 s, or framed duplicates, must not hold the slot) ends the
    stream. Waiting busy-polls ``spin_s`` first (the stream's ``wait``; 0: it blocks)."""

    def __init__(self, clock, timeout_s: float, spin_s: float = LOCKSTEP_SPIN_S) -> None:
        self.clock = clock
        self.timeout_s = timeout_s
        self.spin_s = spin_s

    def run(self, body: "PlantLoop", rt) -> None:
        clock, timeout = self.clock, self.timeout_s
        if not body.lockstep_start(rt):
            return
        deadline = clock.now() + timeout
        while body.stream is rt and rt.lost is None:
            if not rt.wait(max(0.0, deadline - clock.now()), self.spin_s) or \
                    clock.now() >= deadline:
                if body.stream is rt:
                    body.close(rt, f"{body.endpoint.step_timeout_reason(timeout)}; closing the "
                                   "connection, the plant keeps its state")
                return
            stepped = body.lockstep_poll(rt)
            if stepped is None:
                return
            if stepped:
                deadline = clock.now() + timeout
        body.lockstep_lost(rt)


class PlantLoop:
    """The plant's data path over the current stream, under ``lock`` (shared with the
    shell's thread, which installs and removes streams)."""

    def __init__(self, endpoint: PlantEndpoint, stats, shell, *, clock, recorder=None,
                 lock: threading.RLock | None = None, send_timeout_s: float = 1.0) -> None:
        self.endpoint = endpoint
        self.plant = endpoint.plant
        self.wire = endpoint.wire
        self.stats = stats
        self.shell = shell
        self.clock = clock
        self.recorder = recorder
        self.lock = lock or threading.RLock()
        self.stream = None            # the stream served now (single assignments only)
        self.stopped: str | None = None   # why the data path stopped (plant failed or ended)
        self.send_timeout_s = send_timeout_s   # lockstep: how long a state frame may wait

    # ------------------------------------------------------------------ shared
    def close(self, rt, reason: str) -> None:
        """Data-path thread: log ``reason``, have the shell close the stream (once)."""
        if rt.closing:
            return
        rt.closing = True
        log.warning(reason)
        self.shell.close_stream(rt, reason)

    def _lost(self, rt) -> None:
        # a new controller's stream may already be installed (the shell sets it without
        # the lock): clear only our own
        if self.stream is rt:
            self.stream = None
        self.shell.stream_lost(rt)

    def _diverged(self, exc: PlantDiverged | PlantEnded) -> None:
        self.stopped = str(exc)
        if isinstance(exc, PlantEnded):
            self.shell.ended(str(exc))
        else:
            self.shell.diverged(str(exc))

    def _count_command(self, frame: CommandFrame | None) -> None:
        self.stats.commands += 1
        if frame is not None and self.recorder is not None:
            self.recorder.wire_frame("upstream", frame, self.plant.t_s, tick=self.endpoint.seq - 1)

    def _rejected(self, problem: str | None) -> None:
        if problem is None:
            return
        self.stats.rejected_commands = self.endpoint.commands_rejected   # the endpoint counts
        if self.stats.rejected_commands <= 3 or self.stats.rejected_commands % 1000 == 0:
            log.warning("%s (%d rejected so far)", problem, self.stats.rejected_commands)
        self.event("command_rejected", problem)

    def _seq_stats(self) -> None:
        self.stats.commands_duplicated = self.endpoint.commands_duplicated
        self.stats.commands_missing = self.endpoint.commands_missing

    def late(self, deadline: float, late_s: float) -> None:
        """Realtime: a deadline released ``late_s`` late (over ``LATE_EVENT_S``)."""
        self.stats.late_events.append((round(deadline, 6), round(late_s * 1e3, 3)))

    def event(self, kind: str, text: str) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, text, self.plant.t_s)

    # ------------------------------------------------------------------ lockstep
    def lockstep_start(self, rt) -> bool:
        """The current state, first (False: the stream is no longer ours)."""
        with self.lock:
            if self.stream is not rt or rt.closed:
                return False
            self._send(rt, self.endpoint.state_frame(self.plant.state), self.plant.state)
        return True

    def lockstep_poll(self, rt) -> bool | None:
        """Bytes arrived: step the one command among them. True if stepped, False if there
        was no whole command yet, None if the stream ends (ran ahead, plant failed)."""
        with self.lock:
            if self.stream is not rt or rt.closed:
                return None
            items = rt.receive(LOCKSTEP_MAX_FRAMES)
            try:
                item = self.endpoint.one_command(items)
            except ControllerRanAhead as exc:
                self.stats.commands += len(items)
                self.close(rt, f"{exc}; closing the connection, the plant keeps its state")
                return None
            if item is None:
                return None if self.stopped is not None else False
            if not self._lockstep_command(rt, *item):
                return None
            return None if self.stopped is not None else True

    def lockstep_lost(self, rt) -> None:
        if rt.lost is not None and self.stream is rt:
            self._lost(rt)

    def _lockstep_command(self, rt, frame: CommandFrame | None, problem: str | None) -> bool:
        """Under the lock: step one period, answer with the state. False if the connection
        is to end (the controller ran ahead, or the plant failed).

        The command is recorded after the answer left (with the time and tick it arrived
        at): in lockstep the controller waits for that answer, and the record packed before
        the step lengthened every step (docs/benchmarks.md, "Records made after the
        reply"). The ``finally`` records it exactly once on every path out, as before."""
        self.stats.commands += 1
        arrived = (self.plant.t_s, self.endpoint.seq - 1, time.time())
        try:
            try:
                state_frame, problem = self.endpoint.lockstep(frame, problem, deduplicated=True)
            except (PlantDiverged, PlantEnded) as exc:
                self._diverged(exc)
                return False
            self._seq_stats()
            self.stats.steps += 1
            # a command already here, before the state it should answer was sent, is one ahead
            early = self.endpoint.early(rt.receive(LOCKSTEP_MAX_FRAMES))
            if early:
                self.stats.commands += early
                self.close(rt, f"{self.endpoint.early_reason()}; closing the connection, the "
                               "plant keeps its state")
                return False
            self._send(rt, state_frame, self.plant.state)
        finally:
            if frame is not None and self.recorder is not None:
                t_s, tick, wall = arrived
                self.recorder.wire_frame("upstream", frame, t_s, tick=tick, wall_s=wall)
        self._rejected(problem)
        return True

    def _send(self, rt, frame: StateFrame, state=None) -> None:
        """Lockstep: one state frame (every frame must arrive: waits, bounded, for room)."""
        data = encode(frame, self.wire)
        rt.send_all(data, self.send_timeout_s)
        self.stats.state_frames_sent += 1
        if self.recorder is not None:
            self.recorder.wire_frame("downstream", frame, frame.sim_time_s, data, frame.seq)
            if state is not None:
                self.recorder.plant_state(frame.seq, state)

    # ------------------------------------------------------------------ realtime
    def realtime_substep(self, h_s: float, frame_index: int | None, deadline: float) -> bool:
        """One physics substep at ``deadline``: the commands that arrived, the drive rules,
        the physics; with ``frame_index`` a state frame too. False if the plant failed."""
        rt = self.stream
        with self.lock:
            if rt is not None and not rt.closed:
                rt = self._serve_realtime(rt)
            try:
                state = self.endpoint.substep(h_s)
            except (PlantDiverged, PlantEnded) as exc:
                self._diverged(exc)
                return False
            if frame_index is not None and rt is not None and self.stream is rt:
                self._send_rt(rt, state, deadline)
        self.stats.steps += 1
        if frame_index is not None and self.recorder is not None:
            self.recorder.plant_state(frame_index, state)
        return True

    def substeps(self, h_s: float, n: int) -> bool:
        """On demand: ``n`` substeps due already, the drive rules at every one, no commands
        taken (they arrived after these substeps' deadlines) and no frame. False if the
        plant failed."""
        if not self.catch_up(h_s, n):
            return False
        self.stats.steps += n
        return True

    def serve(self) -> None:
        """On demand: take the commands that arrived (they apply from the next substep)."""
        rt = self.stream
        with self.lock:
            if rt is not None and not rt.closed:
                self._serve_realtime(rt)

    def catch_up(self, h_s: float, substeps: int) -> bool:
        """After a stall: ``substeps`` in simulated time, the drive rules at every one."""
        for _ in range(substeps):
            with self.lock:
                try:
                    self.endpoint.substep(h_s)
                except (PlantDiverged, PlantEnded) as exc:
                    self._diverged(exc)
                    return False
        return True

    def _serve_realtime(self, rt):
        """Under the lock: take the commands that arrived, end a stream that was lost or
        stayed idle. Returns the stream if it is still served."""
        endpoint = self.endpoint
        for frame, problem in rt.receive(RT_MAX_FRAMES):
            self._count_command(frame)
            problem = endpoint.receive(frame, problem, self.plant.t_s)
            self._seq_stats()
            self._rejected(problem)
        if rt.lost is not None:
            self._lost(rt)
            return None
        if not rt.closing:
            reason = endpoint.idle(self.plant.t_s, rt.conn.peer)
            if reason is not None:
                self.close(rt, reason)
        return rt

    def _send_rt(self, rt, state, deadline: float) -> None:
        """One state frame, straight onto the socket (dropped if the client is behind)."""
        frame = self.endpoint.state_frame(state)
        data = encode(frame, self.wire)
        if not rt.send(data):
            self.stats.state_frames_dropped += 1
            return
        self.stats.send_lateness.add(self.clock.now() - deadline)
        self.stats.state_frames_sent += 1
        if self.recorder is not None:
            self.recorder.wire_frame("downstream", frame, frame.sim_time_s, data, frame.seq)
