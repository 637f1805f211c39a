"""The workbench: the ``hil`` command (launcher, tuning, replay, faults, benchmarks)."""

__version__ = "0.1.0"
