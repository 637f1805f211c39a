"""Pinocchio's ABA, RNEA and gravity callable from numba kernels: a small C++ shim, built on
first use.

numba cannot call Pinocchio's Python bindings, so a kernel that needs the ABA ends where
the ABA begins, and the plant's substep loop stays Python (two kernel calls, ``np.tanh``
and ``pinocchio.aba`` per substep). ``pinocchio_shim.cpp`` (beside this file) exposes
``hil_aba``, ``hil_rnea`` and ``hil_gravity`` on a handle (the model and a private Data):
Pinocchio's own functions, compiled from the installed wheel's headers, the RNEA and the
gravity linked to the library's exported instantiations (the ones the bindings call), the
ABA from the same source with the same flags (the bindings carry their own copy of it). A
kernel can then run friction, the ABA and the integration of a substep in one call.

* :func:`shim` builds the shim once per source, pin, Python and checkout (``g++``, the
  headers of the installed ``pin`` wheel, Eigen's from ``cmeel-eigen``, Python's), into the
  kernel cache directory (:func:`hil_jit.cache_dir`), named by a hash of everything that
  goes into it; a file lock keeps two programs from building it at once; a build takes
  ~6 s on 2 vCPUs and prints one line (``compiling the Pinocchio shim ...``). Where it cannot
  be built or loaded (no compiler, no headers, a failed build: remembered, not retried at
  every start) it returns None after one line on stderr saying why (``pinocchio shim:
  ...``); ``HIL_PINOCCHIO_SHIM=0`` turns it off quietly. The callers then use the bindings,
  slower, with the same results.
* :func:`dynamics_for` gives a :class:`Dynamics` on a model, after checking on fixed
  states that the shim's three functions equal the bindings' bit for bit (else None, with a
  line); its ``table`` (int64: the handle and the functions' addresses) is what kernels
  take, and :func:`shim_aba`, :func:`shim_rnea`, :func:`shim_gravity` call through it on
  C-contiguous float64 arrays of the model's ``nv``.

Importing this module imports numba (the kernels' modules import it; the ``hil`` parent
and the launcher do not).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
import weakref
from pathlib import Path

import numpy as np

from hil_jit import cache_dir, compiling_notice, jit, numba, say_line, switch_on

SOURCE = Path(__file__).with_name("pinocchio_shim.cpp")
MODULE = "hil_pinocchio_shim"
DISABLE_ENV = "HIL_PINOCCHIO_SHIM"      # "0": do not build or use the shim
BUILD_S = 6                             # a build on 2 vCPUs (g++ -O2): 6.4 s, 1.1 GB
FALLBACK = "the kernels call Pinocchio through its Python bindings (slower, the same results)"
HANDLE, ABA_FN, RNEA_FN, GRAVITY_FN = range(4)   # Dynamics.table
_UNSET = object()
_loaded = _UNSET                         # the module, None (unavailable), once tried


def _say(why: str) -> None:
    say_line(f"pinocchio shim: {why}; {FALLBACK}")


def _prefix() -> Path:
    """The pin wheel's install prefix (``cmeel.prefix``): include/, lib/."""
    import pinocchio
    p = Path(pinocchio.__file__).resolve()
    for parent in p.parents:
        if (parent / "include" / "pinocchio").is_dir() and (parent / "lib").is_dir():
            return parent
    raise FileNotFoundError(f"no include/pinocchio above {p}")


def _eigen_include(prefix: Path) -> Path:
    for d in (prefix / "include" / "eigen3", prefix / "include"):
        if (d / "Eigen" / "Core").is_file():
            return d
    raise FileNotFoundError(f"no Eigen headers in {prefix / 'include'} (the cmeel-eigen "
                            "package provides them: pip install cmeel-eigen)")


def _python_include() -> Path:
    d = Path(sysconfig.get_paths()["include"])
    if not (d / "Python.h").is_file():
        raise FileNotFoundError(f"no Python headers (no {d / 'Python.h'}: install Python's "
                                "development package)")
    return d


def _boost_python(lib: Path) -> str:
    py = sys.version_info
    name = f"boost_python{py.major}{py.minor}"
    if not (lib / f"lib{name}.so").exists():
        raise FileNotFoundError(f"no lib{name}.so in {lib}")
    return name


