"""numba for the compiled kernels (plant substeps, firmware tick): cache, decorator, notice.

Import numba through this module (``from hil_jit import jit, numba``): it chooses the cache
directory before numba reads it. Importing ``hil_jit`` itself does not import numba (0.2-0.4
s): the ``hil`` parent process and the launcher use :func:`is_notice` without it; the first
use of ``jit`` or ``numba`` imports it.

* ``jit``: ``numba.njit(cache=True)``: no fastmath, no parallel, so every kernel computes the
  same IEEE operations in the same order as the numpy expression it replaces (the reference
  traces hold the plant to 1e-12; hil_tests/plant_server/test_kernels.py compares each kernel
  with its numpy formula bit for bit).
* The cache (:func:`cache_dir`, chosen once per process): numba writes compiled kernels next
  to the source by default, which fails on a read-only install and litters a checkout. The
  kernels go to ``$NUMBA_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/hil-workbench/numba``
  (``~/.cache/hil-workbench/numba``). If that directory cannot be written (a read-only home,
  a container with a read-only root), to ``<temp dir>/hil-workbench-<uid>/numba`` (private to
  the user, like the admin token's directory); if that cannot be written either, caching is
  off (every start compiles). Each fallback prints one line to stderr (``kernel cache: ...``).
* ``compiling_notice``: compiling the kernels on a first run (empty cache, or after the
  sources changed) takes seconds; loading them from the cache 0.2-0.6 s. A block still
  running after ``NOTICE_AFTER_S`` (1 s; ``$HIL_JIT_NOTICE_AFTER_S``, or the ``after_s``
  argument) prints one line to stderr saying which of the two it is doing.
* :func:`is_notice`: whether a line a program printed is one of these (``hil up`` shows
  them, prefixed with the program's name, while it waits for the programs).
"""

from __future__ import annotations

import contextlib
import os
import stat
import sys
import tempfile
import threading
from pathlib import Path

NOTICE_PREFIXES = ("compiling ", "loading ", "kernel cache: ", "pinocchio shim: ",
                   "numpy loops: ")


_switches_said: set[str] = set()


def switch_on(name: str, prefix: str, using: str) -> bool:
    """An on/off environment switch: ``0`` off, ``1`` or unset on; any other value is on,
    and one line per process names it (``PREFIX: NAME='x' is neither 0 (off) nor 1 (on);
    using USING``)."""
    flag = os.environ.get(name, "")
    if flag not in ("", "0", "1") and name not in _switches_said:
        _switches_said.add(name)
        say_line(f"{prefix}: {name}={flag!r} is neither 0 (off) nor 1 (on); using {using}")
    return flag != "0"


def say_line(line: str, stream=None) -> None:
    """Write one whole line (one write call, then a flush): the programs' threads print their
    notices at the same time (the shim's build beside the kernels' compile), and ``print``'s
    separate writes of the text and the newline let two lines run into one."""
    out = stream if stream is not None else sys.stderr
    out.write(line + "\n")
    out.flush()


def _notice_after_s() -> float:
    try:
        return float(os.environ.get("HIL_JIT_NOTICE_AFTER_S") or 1.0)
    except ValueError:
        return 1.0


NOTICE_AFTER_S = _notice_after_s()

_UNSET = object()
_chosen = _UNSET           # the process's cache directory (None: caching off), once chosen
_dispatchers: list = []    # every jit kernel of this process (compiling_notice reads their caches)
_module = None             # numba, once imported by _numba


def is_notice(line: str) -> bool:
    """Is ``line`` (a program's stderr line) a compile notice or a cache fallback line?"""
    return line.startswith(NOTICE_PREFIXES)


def _unwritable(d: Path) -> str | None:
    """Why ``d`` cannot hold the cache (None: it can): created if missing, a file written."""
    try:
        d.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=d).close()
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def _private_unwritable(d: Path) -> str | None:
    """As :func:`_unwritable`, for a directory under a shared temp dir: its parent must be
    this user's and writable by no one else (numba's cache files are pickles: whoever can
    write them runs code in the programs)."""
    try:
        d.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = d.parent.lstat()
    except OSError as exc:
        return exc.strerror or str(exc)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
        return (f"{d.parent} is not a private directory of this user (owner uid {st.st_uid}, "
                f"mode {stat.S_IMODE(st.st_mode):o})")
    return _unwritable(d)


