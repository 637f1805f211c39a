"""Raw log -> rerun: the entities, timelines and columns of :mod:`hil_recording.layout`
from the records of :mod:`hil_recording.rawlog`, off the control loop (at the end of a
session, when ``hil up`` merges the parts; when ``hil replay`` meets raw parts; and, for a
live viewer, in the recording program's writer thread with the telemetry decimated).

One :class:`PartConverter` per part, fed chunk by chunk: it keeps the few things that span
chunks (row numbers per entity, the last drive state and safety state, the controller's
tick list that maps a record's ``at`` to its tick and time).
"""

from __future__ import annotations

import json
import time
import warnings
from array import array
from pathlib import Path
from typing import Any, Callable

import numpy as np

from hil_recording import rawlog as RAW
from hil_recording.layout import (APP_ID, ARM_JOINTS, ARM_SKELETON, CONTROLLER,
                                   CONTROLLER_ATTRS, CONTROLLER_BLOCKS, CONTROLLER_SIGNALS,
                                   CONTROLLER_STATE, CONTROLLER_TICK, PLANT, PLANT_BLOCKS,
                                   PLANT_DRIVE_STATE, PLANT_STATE, SIM_TIME, TICK, TICK_BLOCKS,
                                   WALL_TIME, WIRE_ENTITIES, blueprint, events_entity,
                                   session_entity)

LIVE_STRIDE = 10          # a live viewer gets every 10th telemetry row (100 Hz at 1 kHz)
LIVE_PERIOD_S = 0.1       # and a batch at most every 0.1 s


def encoded_frames(kind: str, values: np.ndarray, header: np.ndarray | None, wire: str) -> list:
    """The wire bytes of received frames from their recorded fields: ``values`` (N, width)
    float64 (state: q then tau; command: duty), ``header`` the records (seq, ack,
    sim_time_s, flags). Raw wire: one float32 conversion for the batch by the codec's own
    function (the same bytes as ``encode`` frame by frame); framed: ``encode`` per frame.
    The codec is a bijection on what the decoder accepts: these are the bytes that arrived."""
    from protocol.codec import _to_f32, encode
    from protocol.frames import CommandFrame, StateFrame

    if len(values) == 0:
        return []
    if wire == "raw":
        blob = _to_f32(np.ascontiguousarray(values), "recorded frame")
        size = values.shape[1] * 4
        return [blob[j * size:(j + 1) * size] for j in range(len(values))]
    out = []
    n = values.shape[1] // 2
    for v, h in zip(values, header):
        hdr = dict(seq=int(h["seq"]), ack=int(h["ack"]), sim_time_s=float(h["sim_time_s"]),
                   flags=int(h["flags"]))
        frame = StateFrame(v[:n], v[n:], **hdr) if kind == "state" else CommandFrame(v, **hdr)
        out.append(encode(frame, wire))
    return out


def _json_default(obj: Any) -> Any:
    return RAW.json_default(obj)


