"""Torque saturation."""

import numpy as np
from numpy.testing import assert_array_equal

from controller_target.control.saturation import saturate


def test_clip_and_flag_per_joint():
    tau, flag = saturate(np.array([200.0, -200.0, 149.0, -150.0]), np.full(4, 150.0))
    assert_array_equal(tau, [150.0, -150.0, 149.0, -150.0])
    assert_array_equal(flag, [True, True, False, False])


def test_per_joint_limits():
    tau, flag = saturate(np.array([5.0, 5.0]), np.array([10.0, 2.5]))
    assert_array_equal(tau, [5.0, 2.5])
    assert_array_equal(flag, [False, True])
