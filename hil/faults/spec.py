"""What a fault is: its type, stream, attributes, toxicity and time window, validated.

One table, :data:`FAULT_TYPES`, describes every fault type and its attributes (unit,
range, default). It drives the validation of :class:`FaultSpec`, the HTTP API's error
messages, the ``hil fault add`` flags and the catalogue in docs/faults.md. A spec is frozen
and valid once constructed; a :class:`FaultSet` is the live, ordered collection of the
faults of one proxy that the pipelines of every connection follow.

Streams: ``upstream`` is controller -> plant (client -> server), ``downstream`` is
plant -> controller (server -> client).

Time window: a fault acts from ``start_s`` after it was *added* to the set, for
``duration_s`` (``None``: until it is removed). Faults given to ``hil proxy --fault`` are
added when the proxy starts, so there ``start_s`` counts from the proxy's start.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Iterator, Mapping

UPSTREAM = "upstream"
DOWNSTREAM = "downstream"
STREAMS = (UPSTREAM, DOWNSTREAM)
STREAM_HELP = "'upstream' (controller -> plant) or 'downstream' (plant -> controller)"

INF = math.inf
MAX_START_S = 1e6
NAME_RX = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class FaultError(ValueError):
    """A fault description that cannot be used; the message names the value and what is accepted."""


class FaultNotFound(FaultError, KeyError):
    """No fault of that name (the message lists the names there are)."""

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0])


class FaultExists(FaultError):
    """A fault of that name is already there."""


class FaultLimit(FaultError):
    """The proxy holds as many faults as it accepts (``ProxyConfig.max_faults``)."""


# ----------------------------------------------------------------------------- schema
@dataclass(frozen=True)
class Attr:
    """One attribute of a fault type: ``kind`` is "float", "int" or "bool"; ``default``
    None means the attribute is required."""

    name: str
    kind: str
    help: str
    unit: str = ""
    lo: float = 0.0
    hi: float = INF
    default: Any = None
    choices: tuple = ()

    def expected(self) -> str:
        if self.kind == "bool":
            return "true or false"
        if self.choices:
            return "one of " + ", ".join(str(c) for c in self.choices)
        what = "an integer" if self.kind == "int" else "a number"
        unit = f" {self.unit}" if self.unit else ""
        hi = "inf" if self.hi == INF else f"{self.hi:g}"
        return f"{what} in [{self.lo:g}, {hi}]{unit}"

    def coerce(self, value: Any, owner: str) -> Any:
        """``value`` (JSON or text) as this attribute's type, or FaultError."""
        bad = f"{owner} attribute {self.name} = {value!r}"
        if self.kind == "bool":
            if isinstance(value, bool):
                return value
            if isinstance(value, str) and value.lower() in ("true", "1", "yes", "false", "0", "no"):
                return value.lower() in ("true", "1", "yes")
            if isinstance(value, int) and value in (0, 1):
                return bool(value)
            raise FaultError(f"{bad} is not a boolean: expected {self.expected()}")
        number = _number(value, f"{owner} attribute {self.name}", -INF, INF, self.expected())
        if self.kind == "int":
            if not number.is_integer():
                raise FaultError(f"{bad} is not an integer: expected {self.expected()}")
            number = int(number)
        if self.choices and number not in self.choices:
            raise FaultError(f"{bad} is not accepted: expected {self.expected()}")
        if not self.lo <= number <= self.hi:
            raise FaultError(f"{bad} is out of range: expected {self.expected()}")
        return number


@dataclass(frozen=True)
class FaultType:
    """A fault type: what it does, what its toxicity applies to, its attributes."""

    name: str
    summary: str
    toxicity_per: str  # "connection" | "chunk" | "frame"
    attrs: tuple[Attr, ...] = ()

    def attr(self, name: str) -> Attr:
        for a in self.attrs:
            if a.name == name:
                return a
        accepted = ", ".join(a.name for a in self.attrs) or "none"
        raise FaultError(f"{self.name} has no attribute {name!r}; accepted: {accepted}")

    def to_json(self) -> dict:
        return {"summary": self.summary, "toxicity_per": self.toxicity_per,
                "attributes": {a.name: {"kind": a.kind, "unit": a.unit, "expected": a.expected(),
                                        "default": a.default, "help": a.help}
                               for a in self.attrs}}


