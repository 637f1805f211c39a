"""The recorder both programs use: the control threads append fixed-size records to a raw
log (:mod:`hil_recording.rawlog`), a writer thread writes it in large blocks; the conversion
to rerun (:mod:`hil_recording.convert`, layout: :mod:`hil_recording.layout`) happens after
the session. rerun is imported only for a live viewer."""

from __future__ import annotations

import collections
import errno as errno_mod
import json
import logging
import math
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from hil_recording import rawlog as RAW
from hil_recording.layout import APP_ID, CONTROLLER, PLANT, PROXY, part_path, recording_id_for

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
class RecordWriter:
    """One process's part of the session: a raw log (:mod:`hil_recording.rawlog`) the hooks
    append fixed-size records to, drained by a writer thread into ``path`` every
    ``flush_interval_s``, and, with ``viewer_url``, a live feed of what was written to a
    viewer (:class:`hil_recording.convert.LiveFeed`, in the writer thread, decimated).

    Subclasses (:class:`PlantRecorder`, :class:`ControllerRecorder`) add the hooks the
    programs call; :meth:`event` is common (the fault proxy uses :class:`EventRecorder`).
    The hooks pack a record into the current block under a lock (a few microseconds);
    nothing in them calls rerun, Arrow or a system call.
    """

    role = PROXY

    def __init__(self, *, path: str | Path | None, recording_id: str, n: int,
                 flush_interval_s: float = 0.01, viewer_url: str | None = None,
                 config_text: str = "", info: dict | None = None, urdf: str | None = None,
                 wire: str = "raw", period_s: float = 0.001) -> None:
        from protocol.codec import frame_size
        from protocol.frames import FrameKind

        self.n = n
        self.path = Path(path) if path else None
        self.recording_id = recording_id
        self.flush_interval_s = flush_interval_s
        self.viewer_url = viewer_url
        self.wire = wire
        self.period_s = period_s
        self.events_written = 0
        self.telemetry_dropped = 0         # decimated (only the live viewer decimates now)
        self.telemetry_overflow = 0        # dropped by the control thread (writer far behind)
        self._reported_drops = 0
        self._closed = False
        self.error: str | None = None      # why the recording stopped early (None: it did not)
        self.started_wall = time.time()
        if self.path is not None:
            check_record_path(self.path)   # a missing directory is refused, not created
        self.layouts = RAW.layouts(self.role, n)
        self._event_layout = self.layouts[RAW.EVENT]
        meta = {"role": self.role, "pid": os.getpid(), "argv": sys.argv, "n": n,
                "wire": wire, "period_s": period_s, "recording_id": recording_id,
                "started_wall_s": self.started_wall, "versions": versions(), **(info or {})}
        self.header = {"format": "hil raw log", "version": RAW.VERSION, "app_id": APP_ID,
                       "role": self.role, "n": n, "wire": wire, "period_s": period_s,
                       "recording_id": recording_id,
                       "frame_bytes": {"state": frame_size(FrameKind.STATE, n, wire),
                                       "command": frame_size(FrameKind.COMMAND, n, wire)},
                       "static": {"config": config_text, "info": meta, "urdf": urdf or ""},
                       "records": {str(k): lay.describe() for k, lay in self.layouts.items()}}
        self.live = None
        if viewer_url:
            from hil_recording.convert import LiveFeed

            self.live = LiveFeed(self.header, viewer_url, self._live_failed)
        self.log = RAW.RawLogWriter(self.path, self.header, flush_interval_s=flush_interval_s,
                                    on_error=self._fail, mark=self._mark,
                                    on_written=self.live.feed if self.live else None,
                                    before_take=self._before_take, name=f"record-{self.role}")
        # (no GIL switch interval of its own: the writer holds the GIL for microseconds --
        # a block swap; os.write releases it -- so a control thread never waits behind it,
        # and a process keeps the interval its program chose)

    # ------------------------------------------------------------------ hooks
    def event(self, kind: str, text: str, t_s: float | None = None, *, tick: int | None = None,
              data: Any = None, level: str = "INFO") -> None:
        """An event (never dropped): ``kind`` (a short word), human text, optional JSON data."""
        self._event(kind, text, tick, t_s, -1, data, level)

    def _event(self, kind: str, text: str, tick, t_s, at: int, data: Any, level: str) -> None:
        try:
            tail = RAW.json_tail({"kind": kind, "text": text, "tick": tick, "t_s": t_s, "at": at,
                                  "wall_s": time.time(), "data": data, "level": level})
        except Exception:  # a recording bug must never take the program down
            log.exception("recording: an event could not be encoded")
            return
        self.log.append_tail(self._event_layout, (), tail)
        self.events_written += 1

    # ------------------------------------------------------------------ writer thread
    def _mark(self) -> tuple:
        """(Lock held.) (tick, t_s) of the latest sample appended."""
        return (self._last_tick(), self._last_t()) if self._has_samples() else (None, None)

    def _has_samples(self) -> bool:
        return False

    def _before_take(self) -> None:
        """(Writer thread.) Records that are made off the control thread, before a write."""
        total = self.telemetry_dropped + self.telemetry_overflow
        if total != self._reported_drops:
            self._reported_drops = total
            self._event("drops", f"telemetry decimated: {total} row(s) dropped so far (the "
                        "recorder fell behind; wire frames, duties and events are complete)",
                        self._last_tick(), self._last_t(), -1,
                        {"dropped": self.telemetry_dropped,
                         "overflow": self.telemetry_overflow}, "WARN")

    def _fail(self, what: str, exc: BaseException) -> None:
        """Stop the recording after a write error, with one log line; the program goes on.
        The hooks keep working (into a log that keeps nothing); :meth:`status` says where
        the part ends and why."""
        if self.error is not None:
            return
        cause, todo = describe_write_error(exc, self.path)
        where = str(self.path) if self.path is not None else f"viewer {self.viewer_url}"
        self.error = f"{what} to {where} failed: {cause}"
        t = (getattr(self, "log", None) and self.log.marked or (None, None))[1]
        log.error("recording stopped: %s; the session goes on without it (the part holds it up "
                  "to %s); %s", self.error,
                  f"t = {t:.3f} s simulated" if t is not None else "its start", todo)

    def _live_failed(self, what: str, exc: BaseException) -> None:
        """The live viewer's stream failed: with a file, the recording goes on without it."""
        if self.path is None:
            self._fail(what, exc)
            return
        log.warning("live viewer stopped: %s to %s failed (%s); the recording to %s goes on",
                    what, self.viewer_url, exc, self.path)

    def status(self) -> dict:
        """Where this part stands, for the program's report: ``ok`` (no write error),
        ``path``, ``stopped_at_s`` / ``stopped_at_tick`` (the simulated time and tick of the
        last sample known to be in the file: the end after a clean close, the last good
        write after an error; None if none), ``error`` (what failed, the path, the errno
        text; None if ok) and ``closed``."""
        tick, t = self.log.marked or (None, None)
        return {"ok": self.error is None, "path": str(self.path) if self.path else None,
                "stopped_at_s": None if t is None else round(t, 6), "stopped_at_tick": tick,
                "error": self.error,
                "closed": self._closed}

    @property
    def pending_bytes(self) -> int:
        """Bytes appended and not written yet."""
        return self.log.unwritten_bytes()

    def _last_tick(self) -> int:
        return 0

    def _last_t(self) -> float:
        return 0.0

    # ------------------------------------------------------------------ close
    def close(self, end: dict | None = None) -> None:
        """Write what is left, the end record (``end``: the program's final report), and
        close the file. A part without the end record was cut short. Never raises: a write
        error stops the recording (:meth:`status` says where)."""
        if self._closed:
            return
        self._closed = True
        self.log.stop()
        self._before_take()
        summary = {"role": self.role, "ended_wall_s": time.time(), "last_tick": self._last_tick(),
                   "last_t_s": self._last_t(), "events": self.events_written,
                   "telemetry_dropped": self.telemetry_dropped,
                   "telemetry_overflow": self.telemetry_overflow, **(end or {})}
        try:
            tail = RAW.json_tail(summary)
        except Exception:  # pragma: no cover - a bug in the summary must not lose the file
            log.exception("recording: writing the end marker failed")
            tail = None
        self.log.close([(self.layouts[RAW.END], (), tail)] if tail is not None else [])
        if self.live is not None:
            self.live.close()


