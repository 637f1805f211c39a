"""The writer both programs use: a control thread appends rows, a writer thread turns them
into rerun batches (layout: :mod:`hil_recording.layout`). rerun is imported lazily."""

from __future__ import annotations

import collections
import errno as errno_mod
import json
import logging
import math
import os
import sys
import tempfile
import threading
import time
import uuid
from array import array
from pathlib import Path
from typing import Any

import numpy as np

from hil_timing.clock import set_switch_interval

from hil_recording.layout import (APP_ID, ARM_JOINTS, ARM_SKELETON, CONTROLLER,
                                   CONTROLLER_ATTRS, CONTROLLER_BLOCKS, CONTROLLER_SIGNALS,
                                   CONTROLLER_STATE, CONTROLLER_TICK, PLANT, PLANT_ATTRS,
                                   PLANT_BLOCKS, PLANT_DRIVE_STATE, PLANT_STATE, PROXY,
                                   SIM_TIME, TICK, TICK_BLOCKS, WALL_TIME, WIRE_ENTITIES,
                                   blueprint, events_entity, part_path, recording_id_for,
                                   session_entity)

log = logging.getLogger("record")

# ---------------------------------------------------------------- errors
class RecordError(ValueError):
    """A recording cannot be opened or read; the message says which file and why."""


WRITE_ERRORS = (OSError, RuntimeError)   # rerun reports a dead file writer as RuntimeError
# rerun 0.41 waits forever on a file writer that died (disk full): every flush is bounded
# (a healthy one takes milliseconds, ~150 ms on a loaded 2-vCPU machine), a stream whose
# writer died is never disconnected (that waits forever too), and the blueprint is sent
# as a message, not through set_sinks(default_blueprint=...) (which waits forever as well)
FLUSH_TIMEOUT_S = 5.0
MERGE_SPARE_BYTES = 256 * 1024   # headroom a merge wants beyond the parts' own size


def describe_write_error(exc: BaseException, path: Path | None) -> tuple[str, str]:
    """(what went wrong, what to do) for a failed write of ``path``: the errno text when the
    error carries one; for rerun's ``RuntimeError`` (its file-writer thread died and logged
    the cause itself) the errno of a probe write next to ``path``."""
    err = exc if isinstance(exc, OSError) and exc.errno else None
    if err is None and path is not None:
        err = _probe_write(path.parent)
    if err is None:
        return (f"rerun's file writer stopped ({exc}; rerun's own log line names the cause)",
                "check the disk and the path, or record elsewhere (--record PATH)")
    code = errno_mod.errorcode.get(err.errno, str(err.errno))
    what = f"{os.strerror(err.errno)} ({code})"
    where = path.parent if path is not None else "the disk"
    if err.errno in (errno_mod.ENOSPC, errno_mod.EDQUOT):
        todo = f"free space on the disk holding {where}, or record to another disk (--record PATH)"
    elif err.errno in (errno_mod.EACCES, errno_mod.EPERM, errno_mod.EROFS):
        todo = f"make {where} writable, or record elsewhere (--record PATH)"
    else:
        todo = f"check the disk holding {where} (dmesg), or record elsewhere (--record PATH)"
    return what, todo


def _probe_write(directory: Path) -> OSError | None:
    """Write (and delete) 64 kB next to the recording: the OSError the disk gives, if any."""
    try:
        with tempfile.TemporaryFile(dir=directory) as f:
            f.write(bytes(65536))
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        return exc
    return None


# ---------------------------------------------------------------- static info
def versions() -> dict:
    import importlib.metadata as md

    out = {"python": sys.version.split()[0]}
    for dist in ("hil-workbench", "numpy", "pin", "rerun-sdk", "pyarrow"):
        try:
            out[dist] = md.version(dist)
        except md.PackageNotFoundError:
            out[dist] = "not installed"
    return out


# ---------------------------------------------------------------- the writer
K_TICK, K_PLANT, K_WIRE, K_EVENT = 0, 1, 2, 3
MAX_QUEUE_ROWS = 500_000       # beyond this backlog the control thread drops telemetry
MAX_BATCH_TELEMETRY = 4000     # a flush with more telemetry rows than this is decimated


