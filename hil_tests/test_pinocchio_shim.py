"""The Pinocchio shim (hil_jit/pinocchio.py): it builds where a C++ compiler is, its ABA is
the binding's bit for bit, the plant steps the same with and without it, and where it cannot
be built the programs say so in one line and use the bindings."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from hil_config.schema import from_dict
from hil.runners.inprocess import make_cores, run_lockstep
from hil_jit import pinocchio as P
from hil_tests.programs import REPO
import controller_target.kernels as CK
import plant_server.kernels as K
from controller_target.control.feedforward import rne_nominal

needs_gxx = pytest.mark.skipif(shutil.which("g++") is None, reason="no g++ on PATH")


def _bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


@needs_gxx
def test_the_shim_builds_where_a_compiler_is():
    assert P.shim() is not None


@needs_gxx
def test_the_shim_aba_is_the_bindings_bit_for_bit():
    """The oracle is pinocchio.aba itself, on random states and torques of the plant's model
    (payload, armature) and on the default run's own: the shim calls the same instantiation."""
    plant = make_cores(from_dict({})).plant
    pm, pd = plant._pm, plant._pd
    aba = P.dynamics_for(pm)
    w, p = np.zeros((K.ROWS, plant.n)), plant._params
    rng = np.random.default_rng(7)
    for _ in range(2000):
        q, v = rng.normal(0.0, 1.5, plant.n), rng.normal(0.0, 2.0, plant.n)
        w[K.TAU_NEW] = rng.normal(0.0, 40.0, plant.n)
        want_tnet = w[K.TAU_NEW].copy()          # no friction, no stops: tnet = tau
        want_a = pin.aba(pm, pd, q, v, want_tnet).copy()
        q1, v1 = q.copy(), v.copy()
        K.substep_shim(w, p, q1, v1, K.TAU_NEW, False, False, 0.0, 1.0, aba.table)
        assert np.array_equal(_bits(w[K.ACC]), _bits(want_a))
        assert np.array_equal(q1, q) and np.array_equal(v1, v)   # h = 0: unchanged


def _plant_run(shim: bool, overrides: dict | None = None) -> np.ndarray:
    cfg = from_dict(overrides or {})
    duties: list[np.ndarray] = []
    run_lockstep(cfg, 0.5, on_step=lambda k, frame, cmd: duties.append(cmd.duty))
    plant = make_cores(cfg).plant
    if not shim:
        plant._aba, plant._one_call = None, False
    plant.set_drives(True)
    rows = []
    for i, d in enumerate(duties):
        s = plant.step(d, cfg.controller.period_s, switch_substeps=i % 3)
        rows.append(np.concatenate((s.q_rad, s.qd_rad_s, s.tau_nm, s.friction_nm)))
    return np.array(rows)


@needs_gxx
@pytest.mark.parametrize("overrides", [
    {},                                                     # the fast path
    {"plant": {"actuator": {"electrical_lag_s": 0.002}}},   # the general path, every substep
    {"scenario": {"q0": [0.0, 0.0, 2.5, 0.0, 0.0, 0.0]}},  # toward a stop: the general path's
], ids=["fast", "lag", "stops"])                            # stop torque
def test_the_plant_steps_the_same_with_and_without_the_shim(overrides):
    assert make_cores(from_dict(overrides)).plant._aba is not None
    assert np.array_equal(_bits(_plant_run(True, overrides)), _bits(_plant_run(False, overrides)))


def _python(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env={**os.environ, **env})


_PROBE = ("from hil_config.schema import from_dict\n"
          "from hil.runners.inprocess import make_cores\n"
          "print(make_cores(from_dict({})).plant._aba is None)\n")