class EventRecorder(RecordWriter):
    """A part with events only (the fault proxy: ``event("fault", text, data={...})``)."""

    role = PROXY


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
        self._arm_todo: list = []
        self.tick_now = 0          # the latest sample's tick and time (events are stamped
        self.t_now = 0.0           # with them when they happen)
        self._samples = 0
        super().__init__(**kw)
        lays = self.layouts
        self._state, self._got, self._arm = (lays[k].packer for k in (
            RAW.STATE, RAW.COMMAND_RECEIVED, RAW.ARM))
        self._sent = lays[RAW.STATE_SENT]
        self._n6 = 6 * self.n

    def _has_samples(self) -> bool:
        return self._samples > 0

    def _last_tick(self) -> int:
        return self.tick_now

    def _last_t(self) -> float:
        return self.t_now

    # hooks (loop thread or physics thread) -----------------------------------------
    def plant_state(self, tick: int, state: Any) -> None:
        """A state sample (``PlantState`` is immutable: its arrays are read, not copied)."""
        wall = time.time()
        w = self.log
        with w.lock:
            self.tick_now, self.t_now = tick, state.t_s
            self._samples += 1
            if w.failed:
                return
            if w.behind:
                self.telemetry_overflow += 1
                return
            p = self._state
            off = w.off
            if off + p.size > w.cap:
                off = w.room(p.size)
            p.st.pack_into(w.buf, off, RAW.STATE, 0, p.size - 8, tick, state.t_s, wall,
                           1 if state.drives_enabled else 0, 1 if state.braked else 0)
            i = (off >> 3) + p.vec
            np.concatenate((state.q_rad, state.qd_rad_s, state.tau_nm, state.friction_nm,
                            state.current_a, state.temperature_c), out=w.f64[i:i + self._n6])
            w.off = off + p.size
        if self.kinematics is not None and state.t_s >= self._next_arm_t:
            self._next_arm_t = state.t_s + self.arm_period_s * (1 - 1e-9)
            self._arm_todo.append((tick, state.t_s, wall, state.q_rad))

    def wire_frame(self, direction: str, frame: Any, t_s: float, data: bytes | None = None,
                   tick: int | None = None, wall_s: float | None = None) -> None:
        """A frame the plant sent (downstream, with its bytes) or decoded (upstream);
        ``wall_s``: when it was sent or received, if not now (a record made later)."""
        tick = self.tick_now if tick is None else tick
        wall = time.time() if wall_s is None else wall_s
        if direction == "downstream":
            if data is None:
                from protocol.codec import encode
                data = encode(frame, self.wire)
            self.log.append_tail(self._sent, (tick, t_s, wall), data)
            return
        w = self.log
        with w.lock:
            if w.failed:
                return
            p = self._got
            off = w.off
            if off + p.size > w.cap:
                off = w.room(p.size)
            p.st.pack_into(w.buf, off, RAW.COMMAND_RECEIVED, 0, p.size - 8, tick, t_s, wall,
                           frame.seq, frame.ack, frame.sim_time_s, frame.flags)
            i = (off >> 3) + p.vec
            w.f64[i:i + self.n] = frame.duty
            w.off = off + p.size

    def event(self, kind: str, text: str, t_s: float | None = None, *, tick: int | None = None,
              data: Any = None, level: str = "INFO") -> None:
        super().event(kind, text, self.t_now if t_s is None else t_s,
                      tick=self.tick_now if tick is None else tick, data=data,
                      level="WARN" if kind in ("watchdog", "command_rejected") else level)

    # writer thread -----------------------------------------------------------------
    def _before_take(self) -> None:
        super()._before_take()
        todo, self._arm_todo = self._arm_todo, []
        for tick, t_s, wall, q in todo:   # the 3D view: the true model's link frame origins
            pts = np.asarray(self.kinematics(q))[:, :3, 3].reshape(-1)
            w, p = self.log, self._arm
            with w.lock:
                if w.failed or w.behind:
                    return
                off = w.room(p.size)
                p.st.pack_into(w.buf, off, RAW.ARM, 0, p.size - 8, tick, t_s, wall)
                i = (off >> 3) + p.vec
                w.f64[i:i + pts.size] = pts
                w.off = off + p.size


