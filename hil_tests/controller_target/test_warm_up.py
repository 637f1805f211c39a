"""The controller's realtime warm-up (controller_target/executive.py warm_up) runs a
session's start on a throwaway firmware: the real one is untouched and nothing is logged."""

import logging

from hil_config.schema import Config

from controller_target.executive import warm_up
from controller_target.firmware import Firmware
from controller_target.program import nominal_model


def test_the_firmware_warm_up_reaches_running_on_a_twin_and_logs_nothing(caplog):
    cfg = Config()
    fw = Firmware(cfg, nominal_model(cfg))
    with caplog.at_level(logging.DEBUG, logger="controller"):
        ticks = warm_up(cfg, fw)
    assert ticks > round(cfg.scenario.start_delay_s / cfg.controller.period_s)
    assert caplog.records == [] and not logging.getLogger("controller").disabled
    assert fw.sm.state.value == "BOOT" and fw.tick_k == 0 and not fw.events