@needs_gxx
def test_a_bad_switch_value_is_named_and_the_shim_used():
    r = _python(_PROBE, {P.DISABLE_ENV: "no"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "False"
    assert r.stderr.splitlines() == ["pinocchio shim: HIL_PINOCCHIO_SHIM='no' is neither 0 "
                                     "(off) nor 1 (on); using the shim"]


def test_turned_off_the_plant_uses_the_bindings_quietly():
    r = _python(_PROBE, {P.DISABLE_ENV: "0"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True"
    assert "pinocchio shim" not in r.stderr


def test_a_shim_that_cannot_be_built_is_one_line_and_the_bindings():
    """No compiler on PATH and no shim built for this source (a key of its own, so that the
    kernel cache stays warm): one line names why, and the plant still runs."""
    code = ("import shutil; shutil.which = lambda name, *a, **k: None\n"
            "import hil_jit.pinocchio as P; P._key = lambda: 'test-never-built'\n" + _PROBE)
    r = _python(code, {})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "True"
    said = [line for line in r.stderr.splitlines() if line.startswith("pinocchio shim: ")]
    assert said == ["pinocchio shim: not available (no C++ compiler (g++) on PATH); the "
                    "kernels call Pinocchio through its Python bindings (slower, the same "
                    "results)"]
    assert "Traceback" not in r.stderr


@needs_gxx
def test_a_session_is_the_same_with_and_without_the_shim(monkeypatch):
    """The default law (computed torque with gravity: rnea, g(q_ref), g(q_fb) in the
    firmware's kernel) and the plant's substeps through the shim against both through the
    bindings: every command and every state frame equal, bit for bit."""
    cfg = from_dict({})

    def run() -> np.ndarray:
        rows: list[np.ndarray] = []
        cores = run_lockstep(cfg, 1.0, on_step=lambda k, frame, cmd: rows.append(
            np.concatenate((cmd.duty, frame.q_rad, frame.tau_nm))))
        return cores, np.array(rows)

    shim_cores, with_shim = run()
    assert shim_cores.firmware._dynk is not None and shim_cores.plant._aba is not None
    monkeypatch.setattr(P, "_loaded", None)      # as where the shim cannot be built
    plain_cores, without = run()
    assert plain_cores.firmware._dynk is None and plain_cores.plant._aba is None
    assert with_shim.shape == without.shape == (1000, 18)
    assert np.array_equal(_bits(with_shim), _bits(without))


@needs_gxx
def test_a_smith_session_is_the_same_with_and_without_the_shim(monkeypatch):
    """The Smith predictor's model substeps (their ABA through the shim) as well."""
    cfg = from_dict({"controller": {"smith": {"enabled": True, "delay_s": 0.02}}})

    def run() -> np.ndarray:
        rows: list[np.ndarray] = []
        cores = run_lockstep(cfg, 0.5, on_step=lambda k, frame, cmd: rows.append(
            np.concatenate((cmd.duty, frame.q_rad))))
        return cores, np.array(rows)

    shim_cores, with_shim = run()
    assert shim_cores.firmware.smith is not None and shim_cores.firmware._dyn.shim is not None
    monkeypatch.setattr(P, "_loaded", None)
    plain_cores, without = run()
    assert plain_cores.firmware._dyn.shim is None
    assert np.array_equal(_bits(with_shim), _bits(without))


@needs_gxx
@pytest.mark.parametrize("mode", [0, CK.GRAVITY, CK.CT, CK.CT | CK.GRAVITY],
                         ids=["none", "gravity", "ct", "ct+gravity"])
def test_law_dynamics_is_the_law_with_the_bindings_terms(mode):
    """law_dynamics against law given rne_nominal's and gravload's results through the
    bindings (the firmware's old path), on random states, in each combination of its terms;
    a tick without CT after one with it (the stale CT row) included."""
    fw = make_cores(from_dict({})).firmware
    n, dyn = fw.n, fw._dyn
    rng = np.random.default_rng(11)
    for i in range(300):
        q, q_ref, qd_ref, qdd_ref, q_fb, qd_fb = (rng.normal(0.0, s, n)
                                                  for s in (1.0, 1.0, 1.5, 4.0, 1.0, 1.5))
        m = mode | CK.PD if i % 7 else (mode & ~CK.CT) | CK.PD
        ct_ff = g_fb = fw._zero
        if m & CK.CT:
            ct_ff = rne_nominal(dyn, q_ref, qd_ref, qdd_ref, include_gravity=not m & CK.GRAVITY)
        if m & CK.GRAVITY:
            g_fb = dyn.gravload(q_fb)
        w0 = fw.w.copy()
        tau0, duty0 = np.empty(n), np.empty(n)
        s0 = CK.law(fw.w, fw.p, fw.s, fw._tp, fw._gp, q, q_ref, qd_ref, q_fb, qd_fb, ct_ff, g_fb,
                    tau0, duty0, m)
        ff0 = fw.w[CK.FF].copy()
        fw.w[:] = w0
        tau1, duty1 = np.empty(n), np.empty(n)
        s1 = CK.law_dynamics(fw.w, fw.p, fw.s, fw._tp, fw._gp, q, q_ref, qd_ref, qdd_ref, q_fb,
                             qd_fb, tau1, duty1, m, fw._dynk, np.zeros(0, np.int64), 0.0, 1.0)
        assert s0 == s1
        assert np.array_equal(_bits(fw.w[CK.FF]), _bits(ff0))
        assert np.array_equal(_bits(tau1), _bits(tau0)) and np.array_equal(_bits(duty1),
                                                                          _bits(duty0))


@needs_gxx
def test_a_failed_build_says_why_and_is_not_retried_at_every_start(tmp_path):
    """A source that does not compile: the line names g++'s error; the next start reads the
    remembered failure instead of compiling again."""
    bad = tmp_path / "bad.cpp"
    bad.write_text("this is not C++\n")
    code = (f"import hil_jit.pinocchio as P, pathlib; P.SOURCE = pathlib.Path({str(bad)!r})\n"
            "print(P.shim())\n")
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    first, second = _python(code, env), _python(code, env)
    for r in (first, second):
        assert r.returncode == 0 and r.stdout.strip() == "None", r.stderr
        assert "Traceback" not in r.stderr
    said = [x for x in first.stderr.splitlines() if x.startswith("pinocchio shim: ")]
    assert len(said) == 1 and "g++ failed (exit 1): " in said[0] and "error" in said[0], said
    again = [x for x in second.stderr.splitlines() if x.startswith("pinocchio shim: ")]
    assert len(again) == 1 and "(an earlier build; remove " in again[0], again
    assert not any(x.startswith("compiling") for x in second.stderr.splitlines())


def test_prefetch_builds_once_and_the_caller_waits_for_it(monkeypatch):
    """prefetch's thread and a caller of shim() meanwhile: one build, one result for both
    (the caller waits for the thread's build instead of starting a second)."""
    import threading
    import time

    calls, result = [], object()
    started = threading.Event()

    def slow_build():
        calls.append(threading.current_thread().name)
        started.set()
        time.sleep(0.3)
        P._loaded = result
        return result

    monkeypatch.setattr(P, "_loaded", P._UNSET)
    monkeypatch.setattr(P, "_shim", slow_build)
    monkeypatch.delenv(P.DISABLE_ENV, raising=False)
    P.prefetch()
    assert started.wait(10)
    assert P.shim() is result
    assert calls == ["pinocchio-shim-build"]
    P.prefetch()                      # tried already: nothing started
    assert calls == ["pinocchio-shim-build"]