# ---------------------------------------------------------------- controller
RX_MEMORY = 4096   # received frames remembered to name the one each tick was given


class ControllerRecorder(RecordWriter):
    """The controller's part: per tick what the firmware was given (k, t_s, the received
    frame after the delay line, by its row in wire/state/received) and produced (duty,
    enable), its telemetry, its wire frames, and its events (transitions, gain changes,
    refusals, admin requests, link events): enough for ``hil replay --check``.

    Records that are not ticks carry ``at`` = the number of tick records before them (the
    ordinal of the next tick): the conversion maps it to that tick's k and t_s, and
    ``--check`` re-applies admin requests and link events before tick row ``at``.
    """

    role = CONTROLLER

    def __init__(self, **kw: Any) -> None:
        self.ticks_recorded = 0
        self.fw = None
        self._rx_rows = 0
        self._rx_ids: dict[int, tuple] = {}
        self._rx_order: collections.deque = collections.deque()
        self._rx_pending: list = []   # (frame, at, wall) received, not packed yet
        self._k = 0
        self._t = 0.0
        super().__init__(**kw)
        lays = self.layouts
        self._tick, self._duty, self._rx = (lays[k].packer for k in (
            RAW.TICK, RAW.TICK_DUTY, RAW.STATE_RECEIVED))
        self._tx = lays[RAW.COMMAND_SENT]
        self._n8 = 8 * self.n

    def _has_samples(self) -> bool:
        return self.ticks_recorded > 0

    def _last_tick(self) -> int:
        return self._k

    def _last_t(self) -> float:
        return self._t

    # hooks (control thread) ------------------------------------------------------------
    def attach(self, fw: Any) -> None:
        """Listen to the firmware's events between ticks (transitions on link events and
        admin requests, gain changes); what a tick decided comes in its TickOutput."""
        self.fw = fw   # (tests compare the recorded rows with it; the hooks do not read it)
        fw.on_event = self.fw_event

    def tick(self, out: Any, lateness_s: float = math.nan, compute_s: float = math.nan,
             rtt_s: float = math.nan) -> None:
        """After ``Firmware.tick(k, t_s, frame) -> out`` (a ``TickOutput``): append one
        record, read from ``out`` only."""
        if self._rx_pending:
            self._pack_received()
        frame = out.frame
        frame_row = -1 if frame is None else self._rx_ids.get(id(frame), (None, -2))[1]
        wall = time.time()
        w = self.log
        with w.lock:
            self._k, self._t = out.k, out.t_s
            self.ticks_recorded += 1
            if w.failed:
                return
            full = not w.behind
            p = self._tick if full else self._duty   # (the same scalars)
            off = w.off
            if off + p.size > w.cap:
                off = w.room(p.size)
            p.st.pack_into(w.buf, off, p.kind, 0, p.size - 8, out.k, out.t_s, wall, frame_row,
                           1 if out.enable else 0, 1 if out.sampled else 0, out.stale_ticks,
                           lateness_s, compute_s, rtt_s)
            i = (off >> 3) + p.vec
            if full:
                np.concatenate((out.duty, out.counts, out.q, out.qd, out.q_ref, out.qd_ref,
                                out.tau_cmd, out.q_fb), out=w.f64[i:i + self._n8])
            else:   # duty only: the telemetry is dropped
                w.f64[i:i + self.n] = out.duty
                self.telemetry_overflow += 1
            w.off = off + p.size

    def wire_frame(self, direction: str, frame: Any, data: bytes | None = None) -> None:
        """``PlantLink.on_wire``: a state frame decoded (downstream) or a command sent.

        A state frame is only noted here (with its wall time and tick ordinal): it is packed
        at the next command sent, tick record or event, which come after the command left.
        The frame arrives on the control loop's critical path (between the state and the
        tick that answers it), where packing it cost the lockstep step more than the
        tight-loop figure (cold caches; docs/benchmarks.md, "Records made after the
        reply")."""
        if direction == "downstream":
            self._rx_pending.append((frame, self.ticks_recorded, time.time()))
            return
        if self._rx_pending:
            self._pack_received()
        if data is None:
            from protocol.codec import encode
            data = encode(frame, self.wire)
        self.log.append_tail(self._tx, (self.ticks_recorded, time.time()), data)

    def _pack_received(self) -> None:
        """(Control thread.) The state frames noted since the last command or tick, each as
        its record, in the order they arrived (their rows in the wire table)."""
        pending, self._rx_pending = self._rx_pending, []
        w, p, n = self.log, self._rx, self.n
        ids, order = self._rx_ids, self._rx_order
        for frame, at, wall in pending:
            row = self._rx_rows
            self._rx_rows = row + 1
            ids[id(frame)] = (frame, row)   # the frame is held: its id stays unique
            order.append(id(frame))
            if len(order) > RX_MEMORY:
                ids.pop(order.popleft(), None)
            with w.lock:
                if w.failed:
                    continue
                off = w.off
                if off + p.size > w.cap:
                    off = w.room(p.size)
                p.st.pack_into(w.buf, off, RAW.STATE_RECEIVED, 0, p.size - 8, at, wall,
                               frame.seq, frame.ack, frame.sim_time_s, frame.flags)
                i = (off >> 3) + p.vec
                f64 = w.f64
                f64[i:i + n] = frame.q_rad
                f64[i + n:i + 2 * n] = frame.tau_nm
                w.off = off + p.size

    def close(self, end: dict | None = None) -> None:
        if self._rx_pending and not self._closed:
            self._pack_received()   # frames received after the last tick
        super().close(end)

    def fw_event(self, kind: str, text: str, tick: int, t_s: float,
                 data: dict | None = None) -> None:
        """``Firmware.on_event``: a transition, a gain change or a refusal, with the
        structured entry the firmware passes (a gain change's with its first key)."""
        if self._rx_pending:
            self._pack_received()   # (events are rare: the file stays in arrival order)
        if kind == "refusal":
            t_s = None   # (as recorded before: a refusal row carries its tick only)
        self._event(kind, text, tick, t_s, self.ticks_recorded, data,
                    "WARN" if kind != "refusal" and ("ESTOP" in text or "SAFE_STOP" in text)
                    else "INFO")

    def admin(self, req: dict, reply: dict) -> None:
        """An admin request applied at a tick boundary (re-applied by ``--check``)."""
        if self._rx_pending:
            self._pack_received()
        text = (f"admin {json.dumps(req, separators=(',', ':'))} -> "
                f"{'ok' if reply.get('ok') else reply.get('error', 'refused')}")
        self._event("admin", text, None, None, self.ticks_recorded,
                    {"request": req, "reply": reply}, "INFO")

    def link_event(self, code: str, cause: str) -> None:
        """What the executive told the firmware about the link (``link_up``, a loss code,
        ``shutdown``); re-applied by ``--check`` (with a link reset on ``link_up``)."""
        if self._rx_pending:
            self._pack_received()   # (and a reconnect's wait does not hold them in memory)
        self._event("link", f"link {code}: {cause}", None, None, self.ticks_recorded,
                    {"code": code, "cause": cause}, "INFO" if code == "link_up" else "WARN")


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
                        help=f"record the session: this program writes its raw log "
                             f"PATH.{role}.raw (for PATH s.rrd: s.{role}.raw), which hil up "
                             "converts to rerun and merges into PATH (see docs/recording.md)")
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
