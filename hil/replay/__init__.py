"""The engines of ``hil replay`` (the command, its arguments and printing, is
``hil/commands/replay.py``): ``summary`` recomputes the report, ``check`` re-drives the
firmware, ``serve`` serves the recorded plant through plant_server's own shell, ``export``
writes the time series."""

from hil.replay.check import check
from hil.replay.export import export
from hil.replay.summary import summary

__all__ = ["check", "export", "summary"]