class PartConverter:
    """Logs one part's records into the rerun stream ``rec`` (``stride`` > 1: keep every
    stride-th telemetry and tick row, skip the wire entities: the live viewer's feed)."""

    def __init__(self, header: dict, rec: Any, *, stride: int = 1) -> None:
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.header = header
        self.role = header["role"]
        self.n = int(header["n"])
        self.wire = header["wire"]
        self.period_s = float(header["period_s"])
        self.stride = stride
        self._rows: dict[str, int] = {}
        self._seen: dict[str, int] = {}   # rows met so far per stream (for the stride)
        self._drive_state = None
        self._safety_state = None
        self._tick_k = array("q")
        self._tick_t = array("d")
        self._pending: list = []      # controller wire rows whose tick row is not known yet
        self._events: list = []       # controller events (mapped once every tick is known)
        self.rows_seen = 0

    # ------------------------------------------------------------------ static
    def static(self) -> None:
        rr, rec, role, st = self.rr, self.rec, self.role, self.header["static"]
        rec.log(session_entity(role, "config"),
                rr.TextDocument(st.get("config", ""), media_type="text/plain"), static=True)
        rec.log(session_entity(role, "info"), rr.AnyValues(json=json.dumps(st["info"])),
                static=True)
        if st.get("urdf"):
            rec.log(session_entity(role, "robot_urdf"),
                    rr.TextDocument(st["urdf"], media_type="text/plain"), static=True)
        packed = {PLANT: ((PLANT_STATE, PLANT_BLOCKS),),
                  CONTROLLER: ((CONTROLLER_SIGNALS, CONTROLLER_BLOCKS),
                               (CONTROLLER_TICK, TICK_BLOCKS))}.get(role, ())
        for entity, blocks in packed:
            rec.log(entity, rr.SeriesLines(names=[name for b in blocks
                                                  for name in b.series_names(self.n)]),
                    static=True)

    def end(self, summary: dict) -> None:
        self.rec.log(session_entity(self.role, "end"),
                     self.rr.AnyValues(json=json.dumps(summary, default=_json_default)),
                     static=True)

    # ------------------------------------------------------------------ records
    def feed(self, chunk: RAW.RawChunk) -> None:
        f, tails = chunk.fixed, chunk.tails
        if self.role == PLANT:
            if RAW.STATE in f:
                self._plant_states(f[RAW.STATE])
            if RAW.ARM in f:
                self._arm(f[RAW.ARM])
            if self.stride == 1:
                if RAW.STATE_SENT in f:
                    r = f[RAW.STATE_SENT]
                    self._wire(WIRE_ENTITIES[(PLANT, "downstream")], r["tick"], r["t_s"],
                               r["wall_s"], tails[RAW.STATE_SENT])
                if RAW.COMMAND_RECEIVED in f:
                    r = f[RAW.COMMAND_RECEIVED]
                    self._wire(WIRE_ENTITIES[(PLANT, "upstream")], r["tick"], r["t_s"],
                               r["wall_s"], encoded_frames("command", r["duty"].reshape(len(r), -1),
                                                           r, self.wire))
            self._send_events([self._event_row(e) for e in tails.get(RAW.EVENT, [])])
        elif self.role == CONTROLLER:
            self._ticks(chunk)
            if self.stride == 1:
                for kind in (RAW.STATE_RECEIVED, RAW.COMMAND_SENT):
                    if kind in f:
                        r = f[kind]
                        frames = (tails[kind] if kind == RAW.COMMAND_SENT else
                                  encoded_frames("state", np.hstack(
                                      (r["q_rad"].reshape(len(r), -1),
                                       r["tau_nm"].reshape(len(r), -1))), r, self.wire))
                        self._pending += [(kind, int(a), float(w), fr)
                                          for a, w, fr in zip(r["at"], r["wall_s"], frames)]
                self._flush_wire(final=False)
            self._events += tails.get(RAW.EVENT, [])
            if self.stride > 1:
                self._flush_events()
        else:
            self._send_events([self._event_row(e, 0, 0.0) for e in tails.get(RAW.EVENT, [])])

    def finish(self) -> None:
        """What waited for later ticks: the controller's last wire rows and its events."""
        if self.role == CONTROLLER:
            self._flush_wire(final=True)
            self._flush_events()

    # ------------------------------------------------------------------ plant
    def _plant_states(self, r: np.ndarray) -> None:
        ticks, sim, wall = r["tick"], r["t_s"], r["wall_s"]
        enabled, braked = r["drives_enabled"], r["braked"]
        labels = ["braked" if b else ("enabled" if e else "disabled")
                  for e, b in zip(enabled.tolist(), braked.tolist())]
        self._drive_state = self._state_changes(PLANT_DRIVE_STATE, self._drive_state, ticks,
                                                sim, wall, labels)
        m = self._pick(PLANT_STATE, len(r))
        values = np.concatenate((r["values"].reshape(len(r), -1)[m],
                                 np.column_stack((enabled[m], braked[m])).astype(np.float64)),
                                axis=1)
        self._scalars(PLANT_STATE, self._idx(ticks[m], sim[m], wall[m]), values)

    def _arm(self, r: np.ndarray) -> None:
        rr = self.rr
        pts = r["points"].reshape(len(r), -1, 3)   # (P, n + 1, 3)
        idx = self._idx(r["tick"], r["t_s"], r["wall_s"])
        k = pts.shape[1]
        self.rec.send_columns(ARM_JOINTS, indexes=idx, columns=rr.Points3D.columns(
            positions=pts.reshape(-1, 3)).partition([k] * len(r)))
        self.rec.send_columns(ARM_SKELETON, indexes=idx, columns=rr.LineStrips3D.columns(
            strips=list(pts)).partition([1] * len(r)))

    # ------------------------------------------------------------------ controller
    def _ticks(self, chunk: RAW.RawChunk) -> None:
        f, n = chunk.fixed, self.n
        parts = []
        for kind in (RAW.TICK, RAW.TICK_DUTY):
            if kind in f:
                r = f[kind]
                duty = (r["vec"].reshape(len(r), -1)[:, :n] if kind == RAW.TICK
                        else r["duty"].reshape(len(r), -1))
                parts.append((chunk.order[kind], r, duty, kind == RAW.TICK))
        if not parts:
            return
        order = np.concatenate([p[0] for p in parts])
        sort = np.argsort(order, kind="stable")
        cols = {name: np.concatenate([p[1][name] for p in parts])[sort]
                for name in ("k", "t_s", "wall_s", "frame_row", "enable", "sampled",
                             "stale_ticks", "lateness", "compute", "rtt")}
        duty = np.concatenate([p[2] for p in parts])[sort]
        ks, ts, wall = cols["k"], cols["t_s"], cols["wall_s"]
        self._tick_k.extend(ks.tolist())
        self._tick_t.extend(ts.tolist())
        m = self._pick(CONTROLLER_TICK, len(ks))
        io = np.column_stack([ts] + [cols[c].astype(np.float64) for c in (
            "frame_row", "enable", "sampled", "stale_ticks", "lateness", "compute", "rtt")]
            + [duty])
        self._scalars(CONTROLLER_TICK, self._idx(ks[m], ts[m], wall[m]), io[m])
        full = [p for p in parts if p[3]]
        if not full:
            return
        r = full[0][1]
        m = self._pick(CONTROLLER_SIGNALS, len(r))
        vec = r["vec"].reshape(len(r), -1)[m]            # (N, 8n): duty, counts, q, ...
        blk = {f"controller/{a}": vec[:, j * n:(j + 1) * n] for j, a in enumerate(CONTROLLER_ATTRS)}
        blk["controller/error"] = blk["controller/q_ref"] - blk["controller/q"]
        signals = np.concatenate([blk[b.name] for b in CONTROLLER_BLOCKS], axis=1)
        self._scalars(CONTROLLER_SIGNALS, self._idx(r["k"][m], r["t_s"][m], r["wall_s"][m]),
                      signals)

    def _at(self, ordinal: int) -> tuple[int, float]:
        """(k, t_s) of tick row ``ordinal`` (past the last: extrapolated by whole periods)."""
        if ordinal < len(self._tick_k):
            return self._tick_k[ordinal], self._tick_t[ordinal]
        if not self._tick_k:
            return 0, 0.0
        extra = ordinal - len(self._tick_k) + 1
        return self._tick_k[-1] + extra, self._tick_t[-1] + extra * self.period_s

    def _flush_wire(self, final: bool) -> None:
        known = len(self._tick_k)
        ready = self._pending if final else [p for p in self._pending if p[1] < known]
        self._pending = [] if final else [p for p in self._pending if p[1] >= known]
        direction = {RAW.STATE_RECEIVED: "downstream", RAW.COMMAND_SENT: "upstream"}
        for kind in (RAW.STATE_RECEIVED, RAW.COMMAND_SENT):
            rows = [p for p in ready if p[0] == kind]
            if rows:
                kt = [self._at(p[1]) for p in rows]
                self._wire(WIRE_ENTITIES[(CONTROLLER, direction[kind])], [a for a, _ in kt],
                           [b for _, b in kt], [p[2] for p in rows], [p[3] for p in rows])

    def _flush_events(self) -> None:
        events, self._events = self._events, []
        rows = []
        for e in events:
            k, t = self._at(e["at"])
            rows.append(self._event_row(e, k, t))
        self._send_events(rows)
        moves = [r for r in rows if r[1] == "state" and isinstance(r[7], dict)]
        if moves:  # the state timeline, exact: from the transitions (READY lasts 0 ticks)
            self._safety_state = self._state_changes(
                CONTROLLER_STATE, self._safety_state, [r[7]["tick"] for r in moves],
                [r[7]["t_s"] for r in moves], [r[6] for r in moves],
                [r[7]["state"] for r in moves])

    # ------------------------------------------------------------------ common
    def _pick(self, stream: str, count: int) -> slice:
        """The rows of a batch of ``count`` to keep: every stride-th row of the stream."""
        seen = self._seen.get(stream, 0)
        self._seen[stream] = seen + count
        return slice((-seen) % self.stride, count, self.stride)

    @staticmethod
    def _event_row(e: dict, k: int | None = None, t: float | None = None) -> tuple:
        """``(_, kind, text, tick, t_s, at, wall, data, level)``; a missing tick or time is
        the one of its ``at`` (``k``, ``t``)."""
        return (None, e["kind"], e["text"], e["tick"] if e["tick"] is not None else k,
                e["t_s"] if e["t_s"] is not None else t, e["at"], e["wall_s"], e["data"],
                e["level"])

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
        if len(values):
            self.rec.send_columns(entity, indexes=idx,
                                  columns=self.rr.Scalars.columns(scalars=values))
            self.rows_seen += len(values)

    def _wire(self, entity: str, ticks, sim_s, wall_s, raw: list) -> None:
        """Frames byte-exact: the bytes sent, or the received frame re-encoded."""
        import pyarrow as pa

        if not raw:
            return
        self.rec.send_columns(entity, indexes=self._idx(ticks, sim_s, wall_s),
                              columns=self.rr.AnyValues.columns(
                                  frame=pa.array(raw, type=pa.binary()),
                                  row=self._row_numbers(entity, len(raw))))

    def _send_events(self, rows: list) -> None:
        """Event rows ``(_, kind, text, tick, t_s, at, wall, data, level)``."""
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


