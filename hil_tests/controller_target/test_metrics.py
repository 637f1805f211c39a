"""Running tracking metrics against the batch definition over every row (the oracle)."""

import numpy as np
import pytest

from controller_target.metrics import (TrackingAccumulator, streamed_tracking_metrics,
                                       tracking_metrics)


def _case(rng, N, n=3):
    t = np.arange(N) * 1e-3
    ref = np.cumsum(rng.normal(size=(N, n)) * (rng.random((N, n)) < 0.3), axis=0)
    ref[N // 2:] = ref[N // 2]                                 # a final hold
    ref[N // 5:N // 4] = ref[N // 5]                           # and a pause in between
    q = ref + rng.normal(size=(N, n)) * 0.01
    return t, ref, q


@pytest.mark.parametrize("seed", range(12))
def test_running_metrics_equal_the_batch_ones_for_any_block_split(seed):
    rng = np.random.default_rng(seed)
    N = int(rng.integers(1, 4000))
    t, ref, q = _case(rng, N)
    lag = int(rng.integers(0, 5))
    acc = TrackingAccumulator(3, 1e-3, block=int(rng.integers(1, 300)), lag_ticks=lag)
    for k in range(N):
        acc.add(t[k], ref[k], q[k])
        if k == N // 3:
            acc.metrics()                                      # a status mid-run changes nothing
    rmse, max_abs = acc.rmse_and_max()          # what status shows, without folding
    got, want = acc.metrics(), tracking_metrics(t, ref, q, lag_ticks=lag)
    assert rmse == pytest.approx([w["rmse_rad"] for w in want], rel=1e-9)
    assert max_abs == [w["max_abs_err_rad"] for w in want]
    for g, w in zip(got, want):
        assert g.keys() == w.keys()
        for key, v in w.items():
            if v is None:
                assert g[key] is None, key
            else:
                assert g[key] == pytest.approx(v, rel=1e-9, abs=1e-12), key


def test_extend_gives_the_same_bits_as_add_and_state_stays_bounded():
    rng = np.random.default_rng(7)
    t, ref, q = _case(rng, 5000)
    one = TrackingAccumulator(3, 1e-3)
    for k in range(len(t)):
        one.add(t[k], ref[k], q[k])
    assert one.metrics() == streamed_tracking_metrics(t, ref, q, 1e-3)
    long = TrackingAccumulator(3, 1e-3)
    for _ in range(60):                                        # 5 simulated minutes
        long.extend(t, ref, q)
    size = lambda a: sum(v.nbytes for v in vars(a).values() if isinstance(v, np.ndarray))
    assert size(long) == size(one)                             # preallocated, fixed
