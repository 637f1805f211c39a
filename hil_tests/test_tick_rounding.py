"""The one seconds-to-ticks rule (hil_timing.ticks): nearest, halves up, everywhere."""

from __future__ import annotations

import pytest

from controller_target.firmware import Firmware
from controller_target.hal.delay import delay_ticks, substep_offset
from controller_target.driver import transport_ticks
from controller_target.program import nominal_model
from controller_target.trace import TraceRing
from hil_config.schema import from_dict
from hil_timing.ticks import nearest_ticks, to_ticks
from plant_server.endpoint import switch_substeps


@pytest.mark.parametrize("duration_s, period_s, ticks", [
    (2.5e-3, 1e-3, 3),      # a half rounds up (Python's round(2.5) would give 2)
    (3.5e-3, 1e-3, 4),      # ... and not to even
    (0.5e-3, 1e-3, 1),
    (0.49e-3, 1e-3, 0),
    (10e-3, 1e-3, 10),      # 10 ms / 1 ms in floating point is 10, not 9
    (0.3, 0.1, 3),          # 0.3 / 0.1 = 2.9999999999999996
    (0.0, 1e-3, 0),
])
def test_nearest_whole_tick_halves_up(duration_s, period_s, ticks):
    assert to_ticks(duration_s, period_s) == ticks
    assert nearest_ticks(duration_s / period_s) == ticks


@pytest.mark.parametrize("bad", [(-1e-3, 1e-3), (float("nan"), 1e-3), (1e-3, 0.0),
                                 (1e-3, float("inf"))])
def test_refuses_negative_or_non_finite(bad):
    with pytest.raises(ValueError):
        to_ticks(*bad)


def test_every_conversion_gives_three_ticks_for_2_5_ms_at_1_ms():
    cfg = from_dict({"link": {"delay_ms": 2.5}})
    assert delay_ticks(2.5e-3, 1e-3) == 3
    assert transport_ticks(cfg) == 3
    assert substep_offset(2.5e3, 1e-3) == 3
    # the plant's lockstep switch: 125 us of firmware latency at 20 kHz physics = 2.5 substeps
    assert switch_substeps(from_dict({}), 20_000.0) == 3
    assert TraceRing(1, 1e-3, rate_hz=1 / 2.5e-3).decimation == 3


def test_smith_delay_from_the_toml_and_from_the_admin_agree():
    """The tracking metric's lag (whole ticks) of a 2.5 ms Smith delay: the TOML path and
    the admin ``set smith_delay_s`` path (hil tune) give the same 3 ticks."""
    cfg = from_dict({"controller": {"smith": {"enabled": True, "delay_s": 2.5e-3}}})
    toml = Firmware(cfg, nominal_model(cfg))
    assert toml.smith_p.delay_ticks == 2.5          # the predictor keeps the fraction
    assert toml.tracking.lag_ticks == 3
    cfg0 = from_dict({"controller": {"smith": {"enabled": True, "delay_s": 1e-3}}})
    admin = Firmware(cfg0, nominal_model(cfg0))
    reply = admin.apply_admin({"cmd": "set", "smith_delay_s": 2.5e-3})
    assert reply["ok"], reply
    assert admin.smith_p.delay_ticks == 2.5
    assert admin.tracking.lag_ticks == toml.tracking.lag_ticks == 3
