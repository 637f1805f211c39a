"""Shared test helpers: free loopback ports, the repo root, and the interpreter to spawn."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS reported free (bind to port 0, read, release)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def python() -> str:
    return sys.executable


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


# Deterministic property tests: the same examples on every run and every machine.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("deterministic", derandomize=True, deadline=None,
                               print_blob=True)
_hyp_settings.load_profile("deterministic")