# ---------------------------------------------------------------- whole parts
def convert_raw(log: RAW.RawLog, rec: Any) -> dict:
    """Log every record of the raw part ``log`` into ``rec``: what it held (``end``: the
    end record, None for a part cut short; ``last_t_s``; ``truncated_records``)."""
    conv = PartConverter(log.header, rec)
    conv.static()
    rec.flush(timeout_sec=5.0)   # the static entries first in the file (as the parts had them)
    end = None
    last_t = None
    for chunk in RAW.read_chunks(log):
        conv.feed(chunk)
        ends = chunk.tails.get(RAW.END)
        if ends:
            end = ends[-1]
        for kind in (RAW.TICK, RAW.TICK_DUTY, RAW.STATE):
            if kind in chunk.fixed and len(chunk.fixed[kind]):
                t = float(chunk.fixed[kind]["t_s"].max())
                last_t = t if last_t is None else max(last_t, t)
    conv.finish()
    if end is not None:
        conv.end(end)
    return {"end": end, "last_t_s": last_t, "truncated_records": log.truncated_records,
            "role": log.role}


def convert_to_rrd(path: Path, out: Path) -> dict:
    """The raw part ``path`` as a rerun file ``out`` of its own (its recording id, no
    blueprint): what :func:`convert_raw` says about it."""
    import rerun as rr

    log = RAW.open_raw(path)
    rec = rr.RecordingStream(APP_ID, recording_id=log.header["recording_id"],
                             send_properties=False)
    rec.save(str(out))
    try:
        info = convert_raw(log, rec)
        rec.flush(timeout_sec=5.0)
    finally:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rec.disconnect()
    return info


