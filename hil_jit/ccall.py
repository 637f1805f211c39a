"""Calls from numba kernels to C functions by address (the Pinocchio shim's, numpy's loops).

``call5(fn, a, b, c, d, e)`` and ``call3(fn, a, b, c)`` call the function at address ``fn``
(an int64) with integer arguments passed as pointers (a handle, arrays' ``.ctypes.data``,
addresses into a table), ignoring what it returns. The address is a value of the kernel's
arguments, not a constant of its code, so the kernels stay cacheable on disk. Importing
this module imports numba.
"""

from __future__ import annotations

from hil_jit import numba
from numba.extending import intrinsic  # noqa: E402  (numba imported through hil_jit above)

_types = numba.types


def _pointers_call(fn, *args):
    """The (signature, codegen) of an intrinsic that calls the C function at address ``fn``
    with ``args`` (integers) as pointers."""
    sig = _types.void(fn, *args)

    def codegen(context, builder, signature, values):
        from llvmlite import ir
        ptr = ir.IntType(8).as_pointer()
        fnty = ir.FunctionType(ir.VoidType(), [ptr] * len(args))
        target = builder.inttoptr(values[0], fnty.as_pointer())
        builder.call(target, [builder.inttoptr(a, ptr) for a in values[1:]])
    return sig, codegen


@intrinsic
def call5(typingctx, fn, a, b, c, d, e):
    return _pointers_call(fn, a, b, c, d, e)


@intrinsic
def call3(typingctx, fn, a, b, c):
    return _pointers_call(fn, a, b, c)


__all__ = ["call3", "call5"]
