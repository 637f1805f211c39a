"""The raw log: what a recording program writes while it runs (docs/recording.md, "The raw
log"). The control threads append fixed-size binary records to a preallocated block
(``struct.pack_into`` for the scalars, ``np.concatenate(..., out=)`` for the vectors); a
writer thread hands the filled part of the block to ``os.write`` every flush interval. No
rerun, no Arrow, no compression on the way: the conversion to rerun happens after the
session (:mod:`hil_recording.convert`).

File::

    0   8 bytes   magic b"HILRAW\\r\\n"
    8   u32       format version (1)
    12  u32       header length H (bytes, a multiple of 8)
    16  H bytes   header: UTF-8 JSON (role, n, wire, period, recording id, static entries,
                  and the record layouts: kind -> name, fields [name, dtype, count, unit],
                  tail), padded with spaces
    ...           records

Record: ``u16 kind, u16 0, u32 length`` (little-endian), then ``length`` payload bytes (the
layout's fixed fields, then for a layout with a tail its bytes or its UTF-8 JSON), then zero
padding to a multiple of 8 bytes. Every field is 8 bytes wide (``<i8``/``<f8``), so every
record, and every vector inside it, is 8-byte aligned. A record cut off by a kill is ignored
(and counted) when the log is read.
"""

from __future__ import annotations

import functools
import json
import os
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

MAGIC = b"HILRAW\r\n"
VERSION = 1
FILE_HEADER = struct.Struct("<8sII")
REC_HEADER = struct.Struct("<HHI")
BLOCK_BYTES = 1 << 20          # one preallocated block: ~0.8 s of both streams at 1 kHz
MAX_PENDING_BLOCKS = 64        # beyond this unwritten backlog telemetry records are dropped

# record kinds (the ids are the wire-level kind numbers of the format)
TICK, TICK_DUTY, STATE, STATE_SENT, COMMAND_RECEIVED, STATE_RECEIVED, COMMAND_SENT, ARM, \
    EVENT, END = range(1, 11)
TELEMETRY_KINDS = (TICK, STATE, ARM)   # what may be dropped when the writer falls behind


@dataclass(frozen=True)
class Layout:
    """One record kind: its fixed fields ``(name, dtype, count, unit)`` (dtype ``<i8`` or
    ``<f8``; count > 1: a vector), and ``tail`` (``None``, ``"bytes"`` or ``"json"``)."""

    kind: int
    name: str
    fields: tuple
    tail: str | None = None

    @functools.cached_property
    def fixed_bytes(self) -> int:
        return 8 * sum(count for _, _, count, _ in self.fields)

    @property
    def dtype(self) -> np.dtype:
        return np.dtype([(name, dt, (count,)) if count > 1 else (name, dt)
                         for name, dt, count, _ in self.fields])

    def scalar_struct(self) -> struct.Struct:
        """The record header and the leading scalar fields (vectors follow them)."""
        fmt = "<HHI"
        for _, dt, count, _ in self.fields:
            if count > 1:
                break
            fmt += "q" if dt == "<i8" else "d"
        return struct.Struct(fmt)

    def size(self, tail_bytes: int = 0) -> int:
        """Bytes on disk of one record (header, payload, padding)."""
        return REC_HEADER.size + _pad8(self.fixed_bytes + tail_bytes)

    @functools.cached_property
    def packer(self) -> "Packer":
        """What a producer needs to pack one record of this layout (fixed part)."""
        st = self.scalar_struct()
        return Packer(self.kind, st, self.size(), st.size >> 3)

    def describe(self) -> dict:
        return {"name": self.name, "fields": [list(f) for f in self.fields], "tail": self.tail}


@dataclass(frozen=True)
class Packer:
    """``st`` packs the record header and the scalars; a fixed record is ``size`` bytes
    (length ``size - 8``); its first vector starts ``vec`` float64s into the record."""

    kind: int
    st: struct.Struct
    size: int
    vec: int


def _pad8(k: int) -> int:
    return (k + 7) & ~7


def _i(name: str, unit: str = "") -> tuple:
    return (name, "<i8", 1, unit)


def _f(name: str, unit: str = "", count: int = 1) -> tuple:
    return (name, "<f8", count, unit)


