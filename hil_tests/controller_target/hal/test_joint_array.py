"""The shared parameter checks of controller_target (hal/__init__.py)."""

import numpy as np
import pytest

from controller_target.hal import ParameterError, joint_array, whole_number


def test_scalar_is_broadcast_and_result_is_read_only():
    a = joint_array(2.0, 3, "kp")
    assert a.tolist() == [2.0, 2.0, 2.0] and a.dtype == np.float64
    with pytest.raises(ValueError):
        a[0] = 1.0


@pytest.mark.parametrize("x,n,kw,match", [
    ([1.0, 2.0], 3, {}, r"kp must have shape \(3,\), got \(2,\)"),
    ([1.0, np.nan], 2, {}, r"kp\[1\] is nan: expected a finite number"),
    ([1.0, -1.0], 2, {"min_value": 0.0}, r"kp\[1\] = -1.0: expected a value >= 0"),
    ([1.0, 0.0], 2, {"min_value": 0.0, "strict": True}, r"kp\[1\] = 0.0: expected a value > 0"),
    ("ab", 2, {}, "kp must be numbers"),
    (1.0, None, {}, "one value per joint"),
])
def test_errors_name_the_parameter(x, n, kw, match):
    with pytest.raises(ParameterError, match=match):
        joint_array(x, n, "kp", **kw)


def test_whole_number():
    assert whole_number(3, "ticks", 0) == 3 and whole_number(4.0, "ticks", 0) == 4
    for bad in (-1, 1.5, True, float("nan"), "3"):
        with pytest.raises(ParameterError, match=r"expected a whole number of ticks >= 0"):
            whole_number(bad, "ticks", 0, "ticks")
