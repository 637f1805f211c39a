"""Errors raised by ``robot_model``: all subclass :class:`ValueError`.

Each message says what was given, what was expected and, where it helps, what to do.
"""

from __future__ import annotations


class RobotModelError(ValueError):
    """A robot description or an argument is wrong; the message says which and what to do."""


class URDFError(RobotModelError):
    """A URDF file cannot be read or does not describe a supported arm (names the file)."""