_MS = dict(kind="float", unit="ms", hi=60_000.0)
FAULT_TYPES: Mapping[str, FaultType] = MappingProxyType({t.name: t for t in (
    FaultType("latency", "delay every chunk by ms +- jitter_ms (uniform); order is preserved, "
              "a chunk never overtakes an earlier one", "chunk", (
                  Attr("ms", help="delay", **_MS),
                  Attr("jitter_ms", help="half-width of the uniform jitter", default=0.0, **_MS))),
    FaultType("bandwidth", "pass at most bytes_per_s, in pieces of 10 ms worth of bytes",
              "connection", (
                  Attr("bytes_per_s", "float", "rate limit", unit="bytes/s", lo=1.0, hi=1e10),)),
    FaultType("stall", "stop passing data for ms (0: until the fault ends or is removed), "
              "then pass what was held, or with close=true close the connection instead "
              "(a timeout); the stall starts when the fault meets the connection",
              "connection", (
                  Attr("ms", help="stall length per connection (0 = until the fault ends)",
                       default=0.0, **_MS),
                  Attr("close", "bool", "close the connection when the stall ends (timeout)",
                       default=False))),
    FaultType("blackhole", "swallow all data without closing (a half-open peer); a close "
              "from the source is held until the fault ends", "connection", ()),
    FaultType("reset_peer", "close both sides with a TCP RST (SO_LINGER 0) delay_ms after the "
              "fault meets the connection", "connection", (
                  Attr("delay_ms", help="delay before the reset", default=0.0, **_MS),)),
    FaultType("slicer", "cut each chunk into pieces of size +- size_variation bytes, "
              "delay_ms apart", "chunk", (
                  Attr("size", "int", "piece size", unit="bytes", lo=1, hi=65536, default=1),
                  Attr("size_variation", "int", "uniform variation of the piece size",
                       unit="bytes", lo=0, hi=65535, default=0),
                  Attr("delay_ms", help="delay between pieces", default=0.0, kind="float",
                       unit="ms", hi=10_000.0))),
    FaultType("limit_data", "close the connection once bytes have passed (counted per "
              "connection from when the fault meets it)", "connection", (
                  Attr("bytes", "int", "bytes to pass before closing", unit="bytes",
                       hi=1e15),)),
    FaultType("slow_close", "delay a close travelling in this direction by delay_ms",
              "connection", (Attr("delay_ms", help="delay of the close", **_MS),)),
    FaultType("corrupt", "flip one random bit in each byte with the given probability",
              "connection", (
                  Attr("probability", "float", "chance per byte", unit="per byte", hi=1.0),)),
    FaultType("byte_swap", "reverse the byte order of every word-byte word (a big-endian "
              "peer); words stay aligned to the stream across chunk boundaries",
              "connection", (
                  Attr("word", "int", "word size", unit="bytes", lo=2, hi=8, default=4,
                       choices=(2, 4, 8)),)),
    FaultType("duplicate", "send whole data frames twice (state/command frames; framed-wire "
              "hello and refuse frames pass untouched)", "frame", (
                  Attr("every", "int", "only every N-th data frame is a candidate (0 = all)",
                       hi=1e9, default=0),)),
    FaultType("drop", "drop whole data frames (state/command frames; framed-wire hello and "
              "refuse frames pass untouched)", "frame", (
                  Attr("every", "int", "only every N-th data frame is a candidate (0 = all)",
                       hi=1e9, default=0),)),
)})


def fault_type(name: Any) -> FaultType:
    try:
        return FAULT_TYPES[name]
    except (KeyError, TypeError):
        raise FaultError(f"unknown fault type {name!r}; expected one of: "
                         + ", ".join(FAULT_TYPES)) from None


