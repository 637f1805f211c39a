"""Incremental, sans-IO decoder for both wire formats.

Feed it bytes as they arrive, in any fragmentation; pull frames out::

    dec = Decoder(FrameKind.STATE, n=6)            # raw wire, plant -> controller
    dec.feed(chunk)
    while (frame := dec.next_frame()) is not NEED_DATA:
        if frame is CLOSED:
            break
        ...

``feed(b"")`` marks the end of the stream. After that ``next_frame`` returns the frames
still buffered, then :data:`CLOSED`; a partial frame left at EOF is a
:class:`RemoteProtocolError` saying how many bytes arrived of how many expected.

Once the decoder has raised a :class:`RemoteProtocolError` it stays in that error state and
raises the same error again (the byte stream has no resynchronisation point on the raw
wire, and on the framed wire a bad CRC means the peer or the link cannot be trusted).

It buffers at most one partial frame beyond what the caller has not yet pulled out.
"""

from __future__ import annotations

import struct
import zlib
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol import errors as E
from protocol.codec import (CRC, CRC_SIZE, F32, F32_TINY, HEADER, HEADER_SIZE, HELLO, MAGIC,
                    F32_MAX, MAX_REFUSE_BYTES, VERSION, payload_size, plain_f32)
from protocol.errors import LocalProtocolError, RemoteProtocolError
from protocol.frames import (CommandFrame, FrameKind, HelloFrame, Mode, RefuseFrame, Role,
                     StateFrame, Wire)


class _Sentinel:
    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name

    def __repr__(self) -> str:
        return self.name


NEED_DATA = _Sentinel("NEED_DATA")
"""Returned by :meth:`Decoder.next_frame` when more bytes are needed."""
CLOSED = _Sentinel("CLOSED")
"""Returned by :meth:`Decoder.next_frame` after end of stream, once every frame is out."""


@dataclass(frozen=True)
class Plausibility:
    """Largest magnitudes a decoded raw-wire value may have before it is called garbage.

    No arm turns a joint 1000 rad from zero or applies 1e6 N m, and no duty is 1000x full
    scale; values beyond these are a misaligned, corrupted or byte-swapped stream.
    """

    q_abs_max_rad: float = 1e3
    tau_abs_max_nm: float = 1e6
    duty_abs_max: float = 1e3


_COMPACT_BYTES = 1 << 14


