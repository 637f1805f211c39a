"""Fault models: pure, clock-driven stages of one direction of a byte stream.

No asyncio, no sockets, no clock: the caller says what time it is. One direction of one
proxied connection is a :class:`Pipeline` holding a stage per fault of its stream, in the
order the faults were added. Items are ``bytes`` or a :class:`Close` (FIN, or RST)::

    pipe = Pipeline(faults, DOWNSTREAM, Framing.for_stream(DOWNSTREAM, 6, "raw"), t0=0.0)
    out = pipe.feed(t, data)         # [(release_t, bytes | Close), ...] due by t, in order
    out = pipe.close(t, Close(False, "plant closed the connection"))
    out = pipe.advance(now)          # what the faults' timers release by now
    pipe.next_deadline()             # when to call advance next (math.inf: no timer)

Every event is processed at its own time (a data chunk at its arrival time, a timer at its
deadline, even when ``advance`` is called later), so outputs depend on the inputs and the
seed only, never on when the caller got round to it; that is what lets the TCP proxy, an
in-process link and the tests on a simulated clock share these models.

A stage sees ``push(t, item)`` and returns what it lets through at ``t``; what it holds it
releases from ``poll(t)`` at its ``deadline()``; ``drain(t)`` gives back what it holds when
its fault is removed. A stage never reorders what it lets through.
"""

from __future__ import annotations

import zlib
from collections import deque
from dataclasses import dataclass
from typing import Callable, Union

import numpy as np
import numpy.random  # noqa: F401  imported now: a lazy import on the first fault stalled the
#                      proxy's data path for ~9 ms (long enough to trip a 5 ms stale watchdog)

from protocol import FrameKind, Wire, frame_size
from protocol.codec import CRC_SIZE, HEADER_SIZE, MAGIC

from hil.faults.spec import INF, STREAMS, UPSTREAM, FaultEntry, FaultSet


@dataclass(frozen=True)
class Close:
    """The end of a direction: a FIN (``rst=False``) or a TCP reset, with why."""

    rst: bool
    reason: str


Item = Union[bytes, Close]
Out = list  # [(t, Item)]


# ----------------------------------------------------------------------------- framing
@dataclass(frozen=True)
class Framing:
    """Where frames start in one direction's stream: fixed ``frame_bytes`` data frames (state
    downstream, command upstream), after one ``hello_bytes`` hello frame on the framed wire.
    On the framed wire the splitter reads each frame's length from its header when the magic
    is there."""

    frame_bytes: int
    hello_bytes: int = 0

    @classmethod
    def for_stream(cls, stream: str, n: int, wire: Wire | str = Wire.RAW) -> "Framing":
        kind = FrameKind.COMMAND if stream == UPSTREAM else FrameKind.STATE
        framed = Wire.parse(wire) is Wire.FRAMED
        return cls(frame_size(kind, n, wire), frame_size(FrameKind.HELLO, n, wire) if framed else 0)

    @property
    def framed(self) -> bool:
        return self.hello_bytes > 0

    def frames_in(self, nbytes: int) -> int:
        """Whole frames in the first ``nbytes`` of a normal stream (hello first if framed)."""
        if not self.framed:
            return nbytes // self.frame_bytes
        if nbytes < self.hello_bytes:
            return 0
        return 1 + (nbytes - self.hello_bytes) // self.frame_bytes

    def remaining_at(self, offset: int) -> int:
        """Bytes left of the frame a normal stream is in at byte ``offset`` (0 at a boundary)."""
        if self.framed and offset < self.hello_bytes:
            return self.hello_bytes - offset
        return (-(offset - self.hello_bytes)) % self.frame_bytes


