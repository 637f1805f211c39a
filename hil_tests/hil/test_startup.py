"""``hil up``'s start (issue 16): what a cold start says while it compiles, a cache home that
cannot be written, the controller started before the plant is ready, and the ``hil``
processes that have no kernels to load not importing numba."""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys

import pytest

from hil.runners.launcher import Child
from plant_server import kernels as PK
from hil_tests.programs import REPO

PR_CAPBSET_DROP, CAP_DAC_OVERRIDE = 24, 1


def _without_dac_override() -> None:
    """In the child before exec: root without CAP_DAC_OVERRIDE, so a mode 0555 directory is
    read-only for it too (as for any other user)."""
    if ctypes.CDLL(None, use_errno=True).prctl(PR_CAPBSET_DROP, CAP_DAC_OVERRIDE, 0, 0, 0):
        raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def _read_only_dir(path):
    """``path`` made read-only, and how to start a child that cannot write it (root: without
    CAP_DAC_OVERRIDE; skipped if that cannot be dropped)."""
    path.mkdir()
    path.chmod(0o555)
    if not os.access(path, os.W_OK):
        return None
    probe = subprocess.run([sys.executable, "-c", f"import os; print(os.access({str(path)!r}, 2))"],
                           preexec_fn=_without_dac_override, capture_output=True, text=True)
    if probe.returncode != 0 or probe.stdout.strip() != "False":
        pytest.skip(f"cannot make {path} read-only for a child process: {probe.stderr.strip()}")
    return _without_dac_override


def test_a_cold_start_with_a_read_only_cache_home_runs_and_says_what_it_does(tmp_path):
    """XDG_CACHE_HOME read-only, an empty temp dir: the plant caches its kernels in the temp
    dir and says so in one line; it compiles them (the notice threshold shortened to 0 s, so
    that the line does not depend on how fast this machine compiles) and hil up shows that
    line too, once, prefixed with the program's name; the session runs."""
    ro = tmp_path / "ro-home"
    preexec = _read_only_dir(ro)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(ro), TMPDIR=str(tmp), HIL_JIT_NOTICE_AFTER_S="0")
    r = subprocess.run([sys.executable, "-m", "hil", "up", "--duration", "0.05", "--json",
                        "--port", "0", "--admin-port", "0"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=300, preexec_fn=preexec)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["exit"] == "ok"
    fallback = tmp / f"hil-workbench-{os.getuid()}" / "numba"
    lines = r.stderr.splitlines()
    said = [line for line in lines if line.startswith("plant: kernel cache: ")]
    assert said == [f"plant: kernel cache: cannot write {ro}/hil-workbench/numba (Permission "
                    f"denied); caching in {fallback} instead"], r.stderr
    compiling = [line for line in lines if line.startswith("plant: compiling")
                 and "Pinocchio shim" not in line]
    assert compiling == [f"plant: compiling the plant kernels (first run, ~{PK.COMPILE_S} s; "
                         f"cached in {fallback})"], r.stderr
    # the shim: built once, by whichever program starts its build first (each starts it in a
    # thread before compiling; the other waits for that build)
    shim = [line.split(": ", 1)[1] for line in lines if "compiling the Pinocchio shim" in line]
    assert shim == ([f"compiling the Pinocchio shim (first run, ~6 s; cached in {fallback})"]
                    if shutil.which("g++") else []), r.stderr   # (no g++: tested elsewhere)
    assert any(fallback.glob("hil_pinocchio_shim-*.so")) == bool(shim)
    notices = [line for line in lines if line.startswith(("plant: ", "controller: "))]
    assert len(notices) == len(set(notices)), r.stderr   # each program says each thing once
    assert any(fallback.rglob("*.nbi")), "the kernels were not cached in the fallback"
    assert not any(ro.iterdir())


def test_a_controller_started_before_its_arguments_runs_with_the_ones_given_later():
    with Child("controller", "controller_target", None, cwd=REPO) as child:
        child.run(["--help"])
        assert child.wait(60) == 0, child.stderr
    assert child.stdout.startswith("usage: python -m controller_target"), child.stderr


def test_a_program_run_later_has_the_argv_python_m_gives_it(tmp_path):
    """sys.argv as under ``python -m MODULE ARGS`` (the recordings' metadata keep it)."""
    pkg = tmp_path / "argv_probe"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "__main__.py").write_text("import sys\n\n\ndef main(args):\n"
                                     "    print(sys.argv == [__file__, *args], args)\n    return 3\n")
    env = {"PYTHONPATH": f"{tmp_path}{os.pathsep}{REPO}"}
    with Child("probe", "argv_probe", None, cwd=REPO, env=env) as child:
        child.run(["--x", "1"])
        assert child.wait(60) == 3, child.stderr
    assert child.stdout.strip() == "True ['--x', '1']"


