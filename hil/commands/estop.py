"""``hil estop``: e-stop the controller: duty to zero within 5 ms, then SAFE_STOP."""

from __future__ import annotations

import argparse

from hil.commands._admin import add_state_verb

HELP = "e-stop the controller: duty to zero within 5 ms, then SAFE_STOP"


def add_parser(sub: argparse._SubParsersAction) -> None:
    add_state_verb(sub, "estop", HELP)