class FrameSplitter:
    """Cut a byte stream into whole frames, holding a partial one.

    ``split(data)`` returns ``[(bytes, is_data_frame)]``: whole frames, ``is_data_frame``
    False for framed-wire hello/refuse frames and for the tail of a frame the splitter
    joined mid-way (``offset``: stream bytes already gone by).
    """

    def __init__(self, framing: Framing, offset: int = 0) -> None:
        self.framing = framing
        self._lead = framing.remaining_at(offset) if offset else 0
        self._buf = bytearray()

    @property
    def held_bytes(self) -> int:
        return len(self._buf)

    def _frame_at(self, buf: bytearray, pos: int) -> tuple[int, bool] | None:
        fr = self.framing
        if not fr.framed:
            return fr.frame_bytes, True
        if len(buf) - pos < 6:
            return None
        if buf[pos:pos + 2] != MAGIC:
            return fr.frame_bytes, True
        size = HEADER_SIZE + int.from_bytes(buf[pos + 4:pos + 6], "little") + CRC_SIZE
        return size, buf[pos + 3] in (FrameKind.STATE, FrameKind.COMMAND)

    def split(self, data: bytes) -> list[tuple[bytes, bool]]:
        out: list[tuple[bytes, bool]] = []
        if self._lead:
            k = min(self._lead, len(data))
            out.append((data[:k], False))
            self._lead -= k
            data = data[k:]
        buf = self._buf
        buf += data
        pos = 0
        while (frame := self._frame_at(buf, pos)) is not None and len(buf) - pos >= frame[0]:
            out.append((bytes(buf[pos:pos + frame[0]]), frame[1]))
            pos += frame[0]
        del buf[:pos]
        return out

    def flush(self) -> bytes:
        rest = bytes(self._buf)
        self._buf.clear()
        return rest


# ----------------------------------------------------------------------------- pure helpers
def flip_bits(data: bytes, u: np.ndarray, probability: float) -> tuple[bytes, int]:
    """Flip one bit in each byte ``i`` with ``u[i] < probability``; the bit is
    ``floor(8 u[i] / probability)``. ``u`` holds one uniform [0, 1) draw per byte, so the
    result does not depend on how the stream was cut into chunks. Returns (bytes, flips)."""
    hits = np.flatnonzero(u < probability)
    if not hits.size:
        return data, 0
    arr = np.frombuffer(data, dtype=np.uint8).copy()
    bits = np.minimum((u[hits] * (8.0 / probability)).astype(np.uint8), 7)
    arr[hits] ^= np.left_shift(np.uint8(1), bits)
    return arr.tobytes(), int(hits.size)


def swap_words(data: bytes, word: int) -> bytes:
    """Reverse the byte order of each ``word``-byte word (``len(data)`` a multiple of it)."""
    return np.frombuffer(data, dtype=np.uint8).reshape(-1, word)[:, ::-1].tobytes()


# ----------------------------------------------------------------------------- stages
@dataclass(frozen=True)
class StageContext:
    """What a stage knows of its connection: when it was attached (``t``), its seeded
    generator, the framing of its direction and the stream bytes gone by before it."""

    t: float
    rng: np.random.Generator
    framing: Framing
    offset: int = 0


class Stage:
    """One fault on one direction of one connection (see the module docstring)."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        self.entry = entry
        self.t_attach = ctx.t
        self.rng = ctx.rng
        self.framing = ctx.framing
        # connection-level toxicity is drawn once, when the fault meets the connection
        self.toxic = entry.spec.toxicity >= 1.0 or self.rng.random() < entry.spec.toxicity

    def attr(self, name: str):
        return self.entry.spec.attributes[name]

    def in_window(self, t: float) -> bool:
        e = self.entry
        return e.window_start <= t < e.window_end

    def draw(self) -> bool:
        """Per chunk or frame: does the fault apply to this one (toxicity, read live)?"""
        tox = self.entry.spec.toxicity
        return tox >= 1.0 or (tox > 0.0 and self.rng.random() < tox)

    @property
    def held_bytes(self) -> int:
        return 0

    def push(self, t: float, item: Item) -> list:
        return [item]

    def poll(self, t: float) -> list:
        return []

    def deadline(self) -> float:
        return INF

    def drain(self, t: float) -> list:
        return []


class _Scheduled(Stage):
    """A stage that releases items at scheduled times, never earlier than an item before."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._q: deque = deque()
        self._last = -INF
        self._held = 0

    @property
    def held_bytes(self) -> int:
        return self._held

    def _at(self, t: float, item: Item) -> None:
        if t < self._last:
            t = self._last
        self._last = t
        self._q.append((t, item))
        if item.__class__ is bytes:
            self._held += len(item)

    def schedule(self, t: float, item: Item) -> None:
        self._at(t, item)

    def push(self, t: float, item: Item) -> list:
        self.schedule(t, item)
        return self.poll(t)

    def poll(self, t: float) -> list:
        out = []
        q = self._q
        while q and q[0][0] <= t:
            item = q.popleft()[1]
            if item.__class__ is bytes:
                self._held -= len(item)
            out.append(item)
        return out

    def deadline(self) -> float:
        return self._q[0][0] if self._q else INF

    def drain(self, t: float) -> list:
        return self.poll(INF)


