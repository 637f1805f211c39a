"""The safety state machine's states and events (the table and the checks are in
:mod:`controller_target.safety`). A module of their own, without numba's kernels, so that
``hil``'s parent processes (the fault matrix's rows, reports) name them without importing
numba."""

from __future__ import annotations

import enum


class State(str, enum.Enum):
    """Safety states; the value is the name used in logs and the admin endpoint."""

    BOOT = "BOOT"
    INIT_CHECK = "INIT_CHECK"
    READY = "READY"
    RUNNING = "RUNNING"
    HOLD = "HOLD"
    ESTOP = "ESTOP"
    SAFE_STOP = "SAFE_STOP"


class Event(str, enum.Enum):
    """Events the executive, the link, the checks and the admin endpoint feed the machine."""

    FRAMES_OK = "frames_ok"              # INIT_CHECK passed: frames valid, q in limits, temp ok
    INIT_FAILED = "init_failed"          # INIT_CHECK failed
    START = "start"                      # start / resume the trajectory
    STOP = "stop"                        # stop and hold
    TRAJECTORY_DONE = "trajectory_done"  # the reference has ended
    ESTOP_REQUEST = "estop_request"      # operator e-stop (admin, hil estop)
    STALE_DATA = "stale_data"            # no new state frame for more than stale_ticks
    SOFT_LIMIT = "soft_limit"            # q outside the soft limits
    TORQUE_ASSERT = "torque_assert"      # |law output| above its assertion limit
    NON_FINITE = "non_finite"            # NaN / inf in a frame or in the law
    OVER_TEMPERATURE = "over_temperature"  # winding estimate at or above temp_limit_c
    BYTE_ORDER = "byte_order"            # the plant speaks big-endian
    PROTOCOL_ERROR = "protocol_error"    # any other frame the decoder rejects
    LINK_LOST = "link_lost"              # the TCP link to the plant closed
    DRIVES_OFF = "drives_off"            # the plant stopped applying the commands (its drives
                                         # are off: drive watchdog, rejected commands)
    LINK_UP = "link_up"                  # the link is (re)connected / the first frame came
    RESET = "reset"                      # operator reset after a fault
    DUTY_ZEROED = "duty_zeroed"          # the e-stop ramp has reached zero duty