def test_a_controller_started_before_its_arguments_exits_quietly_if_none_come():
    """What the launcher leaves when the plant did not start: end of input, exit 0."""
    with Child("controller", "controller_target", None, cwd=REPO) as child:
        child.proc.stdin.close()
        assert child.wait(60) == 0
    assert child.stdout == "" and child.stderr == ""


def test_the_hil_processes_without_kernels_do_not_import_numba():
    """hil --help, the hil up parent (launcher, report) and hil replay's summary: numba's
    import (0.2-0.4 s, more on a loaded machine) is for the programs that run kernels."""
    code = ("import sys\n"
            "from hil.cli import build_parser\n"
            "build_parser().format_help()\n"
            "import hil.runners.launcher, hil.report, hil.replay.summary, controller_target.metrics\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_a_command_builds_only_its_own_parser_and_it_is_the_same_one(capsys):
    """``hil up`` imports none of the other commands (Pinocchio among their imports: 0.1-0.3 s
    before the plant could start), and each command's parser is the one the full ``hil``
    parser has (``hil CMD --help`` is unchanged)."""
    from hil.cli import COMMANDS, build_parser, command_of

    code = ("import sys\n"
            "from hil.cli import build_parser, command_of\n"
            "build_parser(command_of(['up', '--duration', '1']))\n"
            "print('pinocchio' in sys.modules, 'hil.commands.invdyn' in sys.modules)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.stdout.strip() == "False False", r.stderr
    assert command_of(["--help"]) is None and command_of([]) is None
    assert command_of(["upp"]) is None and command_of(["--version", "up"]) is None

    def help_of(parser, name):
        with pytest.raises(SystemExit):
            parser.parse_args([name, "--help"])
        return capsys.readouterr().out

    full = build_parser()
    for _, name in COMMANDS:
        assert help_of(build_parser(command_of([name])), name) == help_of(full, name)


@pytest.mark.parametrize("overrides", [
    {},                                                    # the fast path, then the stop's
    {"plant": {"integrator": "rk4"}},                      # the numpy path
    {"plant": {"friction": "lugre"}},
    {"plant": {"actuator": {"electrical_lag_s": 0.001}}},
], ids=["default", "rk4", "lugre", "lag"])
def test_a_session_compiles_nothing_after_the_plant_is_ready(overrides):
    """Every kernel signature a session calls is compiled (or loaded) before the plant says
    ready (and the firmware's before its first tick): a kernel compiled at the first command stalls a cold realtime plant for seconds
    (its controller drops the link for silence and reconnects, over and over)."""
    import hil_jit
    from hil.runners.inprocess import run_lockstep
    from hil_config.schema import from_dict
    from controller_target import kernels as firmware_kernels
    from plant_server import kernels

    kernels.compile_kernels(numpy_path=True)
    firmware_kernels.compile_kernels()
    before = {id(d): list(d.signatures) for d in hil_jit._dispatchers}
    run_lockstep(from_dict({"scenario": {"duration_s": 1.5}, **overrides}))   # reaches a stop
    late = {d.py_func.__qualname__: [s for s in d.signatures if s not in before.get(id(d), [])]
            for d in hil_jit._dispatchers}
    assert {k: v for k, v in late.items() if v} == {}
