"""Start the real programs as OS processes for end-to-end tests (bounded in time), with the
launcher's :class:`~hil.runners.launcher.Child` (the class ``hil up`` runs them with)."""

from __future__ import annotations

from pathlib import Path

from hil.runners.launcher import Child

REPO = Path(__file__).resolve().parents[1]


def program(module: str, *args: str, env: dict | None = None) -> Child:
    """``python -m MODULE ARGS`` from the repo root; ``with`` kills it at the end."""
    return Child(module, module, list(args), env=env, cwd=REPO)


def ready(child: Child, timeout_s: float = 30.0) -> Child:
    """``child`` once its ready line is out (``child.port`` is its address's port)."""
    child.wait_ready(timeout_s)
    return child


def plant(*args: str) -> Child:
    return ready(program("plant_server", "--port", "0", *args))