def layouts(role: str, n: int, wire_state_bytes: int = 0, wire_command_bytes: int = 0) -> dict:
    """kind -> :class:`Layout` of the records ``role`` writes (``n`` joints)."""
    when = (_f("t_s", "s"), _f("wall_s", "s since the epoch"))
    event = Layout(EVENT, "event", (), "json")
    end = Layout(END, "end", (), "json")
    if role == "controller":
        tick_head = (_i("k", "tick"), *when, _i("frame_row", "row"), _i("enable", "0/1"),
                     _i("sampled", "0/1"), _i("stale_ticks", "count"), _f("lateness", "s"),
                     _f("compute", "s"), _f("rtt", "s"))
        frame_head = (_i("at", "tick row"), _f("wall_s", "s since the epoch"))
        hdr = (_i("seq"), _i("ack"), _f("sim_time_s", "s"), _i("flags"))
        out = [Layout(TICK, "tick", tick_head + (
                   _f("vec", "duty 1, counts, q rad, qd rad/s, q_ref rad, qd_ref rad/s, "
                      "tau_cmd N m, q_fb rad (n each)", 8 * n),)),
               Layout(TICK_DUTY, "tick_duty", tick_head + (_f("duty", "1", n),)),
               Layout(STATE_RECEIVED, "state_received", frame_head + hdr + (
                   _f("q_rad", "rad", n), _f("tau_nm", "N m", n))),
               Layout(COMMAND_SENT, "command_sent", frame_head, "bytes")]
    elif role == "plant":
        head = (_i("tick", "sample"), *when)
        out = [Layout(STATE, "state", head + (_i("drives_enabled", "0/1"), _i("braked", "0/1"),
                                              _f("values", "q rad, qd rad/s, tau N m, friction "
                                                 "N m, current A, temperature degC (n each)",
                                                 6 * n))),
               Layout(STATE_SENT, "state_sent", head, "bytes"),
               Layout(COMMAND_RECEIVED, "command_received", head + (
                   _i("seq"), _i("ack"), _f("sim_time_s", "s"), _i("flags"),
                   _f("duty", "1", n))),
               Layout(ARM, "arm", head + (_f("points", "m (x, y, z of each link frame "
                                                      "origin, n + 1)", 3 * (n + 1)),))]
    else:
        out = []
    return {lay.kind: lay for lay in out + [event, end]}


