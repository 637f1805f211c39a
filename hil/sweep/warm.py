"""Imported by the sweep's forkserver before it forks any worker: both programs' kernels
compiled (or loaded from the cache) once, so that no run spends its ``--run-timeout`` on
numba (0.4-0.7 s per process on a loaded 2-vCPU machine)."""

from controller_target.kernels import compile_kernels as _compile_firmware
from plant_server.kernels import compile_kernels as _compile_plant

_compile_plant(numpy_path=True)
_compile_firmware()