class Latency(_Scheduled):
    """Each chunk (toxicity per chunk) waits ms + U(-jitter_ms, +jitter_ms), at least 0; a
    close waits ms. Order is preserved: a chunk leaves no earlier than the one before."""

    def schedule(self, t: float, item: Item) -> None:
        if not self.in_window(t):
            return self._at(t, item)
        ms = self.attr("ms")
        if item.__class__ is bytes:
            if not self.draw():
                return self._at(t, item)
            jitter = self.attr("jitter_ms")
            if jitter > 0:
                ms = max(0.0, ms + self.rng.uniform(-jitter, jitter))
            self.entry.count("chunks_delayed")
        self._at(t + ms * 1e-3, item)


class Bandwidth(_Scheduled):
    """At most bytes_per_s: a chunk is cut into pieces of 10 ms worth of bytes (at least 1),
    each released when its last byte would have been sent at that rate."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._busy_until = -INF

    def schedule(self, t: float, item: Item) -> None:
        if item.__class__ is not bytes or not self.toxic or not self.in_window(t):
            return self._at(t, item)
        rate = self.attr("bytes_per_s")
        piece = max(1, min(1 << 16, int(rate * 0.01)))
        start = max(t, self._busy_until)
        for k in range(0, len(item), piece):
            chunk = item[k:k + piece]
            self._at(start + (k + len(chunk)) / rate, chunk)
        self._busy_until = start + len(item) / rate
        self.entry.count("bytes_limited", len(item))


class Slicer(_Scheduled):
    """Each chunk (toxicity per chunk) is cut into pieces of size +- size_variation bytes
    (at least 1); a piece leaves delay_ms after the piece before it, or on arrival if later."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._last_piece = -INF

    def schedule(self, t: float, item: Item) -> None:
        if item.__class__ is not bytes or not self.in_window(t) or not self.draw():
            return self._at(t, item)
        size, var = self.attr("size"), self.attr("size_variation")
        delay = self.attr("delay_ms") * 1e-3
        pos = 0
        while pos < len(item):
            n = size if var == 0 else max(1, size + int(self.rng.integers(-var, var + 1)))
            when = max(t, self._last_piece + delay)
            self._at(when, item[pos:pos + n])
            self._last_piece = when
            pos += n
            self.entry.count("pieces")


class SlowClose(_Scheduled):
    """A close travelling this way waits delay_ms; data passes as it comes."""

    def schedule(self, t: float, item: Item) -> None:
        if item.__class__ is Close and self.toxic and self.in_window(t):
            self.entry.count("closes_delayed")
            return self._at(t + self.attr("delay_ms") * 1e-3, item)
        self._at(t, item)