def _number(value: Any, what: str, lo: float, hi: float, expected: str) -> float:
    if isinstance(value, bool):
        raise FaultError(f"{what} = {value!r} is a boolean: expected {expected}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise FaultError(f"{what} = {value!r} is not a number: expected {expected}") from None
    if not lo <= number <= hi:  # NaN is out of every range
        raise FaultError(f"{what} = {value!r} is out of range: expected {expected}")
    return number


# ----------------------------------------------------------------------------- one fault
SPEC_FIELDS = ("name", "type", "stream", "toxicity", "attributes", "start_s", "duration_s")
UPDATE_FIELDS = ("attributes", "toxicity", "duration_s")


@dataclass(frozen=True)
class FaultSpec:
    """One fault, valid once constructed::

        FaultSpec("latency", DOWNSTREAM, {"ms": 20, "jitter_ms": 5})
        FaultSpec("stall", DOWNSTREAM, start_s=2.0, duration_s=0.1)   # at t = 2 s for 100 ms

    ``attributes`` holds every attribute of the type (defaults filled in); ``name``
    defaults to ``TYPE_STREAM``; ``toxicity`` in [0, 1] is the chance the fault applies,
    per connection, chunk or frame as the type says (:attr:`FaultType.toxicity_per`).
    """

    type: str
    stream: str = DOWNSTREAM
    attributes: Mapping[str, Any] = field(default_factory=dict)
    name: str = ""
    toxicity: float = 1.0
    start_s: float = 0.0
    duration_s: float | None = None

    def __post_init__(self) -> None:
        ftype = fault_type(self.type)
        if self.stream not in STREAMS:
            raise FaultError(f"stream {self.stream!r} is not a stream: expected {STREAM_HELP}")
        name = self.name or f"{self.type}_{self.stream}"
        if not isinstance(name, str) or not NAME_RX.match(name):
            raise FaultError(f"fault name {name!r} is not accepted: expected 1 to 64 characters "
                             "from letters, digits, '_', '.', '-'")
        if not isinstance(self.attributes, Mapping):
            raise FaultError(f"attributes = {self.attributes!r} is not an object: expected "
                             f"{{name: value}} with names from: "
                             + (", ".join(a.name for a in ftype.attrs) or "none"))
        attrs = {}
        for key, value in self.attributes.items():
            attrs[key] = ftype.attr(key).coerce(value, ftype.name)
        for a in ftype.attrs:
            if a.name not in attrs:
                if a.default is None:
                    raise FaultError(f"{ftype.name} needs attribute {a.name} ({a.help}: "
                                     f"{a.expected()})")
                attrs[a.name] = a.default
        tox = _number(self.toxicity, "toxicity", 0.0, 1.0, "a probability in [0, 1]")
        start = _number(self.start_s, "start_s", 0.0, MAX_START_S,
                        f"seconds after the fault is added, in [0, {MAX_START_S:g}]")
        dur = self.duration_s
        if dur is not None:
            dur = _number(dur, "duration_s", 0.0, INF, "seconds > 0, or null for until removed")
            if dur <= 0:
                raise FaultError(f"duration_s = {self.duration_s!r} is out of range: expected "
                                 "seconds > 0, or null for until removed")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "attributes", MappingProxyType(attrs))
        object.__setattr__(self, "toxicity", tox)
        object.__setattr__(self, "start_s", start)
        object.__setattr__(self, "duration_s", dur)

    @property
    def kind(self) -> FaultType:
        return FAULT_TYPES[self.type]

    @classmethod
    def from_json(cls, obj: Any) -> "FaultSpec":
        """From the HTTP API's JSON object (see :data:`SPEC_FIELDS`)."""
        if not isinstance(obj, dict):
            raise FaultError(f"a fault must be a JSON object with fields {', '.join(SPEC_FIELDS)}; "
                             f"got {type(obj).__name__}")
        unknown = [k for k in obj if k not in SPEC_FIELDS]
        if unknown:
            raise FaultError(f"a fault has no field {unknown[0]!r}; accepted: {', '.join(SPEC_FIELDS)}")
        if "type" not in obj:
            raise FaultError("a fault needs a type; expected one of: " + ", ".join(FAULT_TYPES))
        kwargs = {k: v for k, v in obj.items() if v is not None or k == "duration_s"}
        kwargs.setdefault("attributes", {})
        return cls(**kwargs)

    def to_json(self) -> dict:
        return {"name": self.name, "type": self.type, "stream": self.stream,
                "toxicity": self.toxicity, "attributes": dict(self.attributes),
                "start_s": self.start_s, "duration_s": self.duration_s}

    def with_changes(self, changes: Any) -> "FaultSpec":
        """A copy with ``attributes`` merged and ``toxicity`` / ``duration_s`` replaced."""
        if not isinstance(changes, dict):
            raise FaultError(f"an update must be a JSON object with fields {', '.join(UPDATE_FIELDS)}")
        unknown = [k for k in changes if k not in UPDATE_FIELDS]
        if unknown:
            raise FaultError(f"an update cannot change {unknown[0]!r}; accepted: "
                             f"{', '.join(UPDATE_FIELDS)} (remove and add the fault to change the rest)")
        attrs = changes.get("attributes", {})
        if not isinstance(attrs, dict):
            raise FaultError(f"attributes = {attrs!r} is not an object: expected {{name: value}}")
        return FaultSpec(self.type, self.stream, {**self.attributes, **attrs}, self.name,
                         changes.get("toxicity", self.toxicity), self.start_s,
                         changes.get("duration_s", self.duration_s))

    def to_text(self) -> str:
        """The spec string :func:`parse_fault_spec` reads back (``hil proxy --fault``)."""
        parts = [f"{self.type}:{self.stream}", f"name={self.name}"]
        if self.toxicity != 1.0:
            parts.append(f"toxicity={self.toxicity!r}")
        if self.start_s:
            parts.append(f"start_s={self.start_s!r}")
        if self.duration_s is not None:
            parts.append(f"duration_s={self.duration_s!r}")
        parts += [f"{k}={v!r}" if isinstance(v, float) else f"{k}={format_value(v)}"
                  for k, v in self.attributes.items()]
        return ",".join(parts)

    def describe(self) -> str:
        """``latency downstream ms=20 jitter_ms=0, toxicity 1, from now until removed``."""
        attrs = " ".join(f"{k}={format_value(v)}" for k, v in self.attributes.items())
        when = f"from +{self.start_s:g} s" if self.start_s else "from now"
        until = f"for {self.duration_s:g} s" if self.duration_s is not None else "until removed"
        return (f"{self.type} {self.stream}{' ' + attrs if attrs else ''}, toxicity "
                f"{self.toxicity:g}, {when} {until}")