# ---------------------------------------------------------------- writing
class RawLogWriter:
    """The buffer and the writer thread of one raw log.

    The producers (the control threads) hold :attr:`lock` while they pack one record into
    :attr:`buf` at :attr:`off` and then advance :attr:`off` (see :meth:`room`); the writer
    thread takes the filled blocks under the same lock (a swap, microseconds) and writes
    them with ``os.write`` outside it, every ``flush_interval_s``.

    ``sink(fd_or_none, blocks)``: ``fd`` may be None (no file: a live viewer only).
    ``on_written(blocks)`` is called in the writer thread after each successful write (the
    live viewer's feed); ``on_error(what, exc)`` once when a write fails (the log then keeps
    nothing more).
    """

    def __init__(self, path: Path | None, header: dict, *, flush_interval_s: float,
                 on_error: Callable[[str, BaseException], None],
                 on_written: Callable[[list], None] | None = None,
                 mark: Callable[[], Any] = lambda: None,
                 before_take: Callable[[], None] = lambda: None, name: str = "record") -> None:
        self.path = path
        self.flush_interval_s = flush_interval_s
        self.lock = threading.Lock()
        self._on_error = on_error
        self._on_written = on_written
        self._mark = mark
        self._before_take = before_take
        self.marked = None            # mark() of the last block known to be written
        self.bytes_written = 0
        self.failed = False
        self.behind = False           # MAX_PENDING_BLOCKS blocks wait: drop telemetry
        self.pending_blocks = 0       # full blocks waiting for the writer
        self._full: list = []
        self._spare: list = []
        self.buf, self.f64 = self._block()
        self.off = 0
        self.cap = len(self.buf)      # (producers: ``off + size > cap`` -> :meth:`room`)
        self.fd: int | None = None
        self._stop = threading.Event()
        if path is not None:
            try:
                self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            except OSError as exc:
                self._fail("opening the part", exc)
        if not self.failed:
            self._write_now([encode_header(header)], "writing the session header")
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    @staticmethod
    def _block() -> tuple:
        buf = bytearray(BLOCK_BYTES)
        return buf, np.frombuffer(buf, dtype=np.float64)

    # ------------------------------------------------------------------ producers
    def room(self, size: int) -> int:
        """(Lock held.) The offset where a record of ``size`` bytes goes: :attr:`off`, or 0
        in a fresh block when this one is full (the full one waits for the writer)."""
        if self.off + size <= self.cap:
            return self.off
        if self.off:
            self._full.append((self.buf, self.f64, self.off))
            self.pending_blocks = len(self._full)
            self.behind = self.pending_blocks >= MAX_PENDING_BLOCKS
        self.buf, self.f64 = self._spare.pop() if self._spare else self._block()
        if size > len(self.buf):   # a huge event: a block of its own
            self.buf = bytearray(_pad8(size))
            self.f64 = np.frombuffer(self.buf, dtype=np.float64)
        self.off = 0
        self.cap = len(self.buf)
        return 0

    def append_tail(self, layout: Layout, fixed: tuple, tail: bytes) -> None:
        """Append a record of ``layout`` (scalar fields only) with a variable tail."""
        st = layout.packer.st
        length = layout.fixed_bytes + len(tail)
        size = 8 + ((length + 7) & ~7)
        with self.lock:
            if self.failed:
                return
            off = self.off
            if off + size > self.cap:
                off = self.room(size)
            st.pack_into(self.buf, off, layout.kind, 0, length, *fixed)
            start = off + st.size
            self.buf[start:start + len(tail)] = tail
            pad = off + size - (start + len(tail))
            if pad:
                self.buf[start + len(tail):off + size] = bytes(pad)
            self.off = off + size

    # ------------------------------------------------------------------ writer thread
    def _run(self) -> None:
        """Writes on absolute deadlines: nothing stays unwritten much longer than one
        interval (plus the write itself)."""
        interval = self.flush_interval_s
        next_t = time.monotonic() + interval
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            self.drain()
            next_t = max(next_t + interval, time.monotonic())

    def take(self) -> tuple[list, Any]:
        """Swap out everything appended so far: (blocks [(buf, f64, used)], mark)."""
        with self.lock:
            blocks = self._full
            if self.off:
                blocks.append((self.buf, self.f64, self.off))
                self.buf, self.f64 = self._spare.pop() if self._spare else self._block()
                self.off = 0
                self.cap = len(self.buf)
            self._full = []
            self.pending_blocks = 0
            self.behind = False
            mark = self._mark()
        return blocks, mark

    def drain(self, what: str = "flushing a batch") -> None:
        try:
            self._before_take()
        except Exception:  # a recording bug must never take the program down
            import logging
            logging.getLogger("record").exception("recording: preparing a write failed")
        blocks, mark = self.take()
        if not blocks:
            if not self.failed:
                self.marked = mark
            return
        views = [memoryview(b)[:used] for b, _, used in blocks]
        ok = self._write_now(views, what)
        for buf, f64, _ in blocks:
            if len(buf) == BLOCK_BYTES and len(self._spare) < 2:
                self._spare.append((buf, f64))
        if ok:
            self.marked = mark
            if self._on_written is not None:
                try:
                    self._on_written(views)
                except Exception:  # a live-viewer bug must never stop the file
                    import logging
                    logging.getLogger("record").exception("recording: the live viewer feed failed")

    def _write_now(self, views: list, what: str) -> bool:
        if self.failed:
            return False
        if self.fd is None:
            return True
        try:
            for v in views:
                self.write_bytes(self.fd, v)
                self.bytes_written += len(v)
        except (OSError, RuntimeError) as exc:   # (RuntimeError: what a sink may raise)
            self._fail(what, exc)
            return False
        return True

    @staticmethod
    def write_bytes(fd: int, data: memoryview) -> None:
        """``os.write`` until all of ``data`` is written (a short write is retried)."""
        while len(data):
            k = os.write(fd, data)
            data = data[k:]

    def _fail(self, what: str, exc: BaseException) -> None:
        if self.failed:
            return
        self.failed = True
        with self.lock:
            self._full, self.pending_blocks, self.behind = [], 0, False
            self.off = 0
        self._stop.set()
        self._on_error(what, exc)

    def stop(self) -> None:
        """Stop the writer thread (what is appended stays for :meth:`close`)."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=10.0)

    def close(self, final: list[tuple[Layout, tuple, bytes]] = ()) -> None:
        """Stop the thread, write what is left and the ``final`` records, close the file."""
        self.stop()
        for layout, fixed, tail in final:
            self.append_tail(layout, fixed, tail)
        self.drain()   # what is left and the final records: one write
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError as exc:
                self._fail("closing the file", exc)
            self.fd = None

    def unwritten_bytes(self) -> int:
        with self.lock:
            return self.off + sum(used for _, _, used in self._full)


def encode_header(header: dict) -> bytes:
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (_pad8(len(text)) - len(text))
    return FILE_HEADER.pack(MAGIC, VERSION, len(text)) + text


def json_tail(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), default=json_default).encode()


def json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    return str(obj)


# ---------------------------------------------------------------- reading
class RawLogError(ValueError):
    """Not a raw log, or a header that cannot be read; the message says which file."""


def is_raw_log(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


@dataclass
class RawChunk:
    """The records of one stretch of a raw log: ``fixed[kind]`` a structured array (the
    layout's dtype), ``tails[kind]`` the tails (bytes, or decoded JSON) in record order."""

    fixed: dict = field(default_factory=dict)
    tails: dict = field(default_factory=dict)
    order: dict = field(default_factory=dict)    # kind -> index of each record in the chunk


@dataclass
class RawLog:
    path: Path | None
    header: dict
    layouts: dict
    data_start: int
    truncated_records: int = 0     # a record cut short at the end of the file (killed)
    truncated_bytes: int = 0
    unknown_records: int = 0

    @property
    def role(self) -> str:
        return self.header["role"]


def open_raw(path: Path) -> RawLog:
    """The header of the raw log at ``path`` (its records: :func:`read_chunks`)."""
    with open(path, "rb") as f:
        head = f.read(FILE_HEADER.size)
        if len(head) < FILE_HEADER.size or head[:len(MAGIC)] != MAGIC:
            raise RawLogError(f"{path} is not a hil raw log (no {MAGIC!r} at its start)")
        _, version, hlen = FILE_HEADER.unpack(head)
        if version != VERSION:
            raise RawLogError(f"{path} is a raw log of format version {version}; this build "
                              f"reads version {VERSION}")
        text = f.read(hlen)
    if len(text) < hlen:
        raise RawLogError(f"{path}: the raw log's header is cut short ({len(text)} of {hlen} "
                          "bytes): the program was killed before it wrote anything")
    try:
        header = json.loads(text)
    except ValueError as exc:
        raise RawLogError(f"{path}: the raw log's header is not JSON ({exc})") from None
    lays = {int(k): Layout(int(k), v["name"], tuple(tuple(f) for f in v["fields"]), v["tail"])
            for k, v in header["records"].items()}
    return RawLog(path, header, lays, FILE_HEADER.size + hlen)


def read_chunks(log: RawLog, chunk_bytes: int = 16 << 20):
    """The records of ``log``, a :class:`RawChunk` per ``chunk_bytes`` read; a record cut
    off at the end of the file is counted (``log.truncated_records``) and skipped."""
    with open(log.path, "rb") as f:
        f.seek(log.data_start)
        rest = b""
        while True:
            data = f.read(chunk_bytes)
            at_end = len(data) < chunk_bytes
            data = rest + data
            chunk, used = parse(log, data)
            rest = data[used:]
            yield chunk
            if at_end:
                break
    if rest:
        log.truncated_records += 1
        log.truncated_bytes = len(rest)


def parse(log: RawLog, data: bytes) -> tuple[RawChunk, int]:
    """The complete records at the start of ``data``: (chunk, bytes used)."""
    pos, end = 0, len(data)
    offsets: dict[int, list] = {}
    unpack = REC_HEADER.unpack_from
    hsize = REC_HEADER.size
    index = 0
    while pos + hsize <= end:
        kind, _, length = unpack(data, pos)
        size = hsize + _pad8(length)
        if pos + size > end:
            break
        offsets.setdefault(kind, []).append((pos + hsize, length, index))
        pos += size
        index += 1
    chunk = RawChunk()
    raw = np.frombuffer(data, dtype=np.uint8)
    for kind, items in offsets.items():
        lay = log.layouts.get(kind)
        if lay is None:
            log.unknown_records += len(items)
            continue
        fb = lay.fixed_bytes
        chunk.order[kind] = np.fromiter((i for _, _, i in items), dtype=np.int64,
                                        count=len(items))
        if fb:
            starts = np.fromiter((s for s, _, _ in items), dtype=np.int64, count=len(items))
            rows = raw[starts[:, None] + np.arange(fb)]
            chunk.fixed[kind] = rows.view(lay.dtype).reshape(len(items))
        if lay.tail is not None:
            tails = [bytes(data[s + fb:s + length]) for s, length, _ in items]
            if lay.tail == "json":
                tails = [json.loads(t) for t in tails]
            chunk.tails[kind] = tails
    return chunk, pos