def build_command(out: Path) -> list[str]:
    """The g++ command that builds the shim into ``out``."""
    prefix = _prefix()
    lib = prefix / "lib"
    return ["g++", "-O2", "-std=c++17", "-shared", "-fPIC",
            "-DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", "-DBOOST_MPL_LIMIT_LIST_SIZE=30",
            "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30", "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
            "-DBOOST_FUSION_INVOKE_MAX_ARITY=12", "-w",
            f"-I{prefix / 'include'}", f"-I{_eigen_include(prefix)}", f"-I{_python_include()}",
            str(SOURCE), f"-L{lib}", "-lpinocchio_default", f"-l{_boost_python(lib)}",
            f"-Wl,-rpath,{lib}", "-o", str(out)]


def _key() -> str:
    """What the built shim depends on: its source, the command (the checkout's and the
    wheel's paths), pin's and Python's builds, the libraries it links."""
    import pinocchio
    h = hashlib.sha256(SOURCE.read_bytes())
    lib = _prefix() / "lib"
    parts = [pinocchio.__version__, sys.version, sysconfig.get_config_var("EXT_SUFFIX"),
             " ".join(build_command(Path("out")))]
    for name in ("libpinocchio_default.so", f"lib{_boost_python(lib)}.so"):
        real = (lib / name).resolve()
        st = real.stat()
        parts.append(f"{real}:{st.st_size}:{st.st_mtime_ns}")
    for part in parts:
        h.update(str(part).encode())
    return h.hexdigest()[:16]


@contextlib.contextmanager
def _locked(path: Path):
    import fcntl
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _compile_error(res: subprocess.CompletedProcess) -> str:
    lines = [x.strip() for x in res.stderr.splitlines() if x.strip()]
    first = next((x for x in lines if re.search(r"\berror\b", x)), lines[-1] if lines else
                 "(no output: killed? a build needs about 1.1 GB of memory)")
    return f"g++ failed (exit {res.returncode}): {first}"


def _build(d: Path) -> Path:
    """The shim for this machine in ``d``: built unless already there, or failed before
    (``<name>.failed`` keeps why; delete it to try again). Raises with the reason."""
    key = _key()
    out = d / f"{MODULE}-{key}{sysconfig.get_config_var('EXT_SUFFIX')}"
    failed = out.with_name(out.name + ".failed")
    if out.is_file():
        return out
    d.mkdir(parents=True, exist_ok=True)
    with _locked(d / f"{MODULE}.lock"):
        if out.is_file():      # another program built it while we waited
            return out
        if failed.is_file():
            raise RuntimeError(f"{failed.read_text().strip()} (an earlier build; remove "
                               f"{failed} to try again)")
        if shutil.which("g++") is None:
            raise RuntimeError("no C++ compiler (g++) on PATH")
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        try:
            with compiling_notice("the Pinocchio shim", BUILD_S, compiling=True):
                res = subprocess.run(build_command(tmp), capture_output=True, text=True,
                                     timeout=600)
            if res.returncode != 0:
                why = _compile_error(res)
                failed.write_text(why + "\n")
                raise RuntimeError(why)
            os.replace(tmp, out)
        finally:
            tmp.unlink(missing_ok=True)
    return out


def _load(path: Path):
    import importlib.machinery
    import importlib.util
    loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
    spec = importlib.util.spec_from_file_location(MODULE, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def _build_and_load(d: Path):
    path = _build(d)
    try:
        return _load(path)
    except ImportError:          # a stale or broken file: build it again, once
        path.unlink(missing_ok=True)
        return _load(_build(d))


_lock = threading.Lock()   # one build per process: prefetch's thread and the callers


def prefetch() -> None:
    """Start :func:`shim` in a daemon thread, so that a first run builds the shim (g++, in
    its own process, on the other CPU) while this process compiles its kernels; a later
    :func:`shim` waits for that build. Nothing if it has been tried already."""
    if _loaded is _UNSET and os.environ.get(DISABLE_ENV, "") != "0":   # (shim() says a bad value)
        threading.Thread(target=shim, name="pinocchio-shim-build", daemon=True).start()


def shim():
    """The shim module (built or loaded once per process), or None (module docstring)."""
    if _loaded is not _UNSET:
        return _loaded
    with _lock:
        return _loaded if _loaded is not _UNSET else _shim()


def _shim():
    global _loaded
    mod = None
    if switch_on(DISABLE_ENV, "pinocchio shim", "the shim"):
        d = cache_dir()
        tmp = None
        try:
            if d is None:   # caching off: build into a private temp dir, every start
                tmp = Path(tempfile.mkdtemp(prefix="hil-pinocchio-shim-"))
                d = tmp
            mod = _build_and_load(d)
        except Exception as exc:   # any failure: the bindings, with a line saying why
            _say(f"not available ({exc})")
        finally:
            if tmp is not None:    # loaded or not: the mapping outlives the file
                shutil.rmtree(tmp, ignore_errors=True)
    _loaded = mod
    return mod


_PTRS5 = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 5)
_PTRS3 = ctypes.CFUNCTYPE(None, *[ctypes.c_void_p] * 3)