class Stall(Stage):
    """For ms from when the fault meets the connection (or its window opens, whichever is
    later; ms = 0: until the window ends or the fault is removed) hold everything; then pass
    what was held, or with close=true close the connection (FIN) and discard it."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._held_items: list = []
        self._held = 0
        self._closed = False

    @property
    def held_bytes(self) -> int:
        return self._held

    def _span(self) -> tuple[float, float]:
        e = self.entry
        start = max(self.t_attach, e.window_start)
        ms = self.attr("ms")
        return start, e.window_end if ms <= 0 else min(e.window_end, start + ms * 1e-3)

    def push(self, t: float, item: Item) -> list:
        if self._closed:
            return []
        if self.toxic:
            start, end = self._span()
            if start <= t < end:
                self._held_items.append(item)
                if item.__class__ is bytes:
                    self._held += len(item)
                return []
        return [item]

    def deadline(self) -> float:
        if self._closed or not self.toxic or not (self._held_items or self.attr("close")):
            return INF
        return self._span()[1]

    def poll(self, t: float) -> list:
        if self.attr("close"):
            self._closed = True
            self.entry.count("timeouts")
            if self._held:
                self.entry.count("bytes_discarded", self._held)
            self._held_items, self._held = [], 0
            ms = self.attr("ms")
            return [Close(False, f"fault {self.entry.spec.name}: stall timeout, no data passed "
                                 f"for {ms:g} ms; closing the connection")]
        return self.drain(t)

    def drain(self, t: float) -> list:
        out, self._held_items, self._held = self._held_items, [], 0
        return out


class Blackhole(Stage):
    """While active, swallow all data (counted) and hold a close until the window ends."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._close: Close | None = None

    def push(self, t: float, item: Item) -> list:
        if self._close is not None:
            return []
        if not (self.toxic and self.in_window(t)):
            return [item]
        if item.__class__ is Close:
            self._close = item
        else:
            self.entry.count("bytes_swallowed", len(item))
        return []

    def deadline(self) -> float:
        return INF if self._close is None else self.entry.window_end

    def poll(self, t: float) -> list:
        return self.drain(t)

    def drain(self, t: float) -> list:
        out = [self._close] if self._close is not None else []
        self._close = None
        return out


class ResetPeer(Stage):
    """delay_ms after the fault meets the connection (or its window opens), reset it (RST);
    nothing passes after."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._fired = False

    def _fire_at(self) -> float:
        return max(self.t_attach, self.entry.window_start) + self.attr("delay_ms") * 1e-3

    def push(self, t: float, item: Item) -> list:
        return [] if self._fired else [item]

    def deadline(self) -> float:
        if self._fired or not self.toxic:
            return INF
        t = self._fire_at()
        return t if t < self.entry.window_end else INF

    def poll(self, t: float) -> list:
        self._fired = True
        self.entry.count("resets")
        return [Close(True, f"fault {self.entry.spec.name}: reset_peer after "
                            f"{self.attr('delay_ms'):g} ms (TCP RST)")]


class LimitData(Stage):
    """Pass ``bytes`` bytes (counted while active), then close (FIN) and pass nothing more."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._passed = 0
        self._closed = False

    def push(self, t: float, item: Item) -> list:
        if self._closed:
            return []
        if item.__class__ is Close or not self.toxic or not self.in_window(t):
            return [item]
        limit = self.attr("bytes")
        left = limit - self._passed
        if len(item) < left:
            self._passed += len(item)
            return [item]
        self._passed = limit
        self._closed = True
        self.entry.count("closes")
        return [item[:left], Close(False, f"fault {self.entry.spec.name}: limit_data, closed "
                                          f"after {limit} bytes")]


class Corrupt(Stage):
    """Flip one random bit in each byte with the given probability (see :func:`flip_bits`)."""

    def push(self, t: float, item: Item) -> list:
        if item.__class__ is bytes and self.toxic and self.in_window(t):
            p = self.attr("probability")
            if p > 0:
                item, flips = flip_bits(item, self.rng.random(len(item)), p)
                if flips:
                    self.entry.count("bits_flipped", flips)
        return [item]