def format_value(v: Any) -> str:
    """An attribute value as the CLI and the spec strings write it (``20``, ``0.5``, ``true``)."""
    if isinstance(v, bool):
        return str(v).lower()
    return f"{v:g}" if isinstance(v, float) else str(v)


def parse_fault_spec(text: str) -> FaultSpec:
    """``TYPE[:STREAM][,key=value...]``, keys being attributes or name, toxicity, start_s,
    duration_s: ``latency:downstream,ms=20,jitter_ms=5`` or ``stall:upstream,ms=100,start_s=2``."""
    head, *pairs = [p.strip() for p in str(text).split(",")]
    ftype, _, stream = head.partition(":")
    common: dict[str, Any] = {}
    attrs: dict[str, Any] = {}
    for pair in pairs:
        key, eq, value = pair.partition("=")
        if not eq or not key:
            raise FaultError(f"fault spec {text!r}: {pair!r} is not key=value (expected "
                             "TYPE[:STREAM][,key=value...], e.g. latency:downstream,ms=20)")
        key = key.strip()
        (common if key in ("name", "toxicity", "start_s", "duration_s") else attrs)[key] = value.strip()
    return FaultSpec(ftype.strip(), stream.strip() or DOWNSTREAM, attrs, **common)


# ----------------------------------------------------------------------------- the live set
class FaultEntry:
    """A fault in a :class:`FaultSet`: its spec (replaced on update), when it was added
    (``added_at``, on the owner's clock), a unique ``id``, and counters summed over every
    connection it touched."""

    __slots__ = ("spec", "added_at", "id", "counters")

    def __init__(self, spec: FaultSpec, added_at: float, id: int) -> None:
        self.spec = spec
        self.added_at = added_at
        self.id = id
        self.counters: dict[str, int] = {}

    @property
    def window_start(self) -> float:
        return self.added_at + self.spec.start_s

    @property
    def window_end(self) -> float:
        d = self.spec.duration_s
        return INF if d is None else self.window_start + d

    def state(self, now: float) -> str:
        if now < self.window_start:
            return "pending"
        return "active" if now < self.window_end else "expired"

    def count(self, key: str, k: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + k

    def to_json(self, now: float, t0: float = 0.0) -> dict:
        return {**self.spec.to_json(), "added_at_s": round(self.added_at - t0, 6),
                "state": self.state(now), "counters": dict(self.counters)}


class FaultSet:
    """The faults of one proxy in the order they were added; ``version`` changes with every
    add, update or removal so that pipelines know when to follow."""

    def __init__(self) -> None:
        self._entries: dict[str, FaultEntry] = {}
        self._next_id = 0
        self.version = 0

    def __iter__(self) -> Iterator[FaultEntry]:
        return iter(list(self._entries.values()))

    def __len__(self) -> int:
        return len(self._entries)

    def for_stream(self, stream: str) -> list[FaultEntry]:
        return [e for e in self._entries.values() if e.spec.stream == stream]

    def get(self, name: str) -> FaultEntry:
        try:
            return self._entries[name]
        except KeyError:
            names = ", ".join(self._entries) or "none"
            raise FaultNotFound(f"no fault named {name!r}; the faults are: {names}") from None

    def add(self, spec: FaultSpec, now: float) -> FaultEntry:
        if spec.name in self._entries:
            raise FaultExists(f"a fault named {spec.name!r} exists already; remove or update it, "
                              "or give the new one another name")
        entry = FaultEntry(spec, now, self._next_id)
        self._next_id += 1
        self._entries[spec.name] = entry
        self.version += 1
        return entry

    def update(self, name: str, changes: Any) -> FaultEntry:
        entry = self.get(name)
        entry.spec = entry.spec.with_changes(changes)
        self.version += 1
        return entry

    def remove(self, name: str) -> FaultEntry:
        entry = self.get(name)
        del self._entries[name]
        self.version += 1
        return entry

    def clear(self) -> list[FaultEntry]:
        gone = list(self._entries.values())
        self._entries.clear()
        self.version += 1
        return gone