def _same_as_bindings(mod, model, handle: int, addresses) -> str | None:
    """None if the shim's functions equal the bindings' bit for bit on a few fixed states of
    ``model``, else what differs."""
    import pinocchio as pin
    aba, rnea, grav = _PTRS5(addresses[0]), _PTRS5(addresses[1]), _PTRS3(addresses[2])
    data = model.createData()
    rng = np.random.default_rng(20261218)
    nv = model.nv
    for _ in range(8):
        q, v, x = (rng.normal(0.0, s, nv) for s in (1.5, 2.0, 20.0))
        for name, fn, args, want in (
                ("aba", aba, (q, v, x), pin.aba(model, data, q, v, x)),
                ("rnea", rnea, (q, v, x), pin.rnea(model, data, q, v, x)),
                ("gravity", grav, (q,), pin.computeGeneralizedGravity(model, data, q))):
            out = np.empty(nv)
            fn(handle, *(a.ctypes.data for a in args), out.ctypes.data)
            if not np.array_equal(out.view(np.uint64), np.asarray(want).view(np.uint64)):
                return f"its {name} differs from pinocchio.{name} in the last bits"
    return None


class Dynamics:
    """The shim's functions on ``model`` (a ``pinocchio.Model``, kept alive here) with a
    private Data: ``table`` for the kernels (:data:`HANDLE`, :data:`ABA_FN`,
    :data:`RNEA_FN`, :data:`GRAVITY_FN`). Raises ValueError if the shim cannot serve it."""

    def __init__(self, mod, model) -> None:
        if model.nq != model.nv:
            raise ValueError(f"a model with nq = {model.nq} != nv = {model.nv} (the shim "
                             "maps q with nv values)")
        self.model = model
        self.nv = int(model.nv)
        self.handle = mod.make(model)
        # freed with the object, not at exit: daemon threads may still step then
        self._free = weakref.finalize(self, mod.release, self.handle)
        self._free.atexit = False
        aba, rnea, grav = mod.addresses()
        why = _same_as_bindings(mod, model, self.handle, (aba, rnea, grav))
        if why is not None:
            raise ValueError(why)
        self.table = np.array([self.handle, aba, rnea, grav], dtype=np.int64)


def dynamics_for(model) -> "Dynamics | None":
    """A :class:`Dynamics` on ``model``, or None (with a line, unless turned off) if the
    shim is not available or cannot serve it."""
    mod = shim()
    if mod is None:
        return None
    try:
        return Dynamics(mod, model)
    except ValueError as exc:
        _say(str(exc))
        return None


from hil_jit.ccall import call3 as _call3, call5 as _call5  # noqa: E402


# In a kernel, on C-contiguous float64 arrays of nv values (the kernels pass their own rows
# and arrays; a view with strides would be read as if contiguous: check before calling).
@jit
def shim_aba(dyn, q, v, tau, out) -> None:
    """``out = aba(q, v, tau)`` through ``dyn`` (a :attr:`Dynamics.table`)."""
    _call5(dyn[ABA_FN], dyn[HANDLE], q.ctypes.data, v.ctypes.data, tau.ctypes.data,
           out.ctypes.data)


@jit
def shim_rnea(dyn, q, v, a, out) -> None:
    """``out = rnea(q, v, a)`` through ``dyn``."""
    _call5(dyn[RNEA_FN], dyn[HANDLE], q.ctypes.data, v.ctypes.data, a.ctypes.data,
           out.ctypes.data)


@jit
def shim_gravity(dyn, q, out) -> None:
    """``out = g(q)`` through ``dyn``."""
    _call3(dyn[GRAVITY_FN], dyn[HANDLE], q.ctypes.data, out.ctypes.data)


__all__ = ["ABA_FN", "Dynamics", "GRAVITY_FN", "HANDLE", "RNEA_FN", "build_command",
           "dynamics_for", "prefetch", "shim", "shim_aba", "shim_gravity", "shim_rnea"]
