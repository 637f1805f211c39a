"""Argument checks: the messages say what was given and what was expected."""

from __future__ import annotations

import numpy as np
import pytest

from robot_model import RobotModelError
from robot_model.validate import is_vec, matrix, positive, transform, vector


def test_vector_accepts_lists_and_copies_nothing_when_fast():
    a = np.zeros(3)
    assert is_vec(a, 3) and not is_vec(a.astype(np.float32), 3) and not is_vec([0, 0, 0], 3)
    assert vector([1, 2, 3], 3, "q").dtype == np.float64


@pytest.mark.parametrize("value, match", [
    ([1, 2], r"q must have shape \(3,\), got \(2,\)"),
    ([[1, 2, 3]], r"q must have shape \(3,\), got \(1, 3\); for a trajectory use the \*_batch"),
    (["a", "b", "c"], r"q must be 3 numbers \(in rad\)"),
    ([1, np.inf, 3], r"q must be finite, got inf at index 1"),
])
def test_vector_messages(value, match):
    with pytest.raises(RobotModelError, match=match):
        vector(value, 3, "q", "rad")


def test_matrix_transform_positive_messages():
    with pytest.raises(RobotModelError, match=r"Q must have shape \(N, 6\), got \(6,\)"):
        matrix(np.zeros(6), (None, 6), "Q")
    with pytest.raises(RobotModelError, match=r"Q must be finite, got nan at index 1, 2"):
        matrix([[0, 0, 0], [0, 0, np.nan]], (None, 3), "Q")
    R = np.eye(4)
    R[3, 0] = 1.0
    with pytest.raises(RobotModelError, match=r"last row \[0, 0, 0, 1\]"):
        transform(R)
    with pytest.raises(RobotModelError, match=r"dt must be a finite number > 0 \(in s\), got 0"):
        positive(0, "dt", "s")
    assert issubclass(RobotModelError, ValueError)