def choose_cache_dir(environ=None, tempdir: str | None = None) -> tuple[Path | None, list[str]]:
    """The cache directory by the rule above (None: caching off) and the lines that say why
    it is not the first choice (one per fallback; none if it is)."""
    env = os.environ if environ is None else environ
    if env.get("NUMBA_CACHE_DIR"):
        first = Path(env["NUMBA_CACHE_DIR"])
    else:
        base = env.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        first = Path(base) / "hil-workbench" / "numba"
    why = _unwritable(first)
    if why is None:
        return first, []
    try:
        temp = Path(tempdir or tempfile.gettempdir()) / f"hil-workbench-{os.getuid()}" / "numba"
        why_temp = _private_unwritable(temp)
    except OSError as exc:   # no usable temp dir at all
        temp, why_temp = Path(tempdir or "(temp dir)"), exc.strerror or str(exc)
    if why_temp is None:
        return temp, [f"kernel cache: cannot write {first} ({why}); caching in {temp} instead"]
    return None, [f"kernel cache: cannot write {first} ({why}) nor {temp} ({why_temp}); caching "
                  "off: the kernels compile at every start"]


def cache_dir() -> Path | None:
    """Where this process caches compiled kernels (None: caching off); chosen at the first
    call, which prints the fallback lines."""
    global _chosen
    if _chosen is _UNSET:
        d, lines = choose_cache_dir()
        for line in lines:
            say_line(line)
        _chosen = d
    return _chosen


def _numba():
    """numba, imported with the cache directory set (NUMBA_CACHE_DIR: numba reads it at import
    and again at each compile)."""
    global _module
    if _module is not None:
        return _module
    d = cache_dir()
    if d is not None:
        os.environ["NUMBA_CACHE_DIR"] = str(d)
    else:
        os.environ.pop("NUMBA_CACHE_DIR", None)
    import numba
    numba.config.CACHE_DIR = os.environ.get("NUMBA_CACHE_DIR", "")  # numba imported before us
    _module = numba
    return numba


def jit(fn):
    """Compile ``fn`` with numba, cached (unless caching is off), IEEE-exact (no fastmath)."""
    numba = _numba()
    d = numba.njit(cache=cache_dir() is not None, fastmath=False, error_model="numpy")(fn)
    _dispatchers.append(d)
    return d


def __getattr__(name: str):
    if name == "numba":
        return _numba()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _all_cached() -> bool:
    """Does the cache hold every kernel of this process for its current source? (numba's
    cache index; False if it cannot be read)."""
    if cache_dir() is None:
        return False
    try:
        return all(d._cache._cache_file._load_index() for d in _dispatchers)
    except Exception:   # numba's internals: any doubt reads as compiling
        return False


@contextlib.contextmanager
def compiling_notice(what: str, typical_s: float, stream=None, after_s: float | None = None,
                     compiling: bool = False):
    """Print one line if the block is still running after ``after_s`` (default
    ``NOTICE_AFTER_S``): ``compiling WHAT ...`` or, if the cache holds every kernel (and not
    ``compiling``: the caller knows it builds), ``loading WHAT from the cache ...``."""
    out = stream if stream is not None else sys.stderr
    after_s = NOTICE_AFTER_S if after_s is None else after_s

    def say() -> None:
        d = cache_dir()
        if d is None:
            line = f"compiling {what} (~{typical_s:.0f} s; caching off: every start compiles)"
        elif not compiling and _all_cached():
            line = f"loading {what} from the cache in {d} (compiled on an earlier run)"
        else:
            line = f"compiling {what} (first run, ~{typical_s:.0f} s; cached in {d})"
        say_line(line, out)

    timer = threading.Timer(after_s, say)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
