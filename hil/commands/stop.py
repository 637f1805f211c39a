"""``hil stop``: stop the trajectory and hold."""

from __future__ import annotations

import argparse

from hil.commands._admin import add_state_verb

HELP = "stop the trajectory and hold"


def add_parser(sub: argparse._SubParsersAction) -> None:
    add_state_verb(sub, "stop", HELP)
