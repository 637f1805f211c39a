"""Reading a session record back: numpy arrays per stream, events, static data, and whether
the recording was cut short (a process killed before it closed its part) and when.

    rec = read_session("s.rrd")          # the merged file, or its parts s.plant.raw, ...
    rec.series["plant/q"].values         # (N, n)
    rec.wire[WIRE_COMMAND_SENT].frames   # list of bytes, byte-exact
    rec.cut_short, rec.last_time_s("controller")

The layout (entity names, columns) is :mod:`hil_recording.writer`'s; nothing else is assumed.
A raw part (:mod:`hil_recording.rawlog`, what the programs write) is converted to rerun
first (into a temporary file) and read like any part; one without its end record (SIGKILL)
reads up to its last complete record, and a record cut off at its end is counted
(``truncated_records``). A rerun part without its footer still reads, up to its last
complete message.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import hil_recording as R
from hil_recording.writer import RecordError

_MSG_HEADER = struct.Struct("<QQ")
_FILE_HEADER_BYTES = 12


@dataclass
class Series:
    """An (N, width) Scalars entity with its three timelines."""

    tick: np.ndarray
    sim_time_s: np.ndarray
    wall_time_s: np.ndarray
    values: np.ndarray


@dataclass
class Columns:
    """An AnyValues entity (wire frames, controller ticks): timelines + named columns."""

    tick: np.ndarray
    sim_time_s: np.ndarray
    wall_time_s: np.ndarray
    cols: dict

    def __len__(self) -> int:
        return len(self.tick)

    def __getitem__(self, name: str) -> Any:
        return self.cols[name]

    @property
    def frames(self) -> list[bytes]:
        return self.cols["frame"]


@dataclass
class RecordedEvent:
    role: str
    kind: str
    text: str
    level: str
    tick: int
    sim_time_s: float
    wall_time_s: float
    at: int
    row: int
    data: Any


@dataclass
class SessionRecording:
    paths: list
    recording_id: str
    info: dict = field(default_factory=dict)           # role -> info dict
    end: dict = field(default_factory=dict)            # role -> end marker (clean close)
    config_text: dict = field(default_factory=dict)    # role -> TOML
    urdf: dict = field(default_factory=dict)           # role -> URDF text
    series: dict = field(default_factory=dict)         # entity -> Series
    columns: dict = field(default_factory=dict)        # entity -> Columns
    events: list = field(default_factory=list)         # RecordedEvent, per role in recorded order
    no_footer: list = field(default_factory=list)      # files without a footer (killed)
    truncated: list = field(default_factory=list)      # files cut mid-message (mid-record)
    truncated_records: dict = field(default_factory=dict)   # raw part -> records cut off

    @property
    def roles(self) -> list[str]:
        return [r for r in R.ROLES if r in self.info]

    @property
    def wire(self) -> dict:
        return {k: v for k, v in self.columns.items() if k.startswith("wire/")}

    @property
    def ticks(self) -> Columns | None:
        """controller/tick as named columns: ``t_s``, ``frame_row``, ``enable``, ``sampled``,
        ``stale_ticks``, ``lateness``, ``compute``, ``rtt`` (N,) and ``duty`` (N, n)."""
        first = self.series.get(R.TICK_BLOCKS[0].name)
        if first is None:
            return None
        cols = {}
        for b in R.TICK_BLOCKS:
            v = self.series[b.name].values
            cols[b.name.rsplit("/", 1)[1]] = v[:, 0] if b.names is not None else v
        for name in ("frame_row", "stale_ticks"):
            cols[name] = cols[name].astype(np.int64)
        for name in ("enable", "sampled"):
            cols[name] = cols[name] != 0
        return Columns(first.tick, first.sim_time_s, first.wall_time_s, cols)

    @property
    def hil_end(self) -> dict | None:
        return self.end.get(R.HIL)

    @property
    def cut_short_roles(self) -> list[str]:
        """Roles whose part never wrote its end marker: the process died mid-session."""
        return [r for r in self.roles if r not in self.end]

    @property
    def cut_short(self) -> bool:
        return bool(self.cut_short_roles or self.no_footer)

    def role_entities(self, role: str) -> list:
        """Every timed stream ``role`` wrote (blocks are named after their role)."""
        out = []
        for name, s in list(self.series.items()) + list(self.columns.items()):
            owner = R.ENTITY_ROLE.get(name) or name.split("/", 1)[0]
            if owner == role:
                out.append(s)
        return out

    def last_time_s(self, role: str) -> float | None:
        """The latest simulated time recorded by ``role`` (None: nothing timed)."""
        times = [float(s.sim_time_s.max()) for s in self.role_entities(role) if len(s.tick)]
        times += [e.sim_time_s for e in self.events if e.role == role]
        return max(times) if times else None

    def last_wall_s(self, role: str) -> float | None:
        times = [float(s.wall_time_s.max()) for s in self.role_entities(role) if len(s.tick)]
        times += [e.wall_time_s for e in self.events if e.role == role]
        return max(times) if times else None

    def role_events(self, role: str, kind: str | None = None) -> list[RecordedEvent]:
        return [e for e in self.events if e.role == role and (kind is None or e.kind == kind)]

    @property
    def config(self):
        """The effective config the session ran with (the controller's copy first)."""
        from hil_config.schema import loads

        for role in (R.CONTROLLER, R.PLANT, R.PROXY):
            if self.config_text.get(role):
                return loads(self.config_text[role], source=f"the recorded {role} config")
        raise RecordError("the recording holds no configuration (session/<role>/config)")


# ---------------------------------------------------------------- public API
def session_files(path: str | Path) -> list[Path]:
    """The files that make up the session at ``path``: the file itself (merged) or, when it
    does not exist, its part files (``s.plant.raw``, ``s.controller.raw``, ...)."""
    path = Path(path)
    if path.is_dir():
        raise RecordError(f"{path} is a directory; give the session .rrd file")
    if path.exists():
        return [path]
    parts = R.existing_parts(path)
    if parts:
        return parts
    raise RecordError(f"{path}: no such recording (and no part files "
                      f"{R.part_path(path, R.PLANT).name}, {R.part_path(path, R.CONTROLLER).name}"
                      " next to it); record one with hil up --record PATH")


def read_session(path_or_paths: str | Path | list) -> SessionRecording:
    """Read a session (a merged file, its parts, or an explicit list of part files)."""
    if isinstance(path_or_paths, (list, tuple)):
        files = [Path(p) for p in path_or_paths]
    else:
        files = session_files(path_or_paths)
    out = SessionRecording(paths=files, recording_id="")
    grouped: dict[str, list] = {}
    with tempfile.TemporaryDirectory(prefix="hil-raw-") as tmp:
        for i, f in enumerate(files):
            for chunk in _file_chunks(f, out, Path(tmp) / f"part{i}.rrd"):
                grouped.setdefault(chunk[0], []).append(chunk[1:])
    for entity, items in grouped.items():
        _ingest(out, entity, items)
    out.events.sort(key=lambda e: (R.ROLES.index(e.role) if e.role in R.ROLES else 9, e.row))
    if not out.info:
        raise RecordError(f"{', '.join(map(str, files))}: not a hil session recording (no "
                          "session/<role>/info entry); was it written by hil up --record?")
    return out


# ---------------------------------------------------------------- internals
def _file_chunks(path: Path, out: SessionRecording, tmp: Path):
    """The chunks of a rerun file, or of a raw part converted into ``tmp``."""
    from hil_recording import rawlog as RAW
    from hil_recording.convert import convert_to_rrd

    # a raw part is known by its magic; a .raw file without it is a damaged part, and says
    # so (reading it as rerun would say "not an RRD file", which it is not meant to be)
    if not path.exists() or not (RAW.is_raw_log(path) or path.suffix == ".raw"):
        yield from _chunks(path, out)
        return
    try:
        info = convert_to_rrd(path, tmp)
    except RAW.RawLogError as exc:
        raise RecordError(str(exc)) from None
    if info["end"] is None:
        out.no_footer.append(path)
    if info["truncated_records"]:
        out.truncated.append(path)
        out.truncated_records[path] = info["truncated_records"]
    # the batches are read now: the temporary file goes when read_session returns
    yield from list(_read_copy(tmp, path, out))


def _read_copy(tmp: Path | str, path: Path, out: SessionRecording):
    """The batches of ``tmp``, a readable rerun copy of ``path`` (converted or cut)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reader = RrdReader(tmp)
        stores = reader.recordings()
        for store in stores:
            out.recording_id = out.recording_id or store.recording_id
        yield from _batches(_stream(reader, stores, path))


def _chunks(path: Path, out: SessionRecording):
    """(entity, is_static, record batch) of every chunk of one file."""
    from rerun.chunk import RrdReader

    if not path.exists():
        raise RecordError(f"{path}: no such file")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            reader = RrdReader(path)
            stores = reader.recordings()
        if any("no footer" in str(w.message) for w in caught):
            out.no_footer.append(path)
        stream = _stream(reader, stores, path)
    except RuntimeError as exc:
        if "exceeds file size" not in str(exc) and "unexpected end" not in str(exc).lower():
            raise RecordError(f"{path} is not a readable rerun recording: {_first_line(exc)}") from None
        yield from _truncated(path, out)
        return
    for store in stores:
        out.recording_id = out.recording_id or store.recording_id
    yield from _batches(stream)


def _stream(reader, stores, path: Path):
    if not stores:
        raise RecordError(f"{path} holds no rerun recording (only blueprints?)")
    streams = [reader.stream(store=s) for s in stores if s.application_id == R.APP_ID]
    if not streams:
        raise RecordError(f"{path} is a rerun recording of application "
                          f"{stores[0].application_id!r}, not a hil session")
    if len(streams) == 1:
        return streams[0]
    from rerun.chunk import LazyChunkStream

    return LazyChunkStream.merge(*streams)


def _batches(stream):
    for chunk in stream:
        ent = chunk.entity_path
        yield ent[1:] if ent.startswith("/") else ent, chunk.is_static, chunk.to_record_batch()


def _truncated(path: Path, out: SessionRecording):
    """A file cut in the middle of a message (killed while writing): read a copy of it up
    to the last complete message."""
    data = path.read_bytes()
    pos = _FILE_HEADER_BYTES
    while pos + _MSG_HEADER.size <= len(data):
        _, length = _MSG_HEADER.unpack_from(data, pos)
        if pos + _MSG_HEADER.size + length > len(data):
            break
        pos += _MSG_HEADER.size + length
    fd, tmp = tempfile.mkstemp(suffix=".rrd")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data[:pos])
        out.truncated.append(path)
        if path not in out.no_footer:
            out.no_footer.append(path)
        yield from _read_copy(tmp, path, out)
    except RuntimeError as exc:
        raise RecordError(f"{path} is damaged beyond its last complete message: "
                          f"{_first_line(exc)}") from None
    finally:
        os.unlink(tmp)


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def _table(batches: list):
    import pyarrow as pa

    tables = [pa.Table.from_batches([b]) for b in batches]
    return pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]


def _flat(col, width: int | None = None) -> Any:
    """A list<...> column with one list per row -> flat numpy (N,) or (N, width)."""
    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    values = arr.flatten()
    n = len(arr)
    try:
        v = values.to_numpy(zero_copy_only=False)
    except Exception:
        v = np.array(values.to_pylist())
    if width is None:
        width = len(v) // n if n else 0
    if width == 1 or n == 0:
        return v if width == 1 else v.reshape(0, width)
    return v.reshape(n, width)


def _strings(col) -> list:
    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    return arr.flatten().to_pylist()


def _times(table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import pyarrow as pa

    def col(name: str, scale: float) -> np.ndarray:
        if name not in table.column_names:
            return np.zeros(table.num_rows)
        c = table.column(name).cast(pa.int64())
        return c.to_numpy().astype(np.float64) * scale

    tick = (table.column(R.TICK).to_numpy().astype(np.int64) if R.TICK in table.column_names
            else np.zeros(table.num_rows, dtype=np.int64))
    return tick, col(R.SIM_TIME, 1e-9), col(R.WALL_TIME, 1e-9)


def _joints(blocks: tuple, width: int) -> int:
    """n from the width of a packed entity: width = n * per_joint + fixed."""
    per_joint = sum(1 for b in blocks if b.names is None)
    fixed = sum(len(b.names) for b in blocks if b.names is not None)
    if per_joint == 0 or (width - fixed) % per_joint:
        raise RecordError(f"a packed entity of width {width} does not fit the layout "
                          f"({per_joint} per-joint blocks + {fixed} columns)")
    return (width - fixed) // per_joint


def _ingest(out: SessionRecording, entity: str, items: list) -> None:
    static = [b for is_static, b in items if is_static]
    temporal = [b for is_static, b in items if not is_static]
    if entity.startswith("session/"):
        _, role, what = (entity.split("/") + ["", ""])[:3]
        for b in static:
            names = b.schema.names
            if "TextDocument:text" in names:
                text = _strings(b.column("TextDocument:text"))[0]
                (out.config_text if what == "config" else out.urdf)[role] = text
            elif "json" in names:
                data = json.loads(_strings(b.column("json"))[0])
                if what == "info":
                    out.info[role] = data
                elif what == "end":
                    out.end[role] = data
        return
    if not temporal:
        return
    table = _table(temporal)
    names = table.column_names
    tick, sim, wall = _times(table)
    if entity.startswith("events/"):
        role = entity.split("/", 1)[1]
        kinds = _strings(table.column("kind"))
        texts = _strings(table.column("TextLog:text"))
        levels = _strings(table.column("TextLog:level"))
        datas = _strings(table.column("json"))
        ats = _flat(table.column("at"), 1)
        rows = _flat(table.column("row"), 1)
        for i in range(table.num_rows):
            out.events.append(RecordedEvent(role, kinds[i], texts[i], levels[i], int(tick[i]), float(sim[i]),
                                    float(wall[i]), int(ats[i]), int(rows[i]),
                                    json.loads(datas[i]) if datas[i] else None))
        return
    if "Scalars:scalars" in names:
        values = _flat(table.column("Scalars:scalars"))
        if values.ndim == 1:
            values = values.reshape(-1, 1)
        order = np.argsort(tick, kind="stable")
        tick, sim, wall, values = tick[order], sim[order], wall[order], values[order]
        blocks = R.PACKED.get(entity)
        if blocks is None:
            out.series[entity] = Series(tick, sim, wall, values)
            return
        n = _joints(blocks, values.shape[1])
        for name, sl in R.block_slices(blocks, n).items():
            out.series[name] = Series(tick, sim, wall, values[:, sl])
        return
    if "StateChange:state" in names:
        out.columns[entity] = Columns(tick, sim, wall, {"state": _strings(
            table.column("StateChange:state"))})
        return
    if "Points3D:positions" in names:
        col = table.column("Points3D:positions").combine_chunks()
        pts = _flat(col.flatten(), 3)
        out.columns[entity] = Columns(tick, sim, wall, {"positions": pts.reshape(
            table.num_rows, -1, 3)})
        return
    if "row" in names and entity in R.WIRE_ENTITIES.values():
        cols: dict[str, Any] = {}
        for name in names:
            if name in (R.TICK, R.SIM_TIME, R.WALL_TIME) or name.startswith("rerun."):
                continue
            c = table.column(name)
            t = c.type.value_type
            if str(t) in ("binary", "string", "large_binary", "large_string"):
                cols[name] = _strings(c)
            else:
                cols[name] = _flat(c, 1)
        order = np.argsort(cols["row"], kind="stable")
        if not np.array_equal(order, np.arange(len(order))):
            cols = {k: ([v[i] for i in order] if isinstance(v, list) else v[order])
                    for k, v in cols.items()}
            tick, sim, wall = tick[order], sim[order], wall[order]
        out.columns[entity] = Columns(tick, sim, wall, cols)
