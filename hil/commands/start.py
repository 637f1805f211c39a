"""``hil start``: start (or resume) the trajectory."""

from __future__ import annotations

import argparse

from hil.commands._admin import add_state_verb

HELP = "start (or resume) the trajectory"


def add_parser(sub: argparse._SubParsersAction) -> None:
    add_state_verb(sub, "start", HELP)
