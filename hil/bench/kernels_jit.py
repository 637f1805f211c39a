"""The kernels benchmark's compiled loop (hil/bench/kernels.py: ``shim_aba_us``)."""

from __future__ import annotations

from hil_jit import jit
from hil_jit.pinocchio import shim_aba


@jit
def aba_loop(dyn, q, v, tau, out, n: int) -> float:
    """``n`` ABA calls through the shim (``dyn``: its table) in one compiled call; returns
    ``out[0]`` so that nothing is optimised away."""
    for _ in range(n):
        shim_aba(dyn, q, v, tau, out)
    return out[0]
