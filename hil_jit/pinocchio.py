"""Pinocchio's ABA, RNEA and gravity callable from numba kernels: a small C++ shim, built on
first use.

numba cannot call Pinocchio's Python bindings, so a kernel that needs the ABA ends where
the ABA begins, and the plant's substep loop stays Python (two kernel calls, ``np.tanh``
and ``pinocchio.aba`` per substep). ``pinocchio_shim.cpp`` (beside this file) exposes
``hil_aba(handle, q, v, tau, out)``, which calls the very instantiation the binding calls
(``libpinocchio_default.so`` exports it), so a kernel can run friction, the ABA and the
integration of a substep in one call, with the binding's results bit for bit.

* :func:`shim` builds the shim once per machine and source (``g++``, the headers of the
  installed ``pin`` wheel, Eigen's from ``cmeel-eigen``, Python's), into the kernel cache
  directory (:func:`hil_jit.cache_dir`), named by a hash of everything that goes into it;
  a file lock keeps two programs from building it at once; a build takes ~6 s on 2 vCPUs
  and prints one line (``compiling the Pinocchio shim ...``). It returns None, after one
  line on stderr saying why (``pinocchio shim: ...``), where it cannot be built or loaded
  (no compiler, no headers, caching off and no temp dir, ``HIL_PINOCCHIO_SHIM=0``): the
  callers then use the bindings, slower, with the same results.
* :class:`Dynamics`: a handle on one model (a private ``Data``), freed with the object; the
  kernels take the handle and the functions' addresses as integers and call
  :func:`call_aba`, :func:`call_rnea`, :func:`call_gravity`.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import weakref
from pathlib import Path

from hil_jit import cache_dir, compiling_notice, numba

SOURCE = Path(__file__).with_name("pinocchio_shim.cpp")
MODULE = "hil_pinocchio_shim"
DISABLE_ENV = "HIL_PINOCCHIO_SHIM"      # "0": do not build or use the shim
BUILD_S = 6                             # a build on 2 vCPUs (g++ -O2): 6.4 s, 1.1 GB
_UNSET = object()
_loaded = _UNSET                         # the module, None (unavailable), once tried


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


def build_command(out: Path) -> list[str]:
    """The g++ command that builds the shim into ``out``."""
    prefix = _prefix()
    py = sys.version_info
    lib = prefix / "lib"
    boost_python = f"boost_python{py.major}{py.minor}"
    return ["g++", "-O2", "-std=c++17", "-shared", "-fPIC",
            "-DPINOCCHIO_ENABLE_TEMPLATE_INSTANTIATION", "-DBOOST_MPL_LIMIT_LIST_SIZE=30",
            "-DBOOST_MPL_LIMIT_VECTOR_SIZE=30", "-DBOOST_MPL_CFG_NO_PREPROCESSED_HEADERS",
            "-DBOOST_FUSION_INVOKE_MAX_ARITY=12", "-w",
            f"-I{prefix / 'include'}", f"-I{_eigen_include(prefix)}",
            f"-I{sysconfig.get_paths()['include']}", str(SOURCE),
            f"-L{lib}", "-lpinocchio_default", f"-l{boost_python}", f"-Wl,-rpath,{lib}",
            "-o", str(out)]


def _key() -> str:
    """What the built shim depends on: its source, the command, pin's and Python's builds."""
    import pinocchio
    h = hashlib.sha256(SOURCE.read_bytes())
    for part in (pinocchio.__version__, sys.version, sysconfig.get_config_var("EXT_SUFFIX"),
                 " ".join(build_command(Path("out")))):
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


def _build(d: Path) -> Path:
    """The shim for this machine in ``d``: built unless already there (raises on failure)."""
    key = _key()
    out = d / f"{MODULE}-{key}{sysconfig.get_config_var('EXT_SUFFIX')}"
    if out.is_file():
        return out
    d.mkdir(parents=True, exist_ok=True)
    with _locked(d / f"{MODULE}.lock"):
        if out.is_file():      # another program built it while we waited
            return out
        if shutil.which("g++") is None:
            raise RuntimeError("no C++ compiler (g++) on PATH")
        tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
        with compiling_notice("the Pinocchio shim", BUILD_S, compiling=True):
            res = subprocess.run(build_command(tmp), capture_output=True, text=True)
        if res.returncode != 0:
            tmp.unlink(missing_ok=True)
            last = (res.stderr.strip().splitlines() or ["(no output)"])[-1]
            raise RuntimeError(f"g++ failed: {last}")
        os.replace(tmp, out)
    return out


def _load(path: Path):
    import importlib.machinery
    import importlib.util
    loader = importlib.machinery.ExtensionFileLoader(MODULE, str(path))
    spec = importlib.util.spec_from_file_location(MODULE, str(path), loader=loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def shim():
    """The shim module (built or loaded once per process), or None (module docstring)."""
    global _loaded
    if _loaded is not _UNSET:
        return _loaded
    _loaded = None
    if os.environ.get(DISABLE_ENV, "1") == "0":
        return None
    d = cache_dir()
    tmp = None
    try:
        if d is None:   # caching off: build into a private temp dir, every start
            tmp = Path(tempfile.mkdtemp(prefix="hil-pinocchio-shim-"))
            d = tmp
        _loaded = _load(_build(d))
    except Exception as exc:   # any failure: the bindings, with a line saying why
        print(f"pinocchio shim: not available ({exc}); the plant calls Pinocchio through "
              "its Python bindings (slower, the same results)", file=sys.stderr, flush=True)
        _loaded = None
    finally:
        if tmp is not None and _loaded is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return _loaded


HANDLE, ABA_FN, RNEA_FN, GRAVITY_FN = range(4)   # Dynamics.table


class Dynamics:
    """The shim's functions on ``model`` (a ``pinocchio.Model``; kept alive here) with a
    private Data: ``handle`` and the functions' addresses (``address``: the ABA's, ``rnea``,
    ``gravity``) for :func:`call_aba`, :func:`call_rnea`, :func:`call_gravity` in a kernel."""

    def __init__(self, mod, model) -> None:
        import numpy as np
        self.model = model
        self.handle = mod.make(model)
        self.address, self.rnea, self.gravity = mod.addresses()
        #: the same as one int64 array for a kernel: ``table[HANDLE]``, ``[ABA_FN]``, ``[RNEA_FN]``,
        #: ``[GRAVITY_FN]``
        self.table = np.array([self.handle, self.address, self.rnea, self.gravity],
                              dtype=np.int64)
        self._free = weakref.finalize(self, mod.release, self.handle)


def dynamics_for(model) -> "Dynamics | None":
    """A :class:`Dynamics` on ``model``, or None if the shim is not available."""
    mod = shim()
    return None if mod is None else Dynamics(mod, model)


from numba.extending import intrinsic  # noqa: E402  (numba imported through hil_jit above)

_types = numba.types


def _pointers_call(fn, *args):
    """The (signature, codegen) of an intrinsic that calls the C function at address ``fn``
    with ``args`` (integers: a handle and arrays' ``.ctypes.data``) as pointers."""
    sig = _types.void(fn, *args)

    def codegen(context, builder, signature, values):
        from llvmlite import ir
        ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ptr] * len(args))
        target = builder.inttoptr(values[0], fnty.as_pointer())
        builder.call(target, [builder.inttoptr(a, ptr) for a in values[1:]])
    return sig, codegen


@intrinsic
def call_aba(typingctx, fn, handle, q, v, tau, out):
    """In a kernel: ``hil_aba(handle, q, v, tau, out)`` at address ``fn`` (all six are
    integers: the function's and the handle's address, the arrays' ``.ctypes.data``)."""
    return _pointers_call(fn, handle, q, v, tau, out)


@intrinsic
def call_rnea(typingctx, fn, handle, q, v, a, out):
    """In a kernel: ``hil_rnea(handle, q, v, a, out)`` at address ``fn`` (as call_aba)."""
    return _pointers_call(fn, handle, q, v, a, out)


@intrinsic
def call_gravity(typingctx, fn, handle, q, out):
    """In a kernel: ``hil_gravity(handle, q, out)`` at address ``fn`` (as call_aba)."""
    return _pointers_call(fn, handle, q, out)


__all__ = ["ABA_FN", "Dynamics", "GRAVITY_FN", "HANDLE", "RNEA_FN", "build_command", "call_aba", "call_gravity", "call_rnea",
           "dynamics_for", "shim"]
