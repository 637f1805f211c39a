"""Latency and duration statistics shared by both programs (p50 / p99 / p99.9 / max).

A fixed-size streaming histogram: adding a sample and summarising both cost the same after
one second of running as after an hour (nothing grows with the length of the run).
"""

from __future__ import annotations

import math
from array import array

import numpy as np

# Log-spaced buckets from LO_S to HI_S; bucket i covers [LO_S r^i, LO_S r^(i+1)).
LO_S = 100e-9
HI_S = 100.0
RATIO = 1.02
_LOG_RATIO = math.log(RATIO)
N_BUCKETS = int(math.ceil(math.log(HI_S / LO_S) / _LOG_RATIO)) + 2   # + underflow, overflow
#: Worst-case relative error of a reported percentile (inside [LO_S, HI_S]): the bucket's
#: geometric centre is within sqrt(RATIO) of every value in it.
RELATIVE_ERROR = math.sqrt(RATIO) - 1.0


class LatencyStats:
    """Collect durations in seconds; summarise in microseconds.

    Percentiles come from a log-bucketed histogram of ``N_BUCKETS`` counters (2 % wide
    buckets between 100 ns and 100 s): a reported p50 / p99 / p99.9 is the geometric centre
    of the bucket holding that rank, within ``RELATIVE_ERROR`` (~1 %) of the exact sample
    percentile; samples below 100 ns (including zero and negative ones) count in an
    underflow bucket reported as 0. ``count``, ``max_s`` and ``mean_s`` are exact.
    Memory and the cost of :meth:`summary_us` are constant, whatever the run length.
    """

    __slots__ = ("_c", "count", "max_s", "sum_s")

    def __init__(self) -> None:
        # the counters in an array.array: add() increments a Python int in place (a numpy
        # scalar's increment costs 0.2 us more, and add() runs several times a tick);
        # ``counts`` is a numpy view of the same memory
        self._c = array("q", bytes(8 * N_BUCKETS))
        self.count = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    @property
    def counts(self) -> np.ndarray:
        """The bucket counters, int64 (N_BUCKETS,): a view, writes go to the counters."""
        return np.frombuffer(self._c, dtype=np.int64)

    def add(self, seconds: float) -> None:
        self.count += 1
        if seconds != seconds:    # NaN: counted (overflow bucket), not summed
            self._c[N_BUCKETS - 1] += 1
            return
        self.sum_s += seconds
        if seconds > self.max_s:
            self.max_s = seconds
        if seconds < LO_S:
            self._c[0] += 1
            return
        if seconds >= HI_S:
            self._c[N_BUCKETS - 1] += 1
            return
        i = int(math.log(seconds / LO_S) / _LOG_RATIO) + 1
        self._c[i if i < N_BUCKETS else N_BUCKETS - 1] += 1

    def add_many(self, seconds: np.ndarray) -> None:
        """Add an array of samples at once (same result as adding them one by one)."""
        s = np.asarray(seconds, dtype=float).ravel()
        if not s.size:
            return
        self.count += int(s.size)
        finite = s[~np.isnan(s)]
        if finite.size:
            self.sum_s += float(finite.sum())
            self.max_s = max(self.max_s, float(finite.max()))
        with np.errstate(divide="ignore", invalid="ignore"):
            idx = np.floor(np.log(np.maximum(s, LO_S) / LO_S) / _LOG_RATIO).astype(np.int64) + 1
        idx[s < LO_S] = 0
        idx[(s >= HI_S) | np.isnan(s)] = N_BUCKETS - 1
        np.clip(idx, 0, N_BUCKETS - 1, out=idx)
        counts = self.counts
        counts += np.bincount(idx, minlength=N_BUCKETS)

    def copy(self) -> "LatencyStats":
        out = LatencyStats()
        out._c[:] = self._c
        out.count, out.max_s, out.sum_s = self.count, self.max_s, self.sum_s
        return out

    @property
    def mean_s(self) -> float:
        return self.sum_s / self.count if self.count else float("nan")

    def percentiles_s(self, ps) -> list[float]:
        """Percentiles (0-100) in seconds: the centre of the bucket of each rank."""
        total = int(self.counts.sum())
        if not total:
            return [float("nan")] * len(ps)
        cum = np.cumsum(self.counts)
        out = []
        for p in ps:
            rank = max(1, int(math.ceil(p / 100.0 * total)))
            i = int(np.searchsorted(cum, rank))
            if i == 0:
                v = 0.0
            elif i >= N_BUCKETS - 1:
                v = self.max_s
            else:
                v = LO_S * RATIO ** (i - 1) * math.sqrt(RATIO)
            out.append(min(v, self.max_s))
        return out

    def percentile_s(self, p: float) -> float:
        return self.percentiles_s([p])[0]

    def summary_us(self) -> dict:
        if not self.count:
            return {"count": 0, "p50": None, "p99": None, "p999": None, "max": None}
        p50, p99, p999 = (v * 1e6 for v in self.percentiles_s([50, 99, 99.9]))
        return {"count": self.count, "p50": round(p50, 2), "p99": round(p99, 2),
                "p999": round(p999, 2), "max": round(self.max_s * 1e6, 2)}


class BoundedLog:
    """An event log of bounded size: the first ``head`` entries and the newest ``tail``.

    Long sessions keep how they started (the first transitions) and what happened last;
    ``dropped`` counts the entries in between that were let go, ``total`` all appended.
    Iterating and ``list()`` give the kept entries in order; ``log[-1]`` the newest.
    """

    __slots__ = ("head", "tail", "_head", "_tail", "total")

    def __init__(self, head: int = 64, tail: int = 448) -> None:
        from collections import deque
        self.head, self.tail = head, tail
        self._head: list = []
        self._tail = deque(maxlen=tail)
        self.total = 0

    def append(self, entry) -> None:
        self.total += 1
        if len(self._head) < self.head:
            self._head.append(entry)
        else:
            self._tail.append(entry)

    @property
    def dropped(self) -> int:
        return self.total - len(self._head) - len(self._tail)

    def __len__(self) -> int:
        return len(self._head) + len(self._tail)

    def __iter__(self):
        yield from self._head
        yield from self._tail

    def __getitem__(self, i):
        if isinstance(i, slice):
            return list(self)[i]
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError("BoundedLog index out of range")
        h = len(self._head)
        return self._head[i] if i < h else self._tail[i - h]

    def __bool__(self) -> bool:
        return self.total > 0

    def __eq__(self, other) -> bool:
        return list(self) == list(other)

    def as_list(self) -> list:
        return list(self)
