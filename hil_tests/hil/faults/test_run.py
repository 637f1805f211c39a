"""hil/faults/run.py without running a row: the closing summary line of ``hil faults
matrix`` (the rows themselves are tested in hil_tests/network/)."""

from hil.faults.rows import RowResult
from hil.faults.run import summary


def outcome(row, passed=True, skipped=False):
    return RowResult(row, "fault", "expected", "outcome", passed,
                     figures={"skipped": True} if skipped else {})


def test_every_row_passed():
    assert summary([outcome(f"r{i}") for i in range(17)]) == "17/17 passed"


def test_failed_rows_are_named():
    rows = [outcome("latency", passed=False), outcome("slicer"), outcome("stall", passed=False)]
    assert summary(rows) == "1/3 passed; FAIL: latency, stall"


def test_rows_not_judged_are_counted_apart():
    rows = [outcome("slicer"), outcome("latency", passed=False, skipped=True)]
    assert summary(rows) == "1/1 passed; 1 not judged (skip)"
