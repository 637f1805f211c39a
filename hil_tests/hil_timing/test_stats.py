"""The streaming latency histogram and the bounded event log."""

import math

import numpy as np
import pytest

from hil_timing.stats import N_BUCKETS, RELATIVE_ERROR, BoundedLog, LatencyStats


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_percentiles_are_within_the_documented_error_of_the_exact_ones(seed):
    rng = np.random.default_rng(seed)
    x = np.exp(rng.normal(np.log(200e-6), 1.0, 20000))      # lognormal around 200 us
    st = LatencyStats()
    for v in x:
        st.add(float(v))
    for p in (50, 99, 99.9):
        exact = np.percentile(x, p, method="inverted_cdf")   # nearest rank, as the histogram
        assert st.percentile_s(p) == pytest.approx(exact, rel=RELATIVE_ERROR * 1.0001)
    assert st.count == x.size and st.max_s == x.max()
    assert st.mean_s == pytest.approx(x.mean(), rel=1e-12)


def test_add_many_equals_adding_one_by_one_and_edges_are_counted():
    x = np.array([0.0, -1e-6, 5e-8, 1e-7, 3e-4, 250.0, math.nan, 1.0, math.inf])
    a, b = LatencyStats(), LatencyStats()
    for v in x:
        a.add(float(v))
    b.add_many(x)
    assert np.array_equal(a.counts, b.counts) and a.count == b.count == 9
    assert a.counts[0] == 3 and a.counts[-1] == 3                # under- and overflow
    assert a.summary_us()["max"] == b.summary_us()["max"]


def test_memory_does_not_grow_with_the_run():
    st = LatencyStats()
    st.add_many(np.full(3_600_000, 1e-3))                       # an hour at 1 kHz
    assert st.counts.shape == (N_BUCKETS,) and st.count == 3_600_000
    assert st.summary_us()["p50"] == pytest.approx(1000.0, rel=RELATIVE_ERROR)
    assert LatencyStats().summary_us()["p50"] is None


def test_bounded_log_keeps_the_first_and_the_newest_and_counts_the_rest():
    log = BoundedLog(head=3, tail=4)
    for i in range(20):
        log.append(i)
    assert list(log) == [0, 1, 2, 16, 17, 18, 19]
    assert log.total == 20 and log.dropped == 13 and len(log) == 7
    assert log[-1] == 19 and log[0] == 0 and log[3] == 16 and log[-4:] == [16, 17, 18, 19]
    assert not BoundedLog() and BoundedLog().dropped == 0
