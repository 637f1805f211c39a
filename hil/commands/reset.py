"""``hil reset``: leave SAFE_STOP: the controller passes INIT_CHECK again."""

from __future__ import annotations

import argparse

from hil.commands._admin import add_state_verb

HELP = "leave SAFE_STOP: the controller passes INIT_CHECK again"


def add_parser(sub: argparse._SubParsersAction) -> None:
    add_state_verb(sub, "reset", HELP)
