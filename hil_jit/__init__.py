"""numba for the compiled kernels (plant substeps, firmware tick): cache, decorator, notice.

Import numba through this module (it sets the cache directory before numba reads it).

* ``jit``: ``numba.njit(cache=True)``: no fastmath, no parallel, so every kernel computes the
  same IEEE operations in the same order as the numpy expression it replaces (the reference
  traces hold the plant to 1e-12; hil_tests/plant_server/test_kernels.py compares each kernel
  with its numpy formula bit for bit).
* The cache: numba writes compiled kernels next to the source by default, which fails on a
  read-only install and litters a checkout. Unless ``NUMBA_CACHE_DIR`` is set, it goes to
  ``$XDG_CACHE_HOME/hil-workbench/numba`` (``~/.cache/hil-workbench/numba``).
* ``compiling_notice``: compiling the kernels on a first run (empty cache, or after the
  sources changed) takes seconds; loading them from the cache a few tens of milliseconds. A
  compile still running after a second prints one line to stderr saying so.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from pathlib import Path


def cache_dir() -> Path:
    """Where the compiled kernels are cached (``NUMBA_CACHE_DIR`` if the user has set it)."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "hil-workbench" / "numba"


if not os.environ.get("NUMBA_CACHE_DIR"):
    os.environ["NUMBA_CACHE_DIR"] = str(cache_dir())

import numba  # noqa: E402  (after NUMBA_CACHE_DIR)

if numba.config.CACHE_DIR != os.environ["NUMBA_CACHE_DIR"]:  # numba was imported before us
    numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]


def jit(fn):
    """Compile ``fn`` with numba, cached, IEEE-exact (no fastmath)."""
    return numba.njit(cache=True, fastmath=False, error_model="numpy")(fn)


NOTICE_AFTER_S = 1.0


@contextlib.contextmanager
def compiling_notice(what: str, typical_s: float, stream=None):
    """Print one line if the block is still running after ``NOTICE_AFTER_S``."""
    out = stream if stream is not None else sys.stderr

    def say() -> None:
        print(f"compiling {what} (first run, ~{typical_s:.0f} s; cached in {cache_dir()})",
              file=out, flush=True)

    timer = threading.Timer(NOTICE_AFTER_S, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