class Decoder:
    """Decode a stream of ``kind`` frames (STATE or COMMAND) for ``n`` joints.

    On the framed wire the same stream may also carry HELLO and REFUSE frames, which are
    returned as :class:`HelloFrame` / :class:`RefuseFrame`.
    """

    def __init__(self, kind: FrameKind, n: int, wire: Wire | str = Wire.RAW, *,
                 limits: Plausibility = Plausibility()) -> None:
        if kind not in (FrameKind.STATE, FrameKind.COMMAND):
            raise LocalProtocolError(f"a Decoder reads STATE or COMMAND streams, not {kind!r}")
        if not isinstance(n, (int, np.integer)) or not 1 <= n <= 255:
            raise LocalProtocolError(f"n must be a joint count in [1, 255], got {n!r}")
        self.kind = kind
        self.n = int(n)
        self.wire = Wire.parse(wire)
        self._payload = payload_size(kind, self.n)
        self._values = self._payload // 4
        if kind is FrameKind.STATE:
            self._fields = ("q_rad",) * self.n + ("tau_nm",) * self.n
            self._index = list(range(self.n)) * 2
            lim = [limits.q_abs_max_rad] * self.n + [limits.tau_abs_max_nm] * self.n
        else:
            self._fields = ("duty",) * self.n
            self._index = list(range(self.n))
            lim = [limits.duty_abs_max] * self.n
        self._limit = np.array(lim, dtype=np.float64)
        self._single = self.wire is Wire.RAW
        # the fast paths (one whole data frame buffered): the values they take as they are
        # (raw: finite, plausible, no denormal; framed: finite), and the framed header
        self._plain = plain_f32(tuple(lim) if self._single else (F32_MAX,) * self._values)
        self._framed_size = HEADER_SIZE + self._payload + CRC_SIZE
        self._framed_head = (MAGIC, VERSION, int(kind), self._payload)
        self._state = kind is FrameKind.STATE
        self._buf = bytearray()
        self._pos = 0
        self._eof = False
        self._error: RemoteProtocolError | None = None
        self._ready: deque = deque()
        self._deferred: RemoteProtocolError | None = None
        self.frames_decoded = 0
        self.bytes_consumed = 0

    # ------------------------------------------------------------------ public API
    @property
    def frame_bytes(self) -> int:
        """Size of one data frame on this wire."""
        return self._payload if self.wire is Wire.RAW else HEADER_SIZE + self._payload + CRC_SIZE

    @property
    def pending_bytes(self) -> int:
        """Bytes received but not yet returned as frames."""
        return len(self._buf) - self._pos

    @property
    def error(self) -> RemoteProtocolError | None:
        return self._error

    def skip_bad_frame(self) -> bool:
        """After a NON_FINITE error, drop that frame and leave the error state.

        Only a frame that was complete and aligned but carried NaN/Inf can be skipped (the
        stream is still in sync, so the plant can reject one bad command and keep the
        connection); every other error stays final. Returns True if the decoder resumed.
        """
        err = self._error
        if err is None or err.code != E.NON_FINITE:
            return False
        if self.wire is Wire.RAW:
            self._consume(self._payload)
            self.frames_decoded += 1
        self._error = None
        self._deferred = None
        return True

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        """Append received bytes; ``b""`` marks end of stream."""
        if self._eof:
            if data:
                raise LocalProtocolError("feed() called with data after end of stream (feed(b''))")
            return
        if not data:
            self._eof = True
            return
        self._buf += data

    def next_frame(self):
        """Return the next frame, :data:`NEED_DATA`, or :data:`CLOSED`."""
        if self._ready:
            self.frames_decoded += 1
            return self._ready.popleft()
        if self._error is not None:
            raise self._error
        if len(self._buf) - self._pos == (self._payload if self._single else self._framed_size) \
                and self._deferred is None:
            # Fast path: exactly one data frame buffered (the common case on a live link)
            # that passes every check; anything else takes the full path below.
            frame = self._one_raw() if self._single else self._one_framed()
            if frame is not None:
                return frame
        try:
            frame = self._next_raw() if self.wire is Wire.RAW else self._next_framed()
        except RemoteProtocolError as exc:
            self._error = exc
            raise
        if self._ready:
            self.frames_decoded += 1
            return self._ready.popleft()
        return frame

    def next_batch(self) -> np.ndarray:
        """Raw wire only: every complete buffered frame at once, as a float64 ``(k, m)`` array.

        ``m`` is ``2n`` for state streams (q then tau) and ``n`` for commands. Validation is
        the same as for :meth:`next_frame`; rows up to a bad frame are returned, the next
        call raises. For bulk work (replay export, throughput) where frame objects are waste.
        """
        if self.wire is not Wire.RAW:
            raise LocalProtocolError("next_batch() is for the raw wire; use next_frame() on framed")
        if self._ready:
            rows = np.array([self._row_of(f) for f in self._ready])
            self.frames_decoded += len(self._ready)
            self._ready.clear()
            return rows
        if self._error is not None:
            raise self._error
        try:
            rows = self._decode_rows()
        except RemoteProtocolError as exc:
            self._error = exc
            raise
        self.frames_decoded += rows.shape[0]
        return rows

    def _one_raw(self):
        """The one buffered raw frame if every value is plainly good (``_plain``), else
        None."""
        buf, p = self._buf, self._pos
        if self._plain.fullmatch(buf, p) is None:
            return None
        row = np.frombuffer(buf, F32, self._values, p).astype(np.float64)
        buf.clear()
        self._pos = 0
        self.bytes_consumed += self._payload
        self.frames_decoded += 1
        row.setflags(write=False)   # (0.2 us less than .flags.writeable)
        if self._state:
            return StateFrame._trusted(row[:self.n], row[self.n:])
        return CommandFrame._trusted(row)

    def _one_framed(self):
        """The one buffered framed data frame of this stream's kind if its header and CRC
        are good and its values plainly finite (``_plain``), else None."""
        buf, p = self._buf, self._pos
        head = HEADER.unpack_from(buf, p)
        end = p + HEADER_SIZE + self._payload
        if head[:4] != self._framed_head or self._plain.fullmatch(buf, p + HEADER_SIZE, end) \
                is None or zlib.crc32(buf[p:end]) != CRC.unpack_from(buf, end)[0]:
            return None
        row = np.frombuffer(buf, F32, self._values, p + HEADER_SIZE).astype(np.float64)
        buf.clear()
        self._pos = 0
        self.bytes_consumed += self._framed_size
        self.frames_decoded += 1
        row.setflags(write=False)
        _, _, _, _, flags, seq, ack, sim_time_s = head
        if self._state:
            return StateFrame._trusted(row[:self.n], row[self.n:], seq, ack, sim_time_s, flags)
        return CommandFrame._trusted(row, seq, ack, sim_time_s, flags)

    # ------------------------------------------------------------------ raw wire
    def _row_of(self, frame) -> np.ndarray:
        if self.kind is FrameKind.STATE:
            return np.concatenate((frame.q_rad, frame.tau_nm))
        return frame.duty

    def _decode_rows(self) -> np.ndarray:
        """Decode all complete raw frames in the buffer; defer an error past the good rows."""
        if self._deferred is not None:
            raise self._deferred
        size = self._payload
        avail = len(self._buf) - self._pos
        k = avail // size
        if k == 0:
            self._check_eof(avail, size)
            return np.empty((0, self._values))
        view = np.frombuffer(self._buf, F32, count=k * self._values, offset=self._pos)
        with np.errstate(invalid="ignore"):  # signalling NaNs are diagnosed below
            rows = view.astype(np.float64).reshape(k, self._values)
        del view  # release the buffer export before the bytearray is resized
        mag = np.abs(rows)
        # Fast path: every value finite and in range (NaN fails <=), and no float32
        # denormal (a byte-swap hint). Exact zeros are common and legal.
        if np.count_nonzero(mag <= self._limit) != mag.size or (
                mag.min() < F32_TINY and np.count_nonzero((mag < F32_TINY) & (mag > 0.0))):
            good = (mag <= self._limit) & ((mag >= F32_TINY) | (rows == 0.0))
            for r in np.flatnonzero(~good.all(axis=1)).tolist():
                err = self._diagnose(r, rows[r])
                if err is not None:  # None: only denormals, legal numbers
                    if r == 0:
                        raise err
                    self._deferred = err
                    rows, k = rows[:r], r
                    break
        self._consume(k * size)
        rows.flags.writeable = False
        return rows

    def _next_raw(self):
        rows = self._decode_rows()
        k = rows.shape[0]
        if k == 0:
            return CLOSED if self._eof else NEED_DATA
        n = self.n
        if self.kind is FrameKind.STATE:
            trusted = StateFrame._trusted
            for r in range(k):
                row = rows[r]
                self._ready.append(trusted(row[:n], row[n:]))
        else:
            trusted = CommandFrame._trusted
            for r in range(k):
                self._ready.append(trusted(rows[r]))
        return NEED_DATA  # never returned: _ready is non-empty

    def _diagnose(self, r: int, row: np.ndarray) -> RemoteProtocolError | None:
        """Explain why decoded frame ``r`` of the buffer failed the checks, or accept it."""
        start = self._pos + r * self._payload
        raw = bytes(self._buf[start:start + self._payload])
        with np.errstate(invalid="ignore", over="ignore"):
            swapped = np.frombuffer(raw, ">f4").astype(np.float64)
        smag = np.abs(swapped)
        swapped_ok = bool(((smag <= self._limit) & ((smag >= F32_TINY) | (swapped == 0.0))).all())
        frame_no = self.frames_decoded + len(self._ready) + r
        what = "state" if self.kind is FrameKind.STATE else "command"
        mag = np.abs(row)
        in_range = mag <= self._limit  # False for NaN too
        if swapped_ok:
            i = int(np.flatnonzero(~in_range | ((mag < F32_TINY) & (row != 0.0)))[0])
            return RemoteProtocolError(
                f"{what} frame {frame_no}: {self._fields[i]}[{self._index[i]}] decodes to "
                f"{float(row[i]):.7g} little-endian but {float(swapped[i]):.7g} big-endian; the peer seems to send "
                "big-endian (peer byte order). Simulink's legacy TCP objects default to big-endian: "
                "set the peer to little-endian (or tick 'Swap bytes')",
                code=E.BYTE_ORDER)
        if in_range.all():
            return None  # only float32 denormals: odd but legal numbers, not a swapped stream
        i = int(np.flatnonzero(~in_range)[0])
        field = f"{self._fields[i]}[{self._index[i]}]"
        if not np.isfinite(row[i]):
            return RemoteProtocolError(
                f"{what} frame {frame_no}: {field} is {float(row[i])}; frames must carry finite "
                "numbers. The peer sent NaN/Inf (a diverged model, or a corrupted or "
                "misaligned stream: check that both sides use the same joint count)",
                code=E.NON_FINITE)
        return RemoteProtocolError(
            f"{what} frame {frame_no}: {field} = {row[i]:.6g} is implausible (|x| <= "
            f"{self._limit[i]:g} expected); the stream is corrupted or misaligned: check that "
            f"both sides use n = {self.n} joints and the same wire format",
            code=E.IMPLAUSIBLE)

    # ------------------------------------------------------------------ framed wire
    def _next_framed(self):
        buf = self._buf
        avail = len(buf) - self._pos
        if avail < HEADER_SIZE:
            if avail >= 4 and self._pos == 0 and self.frames_decoded == 0:
                self._check_magic(bytes(buf[self._pos:self._pos + 4]))
            return self._at_boundary(avail, HEADER_SIZE)
        p = self._pos
        head = bytes(buf[p:p + HEADER_SIZE])
        magic, version, kind, plen, flags, seq, ack, sim_time_s = HEADER.unpack(head)
        if magic != MAGIC:
            self._check_magic(head[:4])
        if version != VERSION:
            raise RemoteProtocolError(
                f"peer speaks framed protocol version {version}, this program speaks {VERSION}; "
                "run the same release on both sides", code=E.BAD_VERSION)
        allowed = {self.kind, FrameKind.HELLO}
        if self.kind is FrameKind.STATE:
            allowed.add(FrameKind.REFUSE)
        try:
            fkind = FrameKind(kind)
        except ValueError:
            fkind = None
        if fkind not in allowed:
            names = ", ".join(sorted(k.name.lower() for k in allowed))
            raise RemoteProtocolError(
                f"frame kind byte {kind} is not valid on this stream (expected one of {names})",
                code=E.BAD_KIND)
        if fkind is FrameKind.REFUSE:
            if plen > MAX_REFUSE_BYTES:
                raise RemoteProtocolError(
                    f"refuse frame of {plen} bytes exceeds the {MAX_REFUSE_BYTES}-byte limit",
                    code=E.BAD_LENGTH)
        else:
            expected = payload_size(fkind, self.n)
            if plen != expected:
                raise RemoteProtocolError(self._length_message(fkind, plen, expected),
                                          code=E.BAD_LENGTH)
        total = HEADER_SIZE + plen + CRC_SIZE
        if avail < total:
            return self._at_boundary(avail, total)
        body = bytes(buf[p:p + HEADER_SIZE + plen])
        (crc,) = CRC.unpack_from(buf, p + HEADER_SIZE + plen)
        if zlib.crc32(body) != crc:
            raise RemoteProtocolError(
                f"CRC mismatch in {fkind.name.lower()} frame seq {seq}: computed "
                f"0x{zlib.crc32(body):08x}, frame says 0x{crc:08x}; the link corrupted the data",
                code=E.CRC)
        self._consume(total)
        payload = body[HEADER_SIZE:]
        if fkind is FrameKind.HELLO:
            n, mode, role, period = HELLO.unpack(payload)
            try:
                return HelloFrame(n, period, Mode(mode), Role(role))
            except (ValueError, E.LocalProtocolError) as exc:
                raise RemoteProtocolError(f"malformed hello frame: {exc}", code=E.BAD_LENGTH) from None
        if fkind is FrameKind.REFUSE:
            reason = payload.decode("utf-8", "replace") or "(no reason given)"
            return RefuseFrame(reason)
        values = np.array(struct.unpack(f"<{len(payload) // 4}f", payload))
        finite = np.isfinite(values)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise RemoteProtocolError(
                f"{fkind.name.lower()} frame seq {seq}: {self._fields[i]}[{self._index[i]}] is "
                f"{float(values[i])}; frames must carry finite numbers", code=E.NON_FINITE)
        values.flags.writeable = False
        self.frames_decoded += 1
        if fkind is FrameKind.STATE:
            return StateFrame._trusted(values[:self.n], values[self.n:], seq, ack, sim_time_s, flags)
        return CommandFrame._trusted(values, seq, ack, sim_time_s, flags)

    def _check_magic(self, first4: bytes) -> None:
        if first4[:2] == MAGIC:
            return
        if first4[::-1][:2] == MAGIC:
            raise RemoteProtocolError(
                "frame header arrives with every 4-byte word reversed; the peer (or the link) "
                "swaps byte order (peer byte order): set it to little-endian", code=E.BYTE_ORDER)
        raise RemoteProtocolError(
            f"expected a framed-mode header starting with magic {MAGIC!r}, got bytes "
            f"{first4.hex(' ')}; is the peer configured for --wire framed? (a raw v1 peer sends "
            "headerless float32 frames)", code=E.BAD_MAGIC)

    def _length_message(self, kind: FrameKind, plen: int, expected: int) -> str:
        if kind is FrameKind.HELLO:
            return f"hello payload has {plen} bytes, expected {expected}"
        per = 8 if kind is FrameKind.STATE else 4
        layout = "2 x n joints x float32" if kind is FrameKind.STATE else "n joints x float32"
        if plen % per == 0:
            return (f"{kind.name.lower()} frame payload has {plen} bytes, expected {expected} "
                    f"({layout} with n = {self.n}); is the peer configured for {plen // per} joints?")
        return f"{kind.name.lower()} frame payload has {plen} bytes, expected {expected} ({layout})"

    # ------------------------------------------------------------------ buffer handling
    def _consume(self, nbytes: int) -> None:
        self._pos += nbytes
        self.bytes_consumed += nbytes
        if self._pos == len(self._buf):
            self._buf.clear()
            self._pos = 0
        elif self._pos >= _COMPACT_BYTES:
            del self._buf[:self._pos]
            self._pos = 0

    def _check_eof(self, avail: int, size: int) -> None:
        if self._eof and avail:
            what = "state" if self.kind is FrameKind.STATE else "command"
            raise RemoteProtocolError(
                f"stream ended inside a {what} frame: {avail} of {size} bytes received; the "
                "peer closed mid-frame or sends frames of a different size", code=E.TRUNCATED)

    def _at_boundary(self, avail: int, size: int | None = None):
        self._check_eof(avail, size or self.frame_bytes)
        return CLOSED if (self._eof and avail == 0) else NEED_DATA
