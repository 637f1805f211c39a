"""Encoder: counts against hand calculations, quantisation, sign of G, 32-bit wrap-around."""

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from controller_target.hal import ParameterError
from controller_target.hal.encoder import (EncoderParams, EncoderReader, counter_value,
                                           joint_to_counts, wrap_int32)

# G = 10, 100 lines: 400 counts per motor revolution, 4000 per joint revolution.
CPR = 4000 / (2 * math.pi)  # 636.6197723675813 counts/rad


def params(g=(10.0, -10.0), lines=100.0, offset=0):
    return EncoderParams(gear_ratio=np.array(g), lines=np.full(len(g), lines), offset_counts=offset)


def test_counts_per_rad_and_resolution_by_hand():
    p = params()
    assert_allclose(p.counts_per_rad, [CPR, -CPR], rtol=1e-15)
    assert_allclose(p.resolution_rad, [2 * math.pi / 4000] * 2, rtol=1e-15)


def test_hand_computed_counts_positive_and_negative_gear():
    p = params()
    # 0.1 rad * 636.62 = 63.66 -> floor 63; with G < 0: -63.66 -> floor -64
    assert_array_equal(joint_to_counts(np.array([0.1, 0.1]), p), [63, -64])
    assert_array_equal(joint_to_counts(np.array([-0.1, -0.1]), p), [-64, 63])
    # one full joint revolution is exactly 4 * lines * |G| counts
    assert_array_equal(joint_to_counts(np.array([2 * math.pi + 1e-9, 0.0]), p), [4000, 0])


def test_puma_joint2_counts():
    # PUMA560 joint 2: G = 107.815, 250 lines -> 107815 counts per joint revolution.
    p = EncoderParams(np.array([107.815]), np.array([250.0]), 0)
    assert joint_to_counts(np.array([1.0]), p)[0] == math.floor(107815 / (2 * math.pi))  # 17159


def test_quantisation_step_is_the_resolution():
    p = params(g=(10.0,))
    reader = EncoderReader(p)
    qs = np.linspace(0.0, 0.02, 2001)
    read = np.array([reader.read(counter_value(np.array([q]), p))[0] for q in qs])
    steps = np.unique(np.round(np.diff(read), 12))
    assert_allclose(steps[steps > 0], [p.resolution_rad[0]], rtol=1e-9)
    err = qs - read
    assert (err >= -1e-12).all() and (err < p.resolution_rad[0]).all()


def test_negative_gear_reads_back_the_joint_angle():
    p = params(g=(-10.0,))
    for q in (0.3, -0.7, 1.234):
        qr = EncoderReader(p).read(counter_value(np.array([q]), p))[0]
        assert abs(qr - q) <= p.resolution_rad[0]


def test_wrap_int32():
    assert_array_equal(wrap_int32([2**31 - 1, 2**31, 2**32 + 5, -2**31 - 1]),
                       [2**31 - 1, -2**31, 5, 2**31 - 1])
    assert wrap_int32([0]).dtype == np.int32


def test_wrap_around_with_offset_near_2_31_gives_continuous_q():
    offset = 2**31 - 50
    p = params(g=(10.0, -10.0), offset=offset)
    reader = EncoderReader(p)
    qs = np.linspace(-0.2, 0.2, 401)  # +-127 counts: crosses 2^31 on joint 1, and back
    regs, out = [], []
    for q in np.concatenate([qs, qs[::-1]]):
        r = counter_value(np.array([q, q]), p)
        regs.append(r)
        out.append(reader.read(r))
    regs, out = np.array(regs, dtype=np.int64), np.array(out)
    assert regs[:, 0].min() < -2**31 + 100 and regs[:, 0].max() > 2**31 - 100  # it did wrap
    q_all = np.concatenate([qs, qs[::-1]])
    assert np.abs(out - q_all[:, None]).max() <= p.resolution_rad[0]
    assert np.abs(np.diff(out, axis=0)).max() < 3 * p.resolution_rad[0]


def test_first_reading_is_referred_to_the_offset_even_across_the_wrap():
    p = params(g=(10.0,), offset=2**31 - 10)
    reg = counter_value(np.array([0.1]), p)  # 63 counts: the register has wrapped negative
    assert reg[0] < 0
    assert_array_equal(EncoderReader(p).read(reg), [63 / CPR])


def test_reset_forgets_history_and_position_counts():
    p = params(g=(10.0,))
    r = EncoderReader(p)
    r.read(counter_value(np.array([0.5]), p))
    assert_array_equal(r.position_counts, [318])
    r.reset()
    assert_array_equal(r.position_counts, [0])


def test_bad_parameters_say_what_was_expected():
    with pytest.raises(ParameterError, match=r"gear_ratio\[1\] is 0"):
        params(g=(10.0, 0.0))
    with pytest.raises(ParameterError, match=r"lines must have shape \(2,\), got \(3,\)"):
        EncoderParams(np.array([1.0, 2.0]), np.ones(3), 0)
    with pytest.raises(ParameterError, match=r"raw_counts must have shape \(2,\)"):
        EncoderReader(params()).read([1])


def test_from_config_takes_lines_from_the_drive_unless_set():
    from hil_config.schema import EncoderConfig

    class Drive:
        gear_ratio = np.array([10.0, -20.0])
        encoder_lines = np.array([100.0, 100.0])

    assert_array_equal(EncoderParams.from_config(EncoderConfig(), Drive()).lines, [100, 100])
    assert_array_equal(EncoderParams.from_config(EncoderConfig(lines=500.0), Drive()).lines,
                       [500, 500])
