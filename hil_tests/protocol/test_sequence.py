"""The framed wire's sequence-gap tracker: repeats dropped, forward gaps counted, 32-bit wrap."""

from protocol import SequenceTracker


def feed(seqs, tracker=None):
    t = tracker or SequenceTracker()
    dropped = [s for s in seqs if t.duplicate(s)]
    return t, dropped


def test_an_unbroken_stream_counts_nothing():
    t, dropped = feed(range(100))
    assert (t.duplicated, t.missing, dropped) == (0, 0, [])


def test_a_repeat_is_dropped_and_counted():
    t, dropped = feed([5, 6, 6, 6, 7])
    assert dropped == [6, 6]
    assert (t.duplicated, t.missing) == (2, 0)


def test_a_forward_gap_counts_the_frames_skipped():
    t, _ = feed([10, 11, 15, 16, 20])
    assert t.missing == 3 + 3


def test_the_32_bit_wrap_is_no_gap():
    t, dropped = feed([0xFFFFFFFE, 0xFFFFFFFF, 0, 1])
    assert (t.duplicated, t.missing, dropped) == (0, 0, [])


def test_a_gap_across_the_wrap_counts_only_what_is_missing():
    t, _ = feed([0xFFFFFFFE, 2])           # 0xFFFFFFFF, 0, 1 lost
    assert t.missing == 3


def test_a_duplicate_across_the_wrap():
    t, dropped = feed([0xFFFFFFFF, 0, 0])
    assert dropped == [0] and t.duplicated == 1 and t.missing == 0


def test_a_late_frame_is_kept_and_no_gap_is_counted_for_it():
    # 3 arrives after 4 (reordered): it is not a duplicate, going back is no gap; the
    # tracker follows it, so 5 after 3 counts 4 as missing (the rule the counters have
    # always followed: a reorder shows up as one missing frame)
    t, dropped = feed([1, 2, 4, 3, 5])
    assert dropped == []
    assert (t.duplicated, t.missing) == (0, 1 + 1)


def test_a_reorder_across_the_wrap_is_no_gap():
    t, dropped = feed([0xFFFFFFFF, 1, 0])
    assert dropped == [] and t.missing == 1   # 0 skipped on the way to 1; going back: none


def test_reset_starts_a_new_connection_and_keeps_the_counters():
    t, _ = feed([1, 1, 5])
    assert (t.duplicated, t.missing) == (1, 3)
    t.reset()
    _, dropped = feed([5, 100, 100], t)      # 5 again after a reset: not a duplicate
    assert dropped == [100]
    assert (t.duplicated, t.missing) == (2, 3 + 94)