# ---------------------------------------------------------------- live viewer
class LiveFeed:
    """The live viewer of a recording program: what the writer thread has written, parsed
    back and converted (every :data:`LIVE_STRIDE`-th telemetry row, no wire frames), sent
    to ``url`` at most every :data:`LIVE_PERIOD_S`. Runs in the writer thread."""

    def __init__(self, header: dict, url: str, on_error: Callable[[str, BaseException], None],
                 sink: Any = None):
        import rerun as rr

        self.rr = rr
        self.on_error = on_error
        self.log = RAW.RawLog(None, header, RAW.layouts(header["role"], int(header["n"])), 0)
        self.rec = rr.RecordingStream(APP_ID, recording_id=header["recording_id"])
        self._buf: list = []
        self._last = 0.0
        self.failed = False
        try:
            self.rec.set_sinks(sink if sink is not None else rr.GrpcSink(url))
            self.rec.send_blueprint(blueprint(int(header["n"])), make_active=False,
                                    make_default=True)
            self.conv = PartConverter(header, self.rec, stride=LIVE_STRIDE)
            self.conv.static()
        except (OSError, RuntimeError) as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        self.failed = True
        self.rr.unregister_shutdown()
        self.on_error("streaming to the viewer", exc)

    def feed(self, views: list) -> None:
        if self.failed:
            return
        self._buf += [bytes(v) for v in views]
        now = time.monotonic()
        if now - self._last < LIVE_PERIOD_S:
            return
        self._last = now
        self.send()

    def send(self) -> None:
        data, self._buf = b"".join(self._buf), []
        if not data:
            return
        chunk, _ = RAW.parse(self.log, data)
        try:
            self.conv.feed(chunk)
            self.rec.flush(timeout_sec=5.0)
        except (OSError, RuntimeError) as exc:
            self._fail(exc)

    def close(self) -> None:
        if self.failed:
            return
        self.send()
        try:
            self.conv.finish()
            self.rec.flush(timeout_sec=5.0)
            self.rec.disconnect()
        except (OSError, RuntimeError) as exc:
            self._fail(exc)