class ByteSwap(Stage):
    """Reverse every word-byte word, aligned to the stream position: a partial word waits
    for the rest of its bytes; the tail of a word the stage joined mid-way passes as is."""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._pos = ctx.offset  # stream position after the bytes seen so far
        self._buf = b""         # the start of a word, waiting for the rest

    @property
    def held_bytes(self) -> int:
        return len(self._buf)

    def push(self, t: float, item: Item) -> list:
        if item.__class__ is Close:
            return self.drain(t) + [item]
        data = self._buf + item
        start = self._pos - len(self._buf)
        self._pos += len(item)
        self._buf = b""
        if not (self.toxic and self.in_window(t)):
            return [data]
        w = self.attr("word")
        lead = (-start) % w
        whole = (len(data) - lead) // w * w if len(data) > lead else 0
        self._buf = data[lead + whole:]
        if whole:
            self.entry.count("words_swapped", whole // w)
        out = data[:lead] + swap_words(data[lead:lead + whole], w) if whole else data[:lead]
        return [out] if out else []

    def drain(self, t: float) -> list:
        out, self._buf = self._buf, b""
        return [out] if out else []


class _FrameFault(Stage):
    """Acts on whole data frames: holds a partial frame until its last byte arrives (a peer
    needs that byte to decode the frame anyway) and passes other bytes untouched."""

    counter = ""

    def __init__(self, entry: FaultEntry, ctx: StageContext) -> None:
        super().__init__(entry, ctx)
        self._split = FrameSplitter(ctx.framing, ctx.offset)
        self._frames = 0

    @property
    def held_bytes(self) -> int:
        return self._split.held_bytes

    def apply(self, frame: bytes) -> list:
        raise NotImplementedError

    def push(self, t: float, item: Item) -> list:
        if item.__class__ is Close:
            return self.drain(t) + [item]
        active = self.in_window(t)
        out = []
        for frame, is_data in self._split.split(item):
            if is_data and active:
                self._frames += 1
                every = self.attr("every")
                if (not every or self._frames % every == 0) and self.draw():
                    self.entry.count(self.counter)
                    out.extend(self.apply(frame))
                    continue
            out.append(frame)
        return [b"".join(out)] if out else []

    def drain(self, t: float) -> list:
        rest = self._split.flush()
        return [rest] if rest else []


class Duplicate(_FrameFault):
    """Send a data frame twice (toxicity per frame; every: only every N-th frame)."""

    counter = "frames_duplicated"

    def apply(self, frame: bytes) -> list:
        return [frame, frame]


class Drop(_FrameFault):
    """Drop a data frame (toxicity per frame; every: only every N-th frame)."""

    counter = "frames_dropped"

    def apply(self, frame: bytes) -> list:
        return []


STAGES: dict[str, Callable[[FaultEntry, StageContext], Stage]] = {
    "latency": Latency, "bandwidth": Bandwidth, "stall": Stall, "blackhole": Blackhole,
    "reset_peer": ResetPeer, "slicer": Slicer, "limit_data": LimitData,
    "slow_close": SlowClose, "corrupt": Corrupt, "byte_swap": ByteSwap,
    "duplicate": Duplicate, "drop": Drop,
}


# ----------------------------------------------------------------------------- pipeline
class Pipeline:
    """One direction (``stream``) of one connection: the stages of the faults of ``faults``
    for that stream, followed live (faults added later join at the end; removed ones give
    back what they hold). ``connection`` and ``seed`` seed each stage's generator, so the
    same seed, faults and bytes give the same output."""

    def __init__(self, faults: FaultSet, stream: str, framing: Framing, *, t0: float = 0.0,
                 seed: int = 0, connection: int = 0) -> None:
        if stream not in STREAMS:
            raise ValueError(f"stream {stream!r}: expected one of {STREAMS}")
        self.faults = faults
        self.stream = stream
        self.framing = framing
        self.seed = seed
        self.connection = connection
        self.bytes_in = 0
        self.bytes_out = 0
        self.closed: Close | None = None
        self._stages: list[Stage] = []
        self._version = -1
        self._t = t0
        out: Out = []
        self._sync(t0, out)

    # -- state ---------------------------------------------------------------------------
    @property
    def passthrough(self) -> bool:
        """No fault on this stream and none added since: bytes may skip the pipeline (the
        caller then counts them with :meth:`count_passthrough`)."""
        return not self._stages and self._version == self.faults.version and self.closed is None

    def count_passthrough(self, nbytes: int) -> None:
        self.bytes_in += nbytes
        self.bytes_out += nbytes

    @property
    def held_bytes(self) -> int:
        return sum(s.held_bytes for s in self._stages)

    @property
    def stages(self) -> list[Stage]:
        return list(self._stages)

    def next_deadline(self) -> float:
        if self.closed is not None:
            return INF
        if self._version != self.faults.version:
            return self._t
        return min((s.deadline() for s in self._stages), default=INF)

    def as_dict(self) -> dict:
        return {"bytes_in": self.bytes_in, "bytes_out": self.bytes_out,
                "frames_in": self.framing.frames_in(self.bytes_in),
                "frames_out": self.framing.frames_in(self.bytes_out),
                "held_bytes": self.held_bytes}

    # -- events --------------------------------------------------------------------------
    def feed(self, t: float, data: bytes) -> Out:
        """Data from the source arrived at ``t``; returns what leaves by ``t``."""
        out = self.advance(t)
        if self.closed is None and data:
            self.bytes_in += len(data)
            self._pass(0, self._t, [bytes(data)], out)
        return out

    def close(self, t: float, close: Close) -> Out:
        """The source closed (or reset) at ``t``; the close travels through the faults."""
        out = self.advance(t)
        if self.closed is None:
            self._pass(0, self._t, [close], out)
        return out

    def advance(self, now: float) -> Out:
        """Run the faults' timers up to ``now``; follow changes of the fault set."""
        out: Out = []
        self._run_timers(now, out)
        if self._version != self.faults.version:
            self._sync(max(now, self._t), out)
            self._run_timers(now, out)
        if now < INF:  # advance(math.inf) flushes every timer without ending time
            self._t = max(self._t, now)
        return out

    # -- internals -----------------------------------------------------------------------
    def _run_timers(self, now: float, out: Out) -> None:
        while self.closed is None:
            best, when = -1, INF
            for i, s in enumerate(self._stages):
                d = s.deadline()
                if d < when:
                    best, when = i, d
            if when > now or when == INF:
                return
            when = max(when, self._t)
            self._t = when
            stage = self._stages[best]
            items = stage.poll(when)
            if stage.deadline() <= when:
                raise RuntimeError(f"fault stage {stage.entry.spec.name} ({type(stage).__name__}) "
                                   f"did not move its deadline past t = {when}")
            self._pass(best + 1, when, items, out)

    def _pass(self, first: int, t: float, items: list, out: Out) -> None:
        for stage in self._stages[first:]:
            if not items:
                return
            nxt: list = []
            for item in items:
                nxt.extend(stage.push(t, item))
            items = nxt
        for item in items:
            if self.closed is not None:
                return
            if item.__class__ is Close:
                self.closed = item
            elif not item:
                continue
            else:
                self.bytes_out += len(item)
            out.append((t, item))

    def _sync(self, now: float, out: Out) -> None:
        self._version = self.faults.version
        wanted = self.faults.for_stream(self.stream)
        ids = {e.id for e in wanted}
        i = 0
        while i < len(self._stages):
            stage = self._stages[i]
            if stage.entry.id in ids:
                i += 1
                continue
            del self._stages[i]
            self._pass(i, now, stage.drain(now), out)
        have = {s.entry.id for s in self._stages}
        for entry in wanted:
            if entry.id not in have:
                rng = np.random.default_rng(
                    [self.seed, self.connection, STREAMS.index(self.stream),
                     zlib.crc32(entry.spec.name.encode())])
                ctx = StageContext(now, rng, self.framing, self.bytes_out)
                self._stages.append(STAGES[entry.spec.type](entry, ctx))
