"""Delay lines in ticks, and the delay -> ticks / substeps conversions."""

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from controller_target.hal import ParameterError
from controller_target.hal.delay import (DelayLine, delay_ticks, firmware_delay_us, ms_to_ticks,
                                         substep_offset, us_to_ticks)


def test_delay_line_returns_the_value_from_ticks_ago():
    line = DelayLine(3, fill=-1)
    assert [line.push(k) for k in range(8)] == [-1, -1, -1, 0, 1, 2, 3, 4]
    assert line.ticks == 3 and len(line) == 3


def test_zero_ticks_passes_through():
    line = DelayLine(0, fill=99)
    assert [line.push(k) for k in range(3)] == [0, 1, 2]


def test_arrays_are_copied_on_the_way_in():
    line = DelayLine(1, fill=np.zeros(2))
    x = np.array([1.0, 2.0])
    assert_array_equal(line.push(x), [0.0, 0.0])
    x[:] = 7.0
    assert_array_equal(line.push(x), [1.0, 2.0])


def test_reset_refills():
    line = DelayLine(2, fill=0)
    line.push(5)
    line.push(6)
    line.reset()
    assert line.push(7) == 0
    line.reset(fill=None)
    line.reset(fill=3)
    assert [line.push(1), line.push(2), line.push(3)] == [3, 3, 1]


@pytest.mark.parametrize("delay_s,period_s,ticks", [
    (0.0, 1e-3, 0), (0.010, 1e-3, 10), (0.0004, 1e-3, 0), (0.0005, 1e-3, 1), (0.0006, 1e-3, 1),
    (0.0149, 1e-3, 15), (0.0201, 0.01, 2), (0.003, 0.001, 3),
])
def test_delay_ticks_round_to_nearest_halves_up(delay_s, period_s, ticks):
    assert delay_ticks(delay_s, period_s) == ticks


def test_unit_helpers():
    assert us_to_ticks(125.0, 1e-3) == 0
    assert us_to_ticks(500.0, 1e-3) == 1
    assert ms_to_ticks(20.0, 1e-3) == 20
    assert ms_to_ticks(10.0, 1e-3) == 10


def test_substep_offset_of_the_seed_delays_at_5_khz():
    from hil_config.schema import DelayConfig

    total = firmware_delay_us(DelayConfig())
    assert total == 125.0  # 5 + 20 + 100 us, seed 002 section 6.2
    assert substep_offset(total, 1 / 5000) == 1   # round(125 / 200) = round(0.625)
    assert substep_offset(total, 1 / 20000) == 3  # round(125 / 50) = round(2.5) -> 3 (halves up)
    assert substep_offset(0.0, 1 / 5000) == 0
    assert substep_offset(90.0, 1 / 5000) == 0


def test_bad_arguments():
    with pytest.raises(ParameterError, match="ticks = -1: expected a whole number of ticks >= 0"):
        DelayLine(-1)
    with pytest.raises(ParameterError, match="ticks = 1.5"):
        DelayLine(1.5)
    with pytest.raises(ParameterError, match="delay_s = -0.001: expected a finite delay >= 0"):
        delay_ticks(-0.001, 1e-3)
    with pytest.raises(ParameterError, match="period_s = 0.0: expected a finite period > 0"):
        delay_ticks(0.001, 0.0)
