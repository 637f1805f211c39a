"""Plant kernels benchmark (issue 16): what a control step of the compiled plant costs, and of what.

``bench_kernels(quick=False) -> dict`` times, on the default PUMA560 plant (1 ms period,
5 substeps, viscous + Coulomb friction, drives on, no joint near a stop: the fast path),

* ``plant_step_us``: one ``Plant.step`` (the first 250 ms from the default pose: the arm
  sags onto a stop after 0.7 s);
* ``plant_step_stop_us``: the same on the general path (a joint resting on its stop);
* ``path``: ``"one call"`` (the step's substeps in one ``fast_step_shim`` call: numpy's tanh
  through its own loop, hil_jit.numpy_loops, and the ABA through hil_jit.pinocchio), ``"shim"``
  (numpy's loop not available: a substep is ``np.tanh`` and one ``substep_shim`` call) or
  ``"bindings"`` (the shim not available: ``np.tanh``, ``substep_forces``, ``pinocchio.aba``,
  ``euler_update``);
* ``plant_step_substeps_us`` (one-call path only): the same step as the shim path's loop of
  calls from Python, in the same run;
* ``aba_us``: one ``pinocchio.aba`` call through the bindings; ``shim_aba_us``: one through
  the shim from compiled code (Pinocchio's own work; shim path only);
* ``tanh_us``, ``substep_shim_us`` (shim path), ``substep_forces_us``, ``euler_update_us``:
  the other calls of a substep;
* ``step_overhead_us``: the step's other calls (reach check, drives, means, state copy):
  the step minus five substeps of its path (on the one-call path: the step minus five of
  Pinocchio's ABAs, i.e. everything that is not Pinocchio);
* ``aba_share_pct``: the part of the step that is Pinocchio's own ABA (the shim's, or the
  bindings' call on the bindings path).

Each figure is the median (min, max) over several runs of the best of a few timing loops,
in CPU time of the process (``time.process_time``): on a shared, loaded machine the wall
clock also counts the time the process waits for a core, which is not what a call costs.
Run it with ``python -m hil.bench.kernels [--quick]`` (prints JSON).
"""

from __future__ import annotations

import argparse
import json
import time
import timeit

import numpy as np


def _fresh_plant():
    from hil_config.schema import from_dict
    from hil.runners.inprocess import make_cores

    plant = make_cores(from_dict({})).plant
    plant.set_drives(True)
    return plant


def bench_kernels(quick: bool = False) -> dict:
    import pinocchio as pin

    from hil.bench import _spread
    from plant_server import kernels as K

    runs, number = (3, 250) if quick else (7, 250)
    plant = _fresh_plant()
    duty, w, p = np.full(plant.n, 0.01), plant._w, plant._params
    q0 = plant.q.copy()
    for _ in range(1500):
        plant.step(duty, 1e-3, switch_substeps=1)
    q_stop, v_stop = plant.q.copy(), plant.v.copy()

    def batch(q_start, v_start):
        def run() -> None:
            plant.q[:], plant.v[:] = q_start, v_start
            for _ in range(number):
                plant.step(duty, 1e-3, switch_substeps=1)
        return run

    def best_us(fn, n: int = number) -> float:
        return min(timeit.repeat(fn, number=n, repeat=3, timer=time.process_time)) / n * 1e6

    pm, pd, q, v, tnet = plant._pm, plant._pd, plant.q, plant.v, plant._tnet
    a = np.zeros(plant.n)
    shim = plant._aba
    calls = {
        "aba_us": lambda: pin.aba(pm, pd, q, v, tnet),
        "tanh_us": lambda: np.tanh(plant._u, out=plant._th),
        "substep_forces_us": lambda: K.substep_forces(w, p, q, v, tnet, K.TAU_NEW, True, False),
        "euler_update_us": lambda: K.euler_update(w, q, v, a, 0.0, plant._inv_eps),
    }
    loops = 10 * number
    if shim is not None:
        from hil.bench.kernels_jit import aba_loop
        calls["substep_shim_us"] = lambda: K.substep_shim(w, p, q, v, K.TAU_NEW, True, False,
                                                          0.0, plant._inv_eps, shim.table)
        # the loop inside one compiled call: per ABA, nothing of Python's
        calls["shim_aba_us"] = lambda: aba_loop(shim.table, q, v, tnet, a, loops)
    steps = {"plant_step_us": batch(q0, 0.0), "plant_step_stop_us": batch(q_stop, v_stop)}
    one_call = plant._one_call
    if one_call:   # the same steps as a loop of calls from Python, in the same run
        def substeps(fn):
            def run() -> None:
                plant._one_call = False
                try:
                    fn()
                finally:
                    plant._one_call = True
            return run
        steps["plant_step_substeps_us"] = substeps(batch(q0, 0.0))
    series: dict[str, list[float]] = {k: [] for k in (*steps, *calls)}
    for _ in range(runs):
        for name, fn in steps.items():
            series[name].append(min(timeit.repeat(fn, number=1, repeat=5, timer=time.process_time))
                                / number * 1e6)
        for name, fn in calls.items():
            # shim_aba_us: one call runs ``loops`` ABAs
            series[name].append(best_us(fn, 1) / loops if name == "shim_aba_us"
                                else best_us(fn, loops))
    out = {name: _spread(vals, "us per control step (5 substeps)" if name in steps else
                         "us per call")
           for name, vals in series.items()}
    med = {name: out[name]["median"] for name in series}
    if one_call:
        substep, aba = med["shim_aba_us"], med["shim_aba_us"]
    elif shim is not None:
        substep, aba = med["tanh_us"] + med["substep_shim_us"], med["shim_aba_us"]
    else:
        substep = (med["aba_us"] + med["tanh_us"] + med["substep_forces_us"]
                   + med["euler_update_us"])
        aba = med["aba_us"]
    out["path"] = "one call" if one_call else "shim" if shim is not None else "bindings"
    out["step_overhead_us"] = round(med["plant_step_us"] - 5 * substep, 2)
    out["aba_share_pct"] = round(100 * 5 * aba / med["plant_step_us"], 1)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    print(json.dumps(bench_kernels(args.quick), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
