"""The proxy benchmark runs and reports consistent figures (the figures themselves are in
docs/faults.md; a loaded CI machine cannot promise them)."""

import pytest

from hil.bench.faults import run_proxy_bench

pytestmark = pytest.mark.timeout(60)


def test_bench_reports_direct_and_proxy_round_trips_and_throughput():
    r = run_proxy_bench(round_trips=300, block=100, warmup=20, throughput_s=0.2)
    assert r["frame_bytes"] == 48 and r["round_trips"] == 300
    assert r["direct_us"]["count"] == r["proxy_us"]["count"] == 300
    assert r["added_us"]["p50"] == pytest.approx(r["proxy_us"]["p50"] - r["direct_us"]["p50"], abs=0.02)
    assert r["proxy_us"]["p50"] > r["direct_us"]["p50"] > 0    # two more hops cost something
    tp = r["throughput_bytes_per_s"]
    assert tp["direct"] > 1e6 and tp["proxy"] > 1e6
    assert r["proxy_bytes"]["upstream"] >= 48 * 320
    assert r["meets_target"] == (r["added_us"]["p99"] <= 100.0)
