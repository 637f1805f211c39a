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


@pytest.mark.parametrize("seed", range(4))
def test_folds_between_deadlines_give_the_batch_metrics_and_leave_the_ticks_alone(seed):
    """Realtime: add() never folds a block (it did, 0.5 ms inside a tick every 1024); the
    loop's maybe_fold does when the slack allows, add() only once 4 blocks wait. Whatever
    the slack, the metrics are the batch ones."""
    rng = np.random.default_rng(seed)
    N = 3000
    t, ref, q = _case(rng, N)
    acc = TrackingAccumulator(3, 1e-3, block=100, lag_ticks=2)
    acc.fold_between_deadlines()
    folds_in_add = folds_between = 0
    for k in range(N):
        before = acc.count
        acc.add(t[k], ref[k], q[k])
        folds_in_add += acc.count != before
        slack = 0.0 if k < 1000 else float(rng.uniform(0, 1e-3))   # none at first
        before = acc.count
        assert acc.maybe_fold(slack) == (acc.count != before)
        folds_between += acc.count != before
        assert acc.m < 400                                      # 4 blocks at most
    assert folds_in_add == 2 and folds_between > 10              # forced twice, in the first 1000
    assert acc.longest_fold_s < 1e-2
    want = tracking_metrics(t, ref, q, lag_ticks=2)
    for g, w in zip(acc.metrics(), want):
        for key, v in w.items():
            assert g[key] is None if v is None else g[key] == pytest.approx(v, rel=1e-9, abs=1e-12), key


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
