"""numpy's own ufunc loop for ``np.tanh``, callable from numba kernels: numpy's bits inside a
kernel.

numba compiles ``math.tanh`` (and ``np.tanh``) to the C library's tanh, which differs from
numpy's (a SIMD loop chosen for the CPU at run time) in the last bit on about 28 % of
arguments here. The plant's friction and the firmware's friction compensation take numpy's
tanh, and the reference traces hold every session to those bits, so a kernel could not run a
whole plant step: each substep returned to Python for ``np.tanh``. numpy gives low-level access
to its loops for this purpose (``ufunc._resolve_dtypes_and_context`` and
``ufunc._get_strided_loop``, numpy >= 1.24, the capsule ``numpy_1.24_ufunc_call_info``): the
function numpy itself calls for ``np.tanh(x, out=y)`` on contiguous float64 arrays, its
context and its auxiliary data. :func:`tanh_loop` resolves them once and gives a
:class:`UfuncLoop` whose ``table`` (int64) a kernel passes to :func:`np_tanh`.

Before it is used, :func:`tanh_loop` checks it against ``np.tanh`` bit for bit on fixed
arguments (every finite range, the zeros, the infinities, NaN) through :func:`np_tanh`
itself; if numpy lacks the API, the loop needs the GIL, or a value differs, it returns None
and the callers call ``np.tanh`` from Python as before (slower, the same results).
``HIL_NUMPY_LOOPS=0`` turns it off (another value than 0 or 1: one line names it, the loop is used).

A table is one caller's: :func:`np_tanh` writes the count and the data pointers into it
before each call (one table per Plant, firmware or model; a kernel holds the GIL, so two
threads never write one table at once).
"""

from __future__ import annotations

import ctypes

import numpy as np

from hil_jit import jit, switch_on
from hil_jit.ccall import call5

DISABLE_ENV = "HIL_NUMPY_LOOPS"   # "0": kernels do not call numpy's loops (np.tanh from Python)
CAPSULE = b"numpy_1.24_ufunc_call_info"
# UfuncLoop.table: the loop, its context and auxdata; then the loop's arguments laid out as
# numpy passes them: dimensions (COUNT), strides (in, out), data pointers (in, out)
LOOP, CONTEXT, AUXDATA, COUNT, STRIDE_IN, STRIDE_OUT, DATA_IN, DATA_OUT = range(8)
TABLE_SIZE = 8


class _CallInfo(ctypes.Structure):
    _fields_ = [("strided_loop", ctypes.c_void_p), ("context", ctypes.c_void_p),
                ("auxdata", ctypes.c_void_p), ("requires_pyapi", ctypes.c_ubyte),
                ("no_floatingpoint_errors", ctypes.c_ubyte)]


_get_pointer = ctypes.pythonapi.PyCapsule_GetPointer
_get_pointer.restype = ctypes.c_void_p
_get_pointer.argtypes = [ctypes.py_object, ctypes.c_char_p]


@jit
def np_tanh(tbl, x, out) -> None:
    """``out = np.tanh(x)`` through numpy's loop (``tbl``: a :attr:`UfuncLoop.table` of
    np.tanh); ``x``, ``out``: C-contiguous float64 arrays of one length."""
    tbl[COUNT] = x.shape[0]
    tbl[DATA_IN] = x.ctypes.data
    tbl[DATA_OUT] = out.ctypes.data
    base = tbl.ctypes.data
    call5(tbl[LOOP], tbl[CONTEXT], base + 8 * DATA_IN, base + 8 * COUNT, base + 8 * STRIDE_IN,
          tbl[AUXDATA])


class UfuncLoop:
    """One resolved float64 -> float64 loop of a numpy ufunc: ``table`` for the kernels; the
    capsule (which owns the context and the auxiliary data) lives as long as this object."""

    def __init__(self, ufunc) -> None:
        f8 = np.dtype(np.float64)
        _, capsule = ufunc._resolve_dtypes_and_context((f8, f8))
        ufunc._get_strided_loop(capsule, fixed_strides=(8, 8))
        info = _CallInfo.from_address(_get_pointer(capsule, CAPSULE))
        if not info.strided_loop or info.requires_pyapi:
            raise ValueError(f"numpy's {ufunc.__name__} loop needs the GIL or is missing")
        self.name = ufunc.__name__
        self._capsule = capsule
        self.table = np.zeros(TABLE_SIZE, dtype=np.int64)
        self.table[LOOP] = info.strided_loop
        self.table[CONTEXT] = info.context or 0
        self.table[AUXDATA] = info.auxdata or 0
        self.table[STRIDE_IN] = self.table[STRIDE_OUT] = 8


def check_arguments(n: int) -> np.ndarray:
    """Fixed arguments for the bit-for-bit check, as rows of ``n``: every decade from 1e-300
    to 1e3 of both signs, a dense sweep of [-25, 25] (where tanh is not +-1), the zeros, the
    infinities, NaN, and seeded random values at several scales."""
    rng = np.random.default_rng(20261218)
    parts = [np.logspace(-300, 3, 607), -np.logspace(-300, 3, 607), np.linspace(-25, 25, 4001),
             np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, -5e-324, 1e-8, 19.0615, 22.0])]
    parts += [rng.standard_normal(4096) * s for s in (1e-3, 0.3, 3.0, 30.0)]
    x = np.concatenate(parts)
    x = np.concatenate((x, np.zeros(-len(x) % n)))
    return x.reshape(-1, n)


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    both_nan = np.isnan(a) & np.isnan(b)
    return bool(np.all((a.view(np.int64) == b.view(np.int64)) | both_nan))


def tanh_loop(n: int) -> UfuncLoop | None:
    """numpy's np.tanh loop for arrays of ``n`` (the caller's length), checked bit for bit
    against ``np.tanh`` through :func:`np_tanh` (rows of ``n`` and one long array); None if
    not available, turned off or not identical."""
    if not switch_on(DISABLE_ENV, "numpy loops", "numpy's tanh loop"):
        return None
    try:
        loop = UfuncLoop(np.tanh)
    except (AttributeError, TypeError, ValueError):   # numpy < 1.24 or a changed API
        return None
    x = check_arguments(n)
    got = np.empty_like(x)
    for i in range(x.shape[0]):
        row = np.ascontiguousarray(x[i])
        out = np.empty(n)
        np_tanh(loop.table, row, out)
        got[i] = out
    flat, flat_out = np.ascontiguousarray(x.ravel()), np.empty(x.size)
    np_tanh(loop.table, flat, flat_out)
    with np.errstate(all="ignore"):   # as each caller calls it: on its own rows of n
        want = np.array([np.tanh(np.ascontiguousarray(r)) for r in x])
        if not (_same_bits(got, want) and _same_bits(flat_out, np.tanh(flat))):
            return None
    return loop


__all__ = ["DISABLE_ENV", "UfuncLoop", "check_arguments", "np_tanh", "tanh_loop"]
