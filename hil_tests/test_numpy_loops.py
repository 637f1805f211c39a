"""numpy's tanh loop called from the kernels (hil_jit/numpy_loops.py): its results are
``np.tanh``'s bit for bit, a loop that differs is refused, and the plant, the firmware's law
and the Smith predictor give the same sessions with it (one kernel call per step) as without
it (``np.tanh`` from Python between the calls)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from hil_config.schema import from_dict
from hil.runners.inprocess import make_cores, run_lockstep
from hil_jit import numpy_loops as NL
from hil_tests.programs import REPO

needs_gxx = pytest.mark.skipif(shutil.which("g++") is None, reason="no g++ on PATH (the shim)")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def test_numpy_s_loop_is_np_tanh_bit_for_bit():
    """The oracle is np.tanh itself, on seeded random arrays of several lengths and scales,
    out of place and in place (as the Smith model calls it)."""
    rng = np.random.default_rng(3)
    for n in (1, 2, 6, 7, 12, 33):
        loop = NL.tanh_loop(n)
        assert loop is not None
        for scale in (1e-4, 0.2, 2.0, 30.0):
            x = rng.standard_normal(n) * scale
            out = np.empty(n)
            NL.np_tanh(loop.table, x, out)
            assert np.array_equal(_bits(out), _bits(np.tanh(x)))
            y = x.copy()
            NL.np_tanh(loop.table, y, y)
            assert np.array_equal(_bits(y), _bits(np.tanh(x)))


def test_the_check_covers_the_ranges_and_the_special_values():
    x = NL.check_arguments(6)
    assert x.shape[1] == 6
    flat = x.ravel()
    assert np.isnan(flat).any() and np.isposinf(flat).any() and np.isneginf(flat).any()
    assert (np.signbit(flat) & (flat == 0)).any()                       # -0.0
    assert flat[np.isfinite(flat)].min() <= -1e3 and flat[np.isfinite(flat)].max() >= 1e3
    assert (np.abs(flat[flat != 0]) < 1e-300).any()                     # subnormals


def test_a_loop_that_differs_from_np_tanh_is_refused(monkeypatch):
    """The check can fail: numpy's sinh loop offered as tanh's gives None."""
    real = NL.UfuncLoop
    monkeypatch.setattr(NL, "UfuncLoop", lambda ufunc: real(np.sinh))
    assert NL.tanh_loop(6) is None


def test_turned_off_no_loop_is_given(monkeypatch):
    monkeypatch.setenv(NL.DISABLE_ENV, "0")
    assert NL.tanh_loop(6) is None


def _session(cfg, seconds: float) -> tuple:
    rows: list[np.ndarray] = []
    cores = run_lockstep(cfg, seconds, on_step=lambda k, frame, cmd: rows.append(
        np.concatenate((cmd.duty, frame.q_rad, frame.tau_nm))))
    return cores, np.array(rows)


@needs_gxx
@pytest.mark.parametrize("overrides", [
    {},                                                     # friction compensation in the law
    {"controller": {"smith": {"enabled": True}}},           # the Smith model's substeps
    {"plant": {"actuator": {"electrical_lag_s": 0.002}}},   # the plant's general path
    {"scenario": {"q0": [0.0, 0.0, 2.5, 0.0, 0.0, 0.0]}},  # toward a stop (general path)
], ids=["default", "smith", "lag", "stops"])
def test_a_session_is_the_same_with_and_without_numpy_s_loop(monkeypatch, overrides):
    cfg = from_dict(overrides)
    on_cores, on = _session(cfg, 0.6)
    fw, plant = on_cores.firmware, on_cores.plant
    assert plant._one_call and plant._tanh is not None and fw._tanhk.shape == (NL.TABLE_SIZE,)
    if fw.smith is not None:
        assert fw._dyn._tanh is not None
    monkeypatch.setenv(NL.DISABLE_ENV, "0")
    off_cores, off = _session(cfg, 0.6)
    assert not off_cores.plant._one_call and off_cores.firmware._tanhk.shape == (0,)
    assert on.shape == off.shape and on.shape[0] == 600
    assert np.array_equal(_bits(on), _bits(off))


@needs_gxx
def test_the_plant_s_one_call_step_reports_a_divergence_as_the_loop_does():
    """A step that diverges raises PlantDiverged with the same time in both paths."""
    from plant_server.core import PlantDiverged

    said = []
    for one_call in (True, False):
        plant = make_cores(from_dict({})).plant
        plant._one_call = one_call
        plant.set_drives(True)
        plant.v[:] = 1e308
        with pytest.raises(PlantDiverged) as exc:
            plant.step(np.full(plant.n, 0.5), 1e-3)
        said.append(str(exc.value))
    assert said[0] == said[1] and "t = 0.0010 s" in said[0]


def _cores_in_a_fresh_process(switch: str) -> subprocess.CompletedProcess:
    """make_cores of the default config in a new Python with HIL_NUMPY_LOOPS=switch; prints
    whether the plant steps in one call, has numpy's loop, and the firmware's table shape."""
    code = ("from hil_config.schema import from_dict\n"
            "from hil.runners.inprocess import make_cores\n"
            "c = make_cores(from_dict({}))\n"
            "print(c.plant._one_call, c.plant._tanh is None, c.firmware._tanhk.shape)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=120, env={**os.environ, NL.DISABLE_ENV: switch})
    assert r.returncode == 0, r.stderr
    return r


def test_the_programs_start_with_the_loops_off():
    """HIL_NUMPY_LOOPS=0 in a fresh process: the plant steps through the loop of calls."""
    assert _cores_in_a_fresh_process("0").stdout.split() == ["False", "True", "(0,)"]


@needs_gxx
def test_a_bad_switch_value_is_named_once_and_the_loop_used():
    """HIL_NUMPY_LOOPS=no: one line names the value (the plant and the firmware each ask
    for a loop), and the loop is used, as with HIL_PINOCCHIO_SHIM."""
    r = _cores_in_a_fresh_process("no")
    assert r.stdout.split() == ["True", "False", f"({NL.TABLE_SIZE},)"]
    said = [x for x in r.stderr.splitlines() if x.startswith("numpy loops: ")]
    assert said == ["numpy loops: HIL_NUMPY_LOOPS='no' is neither 0 (off) nor 1 (on); using "
                    "numpy's tanh loop"], r.stderr