class RecordWriter:
    """One process's part of the session: a rerun stream, a queue and a writer thread.

    Subclasses (:class:`PlantRecorder`, :class:`ControllerRecorder`) add the hooks the
    programs call; :meth:`event` is common (the fault proxy uses :class:`EventRecorder`).
    The hooks only append tuples to ``self._q``; everything rerun does happens in the
    writer thread, every ``flush_interval_s``, followed by a flush of the file.
    """

    role = PROXY

    def __init__(self, *, path: str | Path | None, recording_id: str, n: int,
                 flush_interval_s: float = 0.05, viewer_url: str | None = None,
                 config_text: str = "", info: dict | None = None, urdf: str | None = None,
                 wire: str = "raw", period_s: float = 0.001) -> None:
        import rerun as rr

        self.rr = rr
        self.n = n
        self.path = Path(path) if path else None
        self.recording_id = recording_id
        self.flush_interval_s = flush_interval_s
        self.viewer_url = viewer_url
        self.wire = wire
        self.period_s = period_s
        self._q: collections.deque = collections.deque()
        self._rows: dict[str, int] = {}    # entity -> rows written so far (the "row" column)
        self.events_written = 0
        self.telemetry_dropped = 0         # decimated by the writer (it fell behind)
        self.telemetry_overflow = 0        # dropped by the control thread (queue full)
        self._reported_drops = 0
        self._stop = threading.Event()
        self._closed = False
        self.error: str | None = None      # why the recording stopped early (None: it did not)
        self._written = (None, None)       # (tick, t_s) of the last sample known to be flushed
        self.started_wall = time.time()
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        try:
            sinks = []
            if self.path is not None:
                check_record_path(self.path)   # a missing directory is refused, not created
                sinks.append(rr.FileSink(str(self.path)))
            if viewer_url:
                sinks.append(rr.GrpcSink(viewer_url))
            self.rec.set_sinks(*sinks)
            self._log_static(config_text, info, urdf)
        except WRITE_ERRORS as exc:   # (rerun raises from a log call when its writer died)
            self._fail("opening the part" if not sinks else "writing the session header", exc)
        # the control thread must not wait 5 ms (CPython's default) for the GIL when it
        # wakes up while the writer holds it: the programs' switch interval (100 us) applies
        set_switch_interval()
        self._thread = threading.Thread(target=self._run, name=f"record-{self.role}", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ static
    def _log_static(self, config_text: str, info: dict | None, urdf: str | None) -> None:
        rr, rec = self.rr, self.rec
        rec.send_blueprint(blueprint(self.n), make_active=False, make_default=True)
        rec.log(session_entity(self.role, "config"),
                rr.TextDocument(config_text, media_type="text/plain"), static=True)
        meta = {"role": self.role, "pid": os.getpid(), "argv": sys.argv, "n": self.n,
                "wire": self.wire, "period_s": self.period_s, "recording_id": self.recording_id,
                "started_wall_s": self.started_wall, "versions": versions(), **(info or {})}
        rec.log(session_entity(self.role, "info"), rr.AnyValues(json=json.dumps(meta)),
                static=True)
        if urdf:
            rec.log(session_entity(self.role, "robot_urdf"),
                    rr.TextDocument(urdf, media_type="text/plain"), static=True)
        for entity, blocks in self._packed():
            rec.log(entity, rr.SeriesLines(names=[name for b in blocks
                                                  for name in b.series_names(self.n)]),
                    static=True)
        self._flush_file("writing the session header", samples=False)

    def _packed(self) -> tuple:
        """(entity, blocks) of this role's packed Scalars entities."""
        return ()

    # ------------------------------------------------------------------ hooks
    def event(self, kind: str, text: str, t_s: float | None = None, *, tick: int | None = None,
              data: Any = None, level: str = "INFO") -> None:
        """An event (never dropped): ``kind`` (a short word), human text, optional JSON data."""
        self._q.append((K_EVENT, kind, text, tick, t_s, -1, time.time(), data, level))

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        """Batches on absolute deadlines, so that the age of unwritten rows stays below one
        interval plus one batch's writing time, however long a batch takes."""
        interval = self.flush_interval_s
        next_t = time.monotonic() + interval
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            self._flush_once(final=False)
            next_t = max(next_t + interval, time.monotonic())

    def _flush_once(self, final: bool) -> None:
        if self.error is not None:
            return
        try:
            q = self._q
            items = [q.popleft() for _ in range(len(q))]
            if items or final:
                self._write(items, final)
            self._report_drops()
        except Exception:  # a recording bug must never take the program down
            log.exception("recording: writing a batch failed")
        self._flush_file("flushing a batch")

    def _flush_file(self, what: str, samples: bool = True) -> bool:
        """Flush rerun's sinks; a write error stops the recording (:meth:`_fail`). After a
        good flush the latest sample handed to rerun is in the file (``samples``: any was)."""
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except WRITE_ERRORS as exc:
            self._fail(what, exc)
            return False
        if samples:
            self._written = (self._last_tick(), self._last_t())
        return True

    def _fail(self, what: str, exc: BaseException) -> None:
        """Stop the recording after a write error, with one log line; the program goes on.
        The hooks keep working (into a queue that keeps nothing); :meth:`status` says where
        the part ends and why."""
        if self.error is not None:
            return
        cause, todo = describe_write_error(exc, self.path)
        where = str(self.path) if self.path is not None else f"viewer {self.viewer_url}"
        self.error = f"{what} to {where} failed: {cause}"
        self._q = collections.deque(maxlen=0)
        self._stop.set()
        # rerun's atexit hook waits for every sink to drain, and a file writer that died
        # (disk full) never does: the program hung at exit in rerun_shutdown (seen in the
        # suite). Whatever this part holds is on disk already; let the program exit.
        self.rr.unregister_shutdown()
        t = self._written[1]
        log.error("recording stopped: %s; the session goes on without it (the part holds it up "
                  "to %s); %s", self.error,
                  f"t = {t:.3f} s simulated" if t is not None else "its start", todo)

    def status(self) -> dict:
        """Where this part stands, for the program's report: ``ok`` (no write error),
        ``path``, ``stopped_at_s`` / ``stopped_at_tick`` (the simulated time and tick of the
        last sample known to be in the file: the end after a clean close, the last good
        flush after an error; None if none), ``error`` (what failed, the path, the errno
        text; None if ok) and ``closed``."""
        tick, t = self._written
        return {"ok": self.error is None, "path": str(self.path) if self.path else None,
                "stopped_at_s": None if t is None else round(t, 6), "stopped_at_tick": tick,
                "error": self.error,
                "closed": self._closed}

    def _write(self, items: list, final: bool) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _report_drops(self) -> None:
        total = self.telemetry_dropped + self.telemetry_overflow
        if total != self._reported_drops:
            self._reported_drops = total
            self._send_events([(K_EVENT, "drops", f"telemetry decimated: {total} row(s) dropped so "
                                "far (the recorder fell behind; wire frames, duties and events "
                                "are complete)", self._last_tick(), self._last_t(), -1,
                                time.time(), {"dropped": self.telemetry_dropped,
                                              "overflow": self.telemetry_overflow}, "WARN")])

    def _last_tick(self) -> int:
        return 0

    def _last_t(self) -> float:
        return 0.0

    # ------------------------------------------------------------------ batches
    def _idx(self, ticks, sim_s, wall_s) -> list:
        rr = self.rr
        return [rr.TimeColumn(TICK, sequence=np.asarray(ticks, dtype=np.int64)),
                rr.TimeColumn(SIM_TIME, duration=np.asarray(sim_s, dtype=np.float64)),
                rr.TimeColumn(WALL_TIME, timestamp=np.asarray(wall_s, dtype=np.float64))]

    def _row_numbers(self, entity: str, count: int) -> np.ndarray:
        start = self._rows.get(entity, 0)
        self._rows[entity] = start + count
        return np.arange(start, start + count, dtype=np.int64)

    def _scalars(self, entity: str, idx: list, values: np.ndarray) -> None:
        self.rec.send_columns(entity, indexes=idx, columns=self.rr.Scalars.columns(scalars=values))
        time.sleep(0)  # let a waiting control thread have the GIL between batches

    def _send_wire(self, entity: str, ticks, sim_s, wall_s, frames: list, datas: list) -> None:
        """Frames byte-exact: the bytes sent, or the received frame re-encoded (the codec is
        a bijection on what the decoder accepts, so these are the bytes that arrived)."""
        import pyarrow as pa

        raw = _encoded(frames, datas, self.wire)
        self.rec.send_columns(entity, indexes=self._idx(ticks, sim_s, wall_s),
                              columns=self.rr.AnyValues.columns(
                                  frame=pa.array(raw, type=pa.binary()),
                                  row=self._row_numbers(entity, len(raw))))
        time.sleep(0)

    def _send_events(self, rows: list) -> None:
        """Event rows ``(K_EVENT, kind, text, tick, t_s, at, wall, data, level)``."""
        if not rows:
            return
        rr = self.rr
        entity = events_entity(self.role)
        self.rec.send_columns(entity, indexes=self._idx([r[3] for r in rows], [r[4] for r in rows],
                                                        [r[6] for r in rows]), columns=[
            *rr.TextLog.columns(text=[r[2] for r in rows], level=[r[8] for r in rows]),
            *rr.AnyValues.columns(kind=[r[1] for r in rows],
                                  json=[json.dumps(r[7], default=_json_default)
                                        if r[7] is not None else "" for r in rows],
                                  at=np.array([r[5] for r in rows], dtype=np.int64),
                                  row=self._row_numbers(entity, len(rows)))])
        self.events_written += len(rows)

    def _state_changes(self, entity: str, last: Any, ticks, sim_s, wall_s, states: list) -> Any:
        """StateChange rows where ``states`` changes (compared with ``last``); new last."""
        keep = []
        for i, st in enumerate(states):
            if st != last:
                keep.append(i)
                last = st
        if keep:
            ticks, sim_s, wall_s = (np.asarray(a)[keep] for a in (ticks, sim_s, wall_s))
            self.rec.send_columns(entity, indexes=self._idx(ticks, sim_s, wall_s),
                                  columns=self.rr.StateChange.columns(
                                      state=[states[i] for i in keep]))
        return last

    def _decimate(self, count: int) -> int:
        """Keep every m-th telemetry row of a batch of ``count`` (1 = all); count the rest."""
        if count <= MAX_BATCH_TELEMETRY:
            return 1
        m = int(math.ceil(count / (MAX_BATCH_TELEMETRY / 4)))
        self.telemetry_dropped += count - len(range(0, count, m))
        return m

    # ------------------------------------------------------------------ close
    def close(self, end: dict | None = None) -> None:
        """Write what is queued, the end marker (``end``: the program's final report), and
        close the file (with its footer). A part without the end marker was cut short.
        Never raises: a write error stops the recording (:meth:`status` says where)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=10.0)
        self._flush_once(final=True)
        if self.error is not None:
            return
        summary = {"role": self.role, "ended_wall_s": time.time(), "last_tick": self._last_tick(),
                   "last_t_s": self._last_t(), "events": self.events_written,
                   "telemetry_dropped": self.telemetry_dropped,
                   "telemetry_overflow": self.telemetry_overflow, **(end or {})}
        try:
            self.rec.log(session_entity(self.role, "end"),
                         self.rr.AnyValues(json=json.dumps(summary, default=_json_default)),
                         static=True)
        except Exception:  # pragma: no cover - a bug in the summary must not lose the file
            log.exception("recording: writing the end marker failed")
        if self._flush_file("writing the end marker"):
            try:
                self.rec.disconnect()   # the footer
            except WRITE_ERRORS as exc:
                self._fail("closing the file", exc)


def _encoded(frames: list, datas: list, wire: str) -> list[bytes]:
    """The wire bytes of each frame: ``datas[i]`` when the program kept them, else the codec's
    encoding (raw wire: one float32 conversion for the whole batch, by the codec's own
    function; the same bytes as ``encode`` frame by frame)."""
    from protocol.codec import _to_f32, encode
    from protocol.frames import StateFrame

    out = list(datas)
    todo = [i for i, d in enumerate(out) if d is None]
    if not todo:
        return out
    if wire != "raw":
        for i in todo:
            out[i] = encode(frames[i], wire)
        return out
    first = frames[todo[0]]
    if all(type(frames[i]) is type(first) for i in todo):
        if isinstance(first, StateFrame):
            values = np.hstack((np.stack([frames[i].q_rad for i in todo]),
                                np.stack([frames[i].tau_nm for i in todo])))
        else:
            values = np.stack([frames[i].duty for i in todo])
        blob = _to_f32(values, "recorded frame")
        size = values.shape[1] * 4
        for j, i in enumerate(todo):
            out[i] = blob[j * size:(j + 1) * size]
        return out
    for i in todo:  # pragma: no cover - one entity holds one frame kind
        out[i] = encode(frames[i], wire)
    return out


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    return str(obj)


class EventRecorder(RecordWriter):
    """A part with events only (the fault proxy: ``event("fault", text, data={...})``)."""

    role = PROXY

    def _write(self, items: list, final: bool) -> None:
        self._send_events([r[:3] + (r[3] or 0, r[4] or 0.0) + r[5:] for r in items
                           if r[0] == K_EVENT])


# ---------------------------------------------------------------- plant
class PlantRecorder(RecordWriter):
    """The plant's part: the true state per state sample, its wire frames, its events.

    ``kinematics(q) -> (n + 1, 4, 4)`` (a true model's ``fkine_all``, used only by the
    writer thread) feeds the 3D view at ``arm_rate_hz`` of simulated time.
    """

    role = PLANT

    def __init__(self, *, kinematics=None, arm_rate_hz: float = 50.0, **kw: Any) -> None:
        self.kinematics = kinematics
        self.arm_period_s = 1.0 / arm_rate_hz
        self._next_arm_t = -math.inf
        self._drive_state = None
        self.tick_now = 0          # the latest sample's tick and time (events are stamped
        self.t_now = 0.0           # with them when they happen)
        self._tick = 0
        self._t = 0.0
        super().__init__(**kw)

    def _packed(self) -> tuple:
        return ((PLANT_STATE, PLANT_BLOCKS),)

    def _last_tick(self) -> int:
        return self._tick

    def _last_t(self) -> float:
        return self._t

    # hooks (loop thread or physics thread) -----------------------------------------
    def plant_state(self, tick: int, state: Any) -> None:
        """A state sample (``PlantState`` is immutable: the object itself is queued)."""
        self.tick_now, self.t_now = tick, state.t_s
        q = self._q
        if len(q) < MAX_QUEUE_ROWS:
            q.append((K_PLANT, tick, state, time.time()))
        else:
            self.telemetry_overflow += 1

    def wire_frame(self, direction: str, frame: Any, t_s: float, data: bytes | None = None,
                   tick: int | None = None) -> None:
        """A frame the plant sent (downstream, with its bytes) or decoded (upstream)."""
        self._q.append((K_WIRE, direction, self.tick_now if tick is None else tick, t_s,
                        time.time(), frame, data))

    def event(self, kind: str, text: str, t_s: float | None = None, *, tick: int | None = None,
              data: Any = None, level: str = "INFO") -> None:
        super().event(kind, text, self.t_now if t_s is None else t_s,
                      tick=self.tick_now if tick is None else tick, data=data,
                      level="WARN" if kind in ("watchdog", "command_rejected") else level)

    # writer thread -----------------------------------------------------------------
    def _write(self, items: list, final: bool) -> None:
        states = [r for r in items if r[0] == K_PLANT]
        if states:
            self._write_states(states)
        for direction in ("downstream", "upstream"):
            rows = [r for r in items if r[0] == K_WIRE and r[1] == direction]
            if rows:
                self._send_wire(WIRE_ENTITIES[(PLANT, direction)], [r[2] for r in rows],
                                [r[3] for r in rows], [r[4] for r in rows], [r[5] for r in rows],
                                [r[6] for r in rows])
        self._send_events([r for r in items if r[0] == K_EVENT])

    def _write_states(self, rows: list) -> None:
        ticks = np.array([r[1] for r in rows], dtype=np.int64)
        sts = [r[2] for r in rows]
        sim = np.array([st.t_s for st in sts])
        wall = np.array([r[3] for r in rows])
        self._tick, self._t = int(ticks[-1]), float(sim[-1])
        labels = ["braked" if st.braked else ("enabled" if st.drives_enabled else "disabled")
                  for st in sts]
        self._drive_state = self._state_changes(PLANT_DRIVE_STATE, self._drive_state, ticks,
                                                sim, wall, labels)
        m = self._decimate(len(rows))
        ticks, sim, wall, sts = ticks[::m], sim[::m], wall[::m], sts[::m]
        values = np.concatenate([np.array([getattr(st, a) for st in sts]) for a in PLANT_ATTRS]
                                + [np.array([(st.drives_enabled, st.braked) for st in sts],
                                            dtype=np.float64)], axis=1)
        self._scalars(PLANT_STATE, self._idx(ticks, sim, wall), values)
        if self.kinematics is not None:
            self._write_arm(ticks, sim, wall, values[:, :self.n])

    def _write_arm(self, ticks, sim, wall, q) -> None:
        pick = []
        for i, t in enumerate(sim):
            if t >= self._next_arm_t:
                pick.append(i)
                self._next_arm_t = t + self.arm_period_s * (1 - 1e-9)
        if not pick:
            return
        rr = self.rr
        pts = np.array([self.kinematics(q[i])[:, :3, 3] for i in pick])  # (P, n + 1, 3)
        idx = self._idx(ticks[pick], sim[pick], wall[pick])
        k = pts.shape[1]
        self.rec.send_columns(ARM_JOINTS, indexes=idx, columns=rr.Points3D.columns(
            positions=pts.reshape(-1, 3)).partition([k] * len(pick)))
        self.rec.send_columns(ARM_SKELETON, indexes=idx, columns=rr.LineStrips3D.columns(
            strips=list(pts)).partition([1] * len(pick)))


# ---------------------------------------------------------------- controller
RX_MEMORY = 4096   # received frames remembered to name the one each tick was given


class ControllerRecorder(RecordWriter):
    """The controller's part: per tick what the firmware was given (k, t_s, the received
    frame after the delay line, by its row in wire/state/received) and produced (duty,
    enable), its telemetry, its wire frames, and its events (transitions, gain changes,
    refusals, admin requests, link events): enough for ``hil replay --check``.

    Rows that are not ticks carry ``at`` = the number of tick rows queued before them (the
    ordinal of the next tick): the writer maps it to that tick's k and t_s, and ``--check``
    re-applies admin requests and link events before tick row ``at``.
    """

    role = CONTROLLER

    def __init__(self, **kw: Any) -> None:
        self.ticks_recorded = 0
        self.fw = None
        self._rx_rows = 0
        self._rx_ids: dict[int, tuple] = {}
        self._rx_order: collections.deque = collections.deque()
        self._tick_k = array("q")
        self._tick_t = array("d")
        self._pending: list = []
        self._state = None
        super().__init__(**kw)

    def _packed(self) -> tuple:
        return ((CONTROLLER_SIGNALS, CONTROLLER_BLOCKS), (CONTROLLER_TICK, TICK_BLOCKS))

    def _last_tick(self) -> int:
        return self._tick_k[-1] if self._tick_k else 0

    def _last_t(self) -> float:
        return self._tick_t[-1] if self._tick_t else 0.0

    # hooks (control thread) ------------------------------------------------------------
    def attach(self, fw: Any) -> None:
        """Listen to the firmware's events between ticks (transitions on link events and
        admin requests, gain changes); what a tick decided comes in its TickOutput."""
        self.fw = fw   # (tests compare the recorded rows with it; the hooks do not read it)
        fw.on_event = self.fw_event

    def tick(self, out: Any, lateness_s: float = math.nan, compute_s: float = math.nan,
             rtt_s: float = math.nan) -> None:
        """After ``Firmware.tick(k, t_s, frame) -> out`` (a ``TickOutput``): queue one row,
        read from ``out`` only."""
        frame = out.frame
        frame_row = -1 if frame is None else self._rx_ids.get(id(frame), (None, -2))[1]
        q = self._q
        if len(q) < MAX_QUEUE_ROWS:
            vec = np.concatenate((out.duty, out.counts, out.q, out.qd, out.q_ref, out.qd_ref,
                                  out.tau_cmd, out.q_fb))
        else:
            vec = np.array(out.duty, dtype=np.float64)  # duty only: the telemetry is dropped
            self.telemetry_overflow += 1
        q.append((K_TICK, out.k, out.t_s, time.time(), frame_row, bool(out.enable),
                  out.sampled, out.stale_ticks, lateness_s, compute_s, rtt_s, vec))
        self.ticks_recorded += 1

    def wire_frame(self, direction: str, frame: Any, data: bytes | None = None) -> None:
        """``PlantLink.on_wire``: a state frame decoded (downstream) or a command sent."""
        if direction == "downstream":
            row = self._rx_rows
            self._rx_rows = row + 1
            self._rx_ids[id(frame)] = (frame, row)   # the frame is held: its id stays unique
            self._rx_order.append(id(frame))
            if len(self._rx_order) > RX_MEMORY:
                self._rx_ids.pop(self._rx_order.popleft(), None)
        self._q.append((K_WIRE, direction, self.ticks_recorded, time.time(), frame, data))

    def fw_event(self, kind: str, text: str, tick: int, t_s: float,
                 data: dict | None = None) -> None:
        """``Firmware.on_event``: a transition, a gain change or a refusal, with the
        structured entry the firmware passes (a gain change's with its first key)."""
        if kind == "refusal":
            t_s = None   # (as recorded before: a refusal row carries its tick only)
        self._q.append((K_EVENT, kind, text, tick, t_s, self.ticks_recorded, time.time(), data,
                        "WARN" if kind != "refusal" and ("ESTOP" in text or "SAFE_STOP" in text)
                        else "INFO"))

    def admin(self, req: dict, reply: dict) -> None:
        """An admin request applied at a tick boundary (re-applied by ``--check``)."""
        text = (f"admin {json.dumps(req, separators=(',', ':'))} -> "
                f"{'ok' if reply.get('ok') else reply.get('error', 'refused')}")
        self._q.append((K_EVENT, "admin", text, None, None, self.ticks_recorded, time.time(),
                        {"request": req, "reply": reply}, "INFO"))

    def link_event(self, code: str, cause: str) -> None:
        """What the executive told the firmware about the link (``link_up``, a loss code,
        ``shutdown``); re-applied by ``--check`` (with a link reset on ``link_up``)."""
        self._q.append((K_EVENT, "link", f"link {code}: {cause}", None, None,
                        self.ticks_recorded, time.time(), {"code": code, "cause": cause},
                        "INFO" if code == "link_up" else "WARN"))

    # writer thread -----------------------------------------------------------------
    def _write(self, items: list, final: bool) -> None:
        ticks = [r for r in items if r[0] == K_TICK]
        if ticks:
            self._write_ticks(ticks)
        known = len(self._tick_k)
        rest = self._pending + [r for r in items if r[0] != K_TICK]
        if final:
            ready, self._pending = rest, []
        else:  # frames of a tick whose own row is not queued yet wait for the next batch;
            # events go now (their tick is the next one: k + 1 after the last in lockstep)
            ready = [r for r in rest if r[0] == K_EVENT or _ordinal(r) < known]
            self._pending = [r for r in rest if r[0] != K_EVENT and _ordinal(r) >= known]
        for direction in ("downstream", "upstream"):
            rows = [r for r in ready if r[0] == K_WIRE and r[1] == direction]
            if rows:
                kt = [self._at(r[2]) for r in rows]
                self._send_wire(WIRE_ENTITIES[(CONTROLLER, direction)], [a for a, _ in kt],
                                [b for _, b in kt], [r[3] for r in rows], [r[4] for r in rows],
                                [r[5] for r in rows])
        events = []
        for r in ready:
            if r[0] == K_EVENT:
                k, t = self._at(r[5])
                events.append(r[:3] + (r[3] if r[3] is not None else k,
                                       r[4] if r[4] is not None else t) + r[5:])
        self._send_events(events)
        moves = [r for r in events if r[1] == "state" and isinstance(r[7], dict)]
        if moves:  # the state timeline, exact: from the transitions (READY lasts 0 ticks)
            self._state = self._state_changes(
                CONTROLLER_STATE, self._state, [r[7]["tick"] for r in moves],
                [r[7]["t_s"] for r in moves], [r[6] for r in moves],
                [r[7]["state"] for r in moves])

    def _at(self, ordinal: int) -> tuple[int, float]:
        """(k, t_s) of tick row ``ordinal`` (past the last: extrapolated by whole periods)."""
        if ordinal < len(self._tick_k):
            return self._tick_k[ordinal], self._tick_t[ordinal]
        if not self._tick_k:
            return 0, 0.0
        extra = ordinal - len(self._tick_k) + 1
        return self._tick_k[-1] + extra, self._tick_t[-1] + extra * self.period_s

    def _write_ticks(self, rows: list) -> None:
        n = self.n
        cols = list(zip(*rows))   # K_TICK, k, t_s, wall, frame_row, enable, sampled, stale,
        ks = np.array(cols[1], dtype=np.int64)  # lateness, compute, rtt, vec
        ts = np.array(cols[2], dtype=np.float64)
        wall = np.array(cols[3], dtype=np.float64)
        self._tick_k.extend(cols[1])
        self._tick_t.extend(cols[2])
        idx = self._idx(ks, ts, wall)
        vecs = cols[11]
        duty = np.stack([v[:n] for v in vecs])
        io = np.column_stack([ts] + [np.array(c, dtype=np.float64) for c in cols[4:11]] + [duty])
        self._scalars(CONTROLLER_TICK, idx, io)
        full = [i for i, v in enumerate(vecs) if v.shape[0] > n]
        if not full:
            return
        full = full[::self._decimate(len(full))]
        vec = np.stack([vecs[i] for i in full])          # (N, 8n): duty, counts, q, ...
        blk = {f"controller/{a}": vec[:, j * n:(j + 1) * n] for j, a in enumerate(CONTROLLER_ATTRS)}
        blk["controller/error"] = blk["controller/q_ref"] - blk["controller/q"]
        signals = np.concatenate([blk[b.name] for b in CONTROLLER_BLOCKS], axis=1)
        self._scalars(CONTROLLER_SIGNALS, self._idx(ks[full], ts[full], wall[full]), signals)


def _ordinal(row: tuple) -> int:
    """The ``at`` of a queued controller wire row: the tick row it belongs to."""
    return row[2]


# ---------------------------------------------------------------- opening and merging
class RecordPathError(ValueError):
    """``record.path`` cannot be written; the message says why and what to do."""


def check_record_path(path: str | Path) -> Path:
    """The recording's directory must exist and be writable: a mistyped ``--record`` path
    is refused, it does not create a directory tree."""
    p = Path(path)
    parent = p.parent
    if not parent.is_dir():
        raise RecordPathError(f"--record {path}: directory {parent} does not exist; create it "
                              "first, or record into an existing directory")
    if not os.access(parent, os.W_OK):
        raise RecordPathError(f"--record {path}: directory {parent} is not writable; choose "
                              "another path")
    return p


def add_arguments(parser: Any, role: str) -> None:
    """``--record PATH`` and ``--viewer MODE`` for a program (``role``'s part of a session)."""
    parser.add_argument("--record", metavar="PATH",
                        help=f"record the session (rerun): this program writes its part "
                             f"PATH.{role}.rrd (see docs/recording.md)")
    parser.add_argument("--viewer", metavar="MODE",
                        help="live viewer: none (default), spawn (native window), web (web viewer "
                             "on localhost, address printed) or a rerun+http://HOST:PORT/proxy URL")


def recording_enabled(rc: Any) -> bool:
    """Does the ``[record]`` section ask for a recording or a live viewer?"""
    return bool(rc.path) or rc.viewer not in ("", "none")


def open_recorder(cls: type, cfg: Any, *, n: int, config_text: str, urdf: str | None = None,
                  info: dict | None = None, **kw: Any) -> tuple[Any, Any]:
    """(recorder or None, viewer child or None) for one program, from ``cfg.record``.

    The part goes to ``part_path(record.path, cls.role)``; ``record.viewer`` adds a live
    gRPC sink (starting a viewer for spawn/web). Raises ``ViewerError`` (a ValueError) with
    one clear line when the viewer cannot start.
    """
    rc = cfg.record
    if not recording_enabled(rc):
        return None, None
    from hil_recording.viewer import sink_url

    url, viewer = sink_url(rc.viewer, grpc_port=rc.grpc_port, web_port=rc.web_port)
    rid = rc.recording_id or (recording_id_for(rc.path) if rc.path else str(uuid.uuid4()))
    try:
        rec = cls(path=part_path(rc.path, cls.role) if rc.path else None, recording_id=rid, n=n,
                  flush_interval_s=rc.flush_interval_s, viewer_url=url, config_text=config_text,
                  urdf=urdf, info=info, wire=cfg.link.wire, period_s=cfg.controller.period_s,
                  **kw)
    except Exception:
        if viewer is not None:
            viewer.stop()
        raise
    return rec, viewer


def destination(recorder: Any, viewer: Any) -> str:
    """Where a program's recording goes, for its log: the part file and/or the viewer."""
    where = [str(recorder.path)] if recorder.path else []
    if viewer is not None and viewer.web_url:
        where.append(f"web viewer {viewer.web_url}")
    elif recorder.viewer_url:
        where.append(f"viewer {recorder.viewer_url}")
    stopped = " (stopped already: see the error above)" if recorder.error is not None else ""
    return ", ".join(where) + stopped
