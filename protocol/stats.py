"""Latency and duration statistics shared by both programs (p50 / p99 / p99.9 / max)."""

from __future__ import annotations

import math
from array import array

import numpy as np


class LatencyStats:
    """Collect durations in seconds; summarise in microseconds.

    Keeps up to ``cap`` raw samples (a 10-minute run at 5 kHz fits), then a uniform
    reservoir of them, so percentiles stay representative; count and max are exact.
    """

    __slots__ = ("_samples", "_cap", "count", "max_s", "_rng")

    def __init__(self, cap: int = 4_000_000) -> None:
        self._samples = array("d")
        self._cap = cap
        self.count = 0
        self.max_s = 0.0
        self._rng: np.random.Generator | None = None

    def add(self, seconds: float) -> None:
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds
        if len(self._samples) < self._cap:
            self._samples.append(seconds)
        else:  # reservoir sampling (Vitter's algorithm R)
            if self._rng is None:
                self._rng = np.random.default_rng(0)
            j = int(self._rng.integers(0, self.count))
            if j < self._cap:
                self._samples[j] = seconds

    def percentile_s(self, p: float) -> float:
        if not self._samples:
            return float("nan")
        return float(np.percentile(np.frombuffer(self._samples, dtype=np.float64), p))

    def summary_us(self) -> dict:
        if not self.count:
            return {"count": 0, "p50": None, "p99": None, "p999": None, "max": None}
        a = np.frombuffer(self._samples, dtype=np.float64) * 1e6
        p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
        return {"count": self.count, "p50": round(float(p50), 2), "p99": round(float(p99), 2),
                "p999": round(float(p999), 2), "max": round(self.max_s * 1e6, 2)}


class LatencyHistogram:
    """Durations in seconds in a fixed-size logarithmic histogram; summaries in microseconds.

    Constant memory and an O(1) ``add`` however long the run (a realtime session may stay up
    for days, and LatencyStats' sample buffer grows, reallocating tens of MB on the data
    path, up to its cap). Bin ``i >= 1`` holds ``[LO_S r^(i-1), LO_S r^i)`` with
    ``r = 1.01``, from 100 ns to 100 s (2,084 bins, larger values in the last); a percentile
    is reported as its bin's geometric centre, so within 0.5 % of a sample value. Values
    below 100 ns (or negative) count in bin 0 and report as 0. ``count`` and ``max`` are
    exact. Same ``summary_us()`` as :class:`LatencyStats`.
    """

    LO_S = 1e-7
    HI_S = 100.0
    RATIO = 1.01

    __slots__ = ("_counts", "_inv_log_r", "_nbins", "count", "max_s")

    def __init__(self) -> None:
        self._inv_log_r = 1.0 / math.log(self.RATIO)
        self._nbins = int(math.ceil(math.log(self.HI_S / self.LO_S) * self._inv_log_r)) + 1
        self._counts = [0] * self._nbins
        self.count = 0
        self.max_s = 0.0

    def add(self, seconds: float) -> None:
        self.count += 1
        if seconds > self.max_s:
            self.max_s = seconds
        if not seconds >= self.LO_S:  # below the range, negative or NaN: bin 0
            i = 0
        elif seconds >= self.HI_S:
            i = self._nbins - 1
        else:
            i = min(int(math.log(seconds / self.LO_S) * self._inv_log_r) + 1, self._nbins - 1)
        self._counts[i] += 1

    def percentile_s(self, p: float) -> float:
        """The ``p``-th percentile (nearest rank), as the centre of the bin holding it."""
        if not self.count:
            return float("nan")
        rank = max(1, int(math.ceil(p / 100.0 * self.count)))
        seen = 0
        for i, c in enumerate(self._counts):
            seen += c
            if seen >= rank:
                if i == 0:
                    return 0.0
                if i == self._nbins - 1:  # the overflow bin: only the max is known
                    return self.max_s
                return min(self.LO_S * self.RATIO ** (i - 0.5), self.max_s)
        return self.max_s  # pragma: no cover - rank <= count

    def summary_us(self) -> dict:
        if not self.count:
            return {"count": 0, "p50": None, "p99": None, "p999": None, "max": None}
        return {"count": self.count,
                **{k: round(self.percentile_s(p) * 1e6, 2)
                   for k, p in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))},
                "max": round(self.max_s * 1e6, 2)}
