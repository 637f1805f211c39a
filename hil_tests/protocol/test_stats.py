"""Latency statistics: the bounded histogram against numpy's percentiles of the raw samples."""

import math

import numpy as np
import pytest

from protocol.stats import LatencyHistogram, LatencyStats


def test_histogram_percentiles_are_within_half_a_percent_of_the_samples():
    rng = np.random.default_rng(3)
    samples = np.concatenate([rng.lognormal(math.log(40e-6), 0.6, 200_000),
                              rng.uniform(1e-3, 12e-3, 300)])  # a tail of VM stalls
    h = LatencyHistogram()
    for x in samples:
        h.add(float(x))
    s = h.summary_us()
    assert s["count"] == samples.size
    assert s["max"] == pytest.approx(samples.max() * 1e6, abs=0.01)
    for key, p in (("p50", 50), ("p99", 99), ("p999", 99.9)):
        exact = np.percentile(samples, p, method="inverted_cdf") * 1e6
        assert s[key] == pytest.approx(exact, rel=0.005), key


def test_histogram_memory_does_not_grow_with_the_number_of_samples():
    h = LatencyHistogram()
    bins = len(h._counts)
    for i in range(100_000):
        h.add(1e-6 * (i % 997))
    assert len(h._counts) == bins == 2084
    assert sum(h._counts) == 100_000


def test_histogram_edges_zero_negative_huge_and_empty():
    h = LatencyHistogram()
    assert h.summary_us() == {"count": 0, "p50": None, "p99": None, "p999": None, "max": None}
    for x in (-1e-6, 0.0, float("nan"), 1e3, math.inf):
        h.add(x)
    assert h.count == 5
    assert h.percentile_s(0) == 0.0           # below range: reported as 0
    assert h.percentile_s(100) == math.inf    # clamped to the exact max


def test_histogram_summary_matches_latency_stats_on_the_same_samples():
    rng = np.random.default_rng(5)
    a, b = LatencyHistogram(), LatencyStats()
    for x in rng.exponential(100e-6, 20_000):
        a.add(float(x))
        b.add(float(x))
    sa, sb = a.summary_us(), b.summary_us()
    assert sa["count"] == sb["count"] and sa["max"] == sb["max"]
    for key in ("p50", "p99"):
        assert sa[key] == pytest.approx(sb[key], rel=0.01)
