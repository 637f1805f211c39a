"""Latency and duration statistics shared by both programs (p50 / p99 / p99.9 / max)."""

from __future__ import annotations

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
