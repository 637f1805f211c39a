"""hil_jit: where the compiled kernels are cached (with its fallbacks, each said in one line)
and the notice a slow compile or cache load prints."""

from __future__ import annotations

import io
import os
import subprocess
import textwrap


import hil_jit


def test_importing_hil_jit_does_not_import_numba(python):
    code = "import sys, hil_jit; hil_jit.is_notice('x'); print('numba' in sys.modules)"
    out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.stdout.strip() == "False", out.stderr


def test_cache_dir_rule_and_its_fallbacks(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    # NUMBA_CACHE_DIR wins; else XDG_CACHE_HOME/hil-workbench/numba; nothing said
    assert hil_jit.choose_cache_dir({"NUMBA_CACHE_DIR": str(tmp_path / "n"),
                                     "XDG_CACHE_HOME": str(tmp_path / "x")}, str(tmp)) == (
        tmp_path / "n", [])
    assert hil_jit.choose_cache_dir({"XDG_CACHE_HOME": str(tmp_path / "x")}, str(tmp)) == (
        tmp_path / "x" / "hil-workbench" / "numba", [])
    # a cache home that cannot be written (a file where a directory should be: even root
    # cannot create it): the user's private temp dir, said in one line
    blocker = tmp_path / "file"
    blocker.write_text("")
    d, lines = hil_jit.choose_cache_dir({"XDG_CACHE_HOME": str(blocker)}, str(tmp))
    assert d == tmp / f"hil-workbench-{os.getuid()}" / "numba" and d.is_dir()
    assert len(lines) == 1 and lines[0].startswith("kernel cache: cannot write ")
    assert str(blocker) in lines[0] and str(d) in lines[0] and hil_jit.is_notice(lines[0])
    # the temp dir unusable too: caching off, one line
    d, lines = hil_jit.choose_cache_dir({"NUMBA_CACHE_DIR": str(blocker / "n")}, str(blocker))
    assert d is None and len(lines) == 1
    assert "caching off" in lines[0] and str(blocker / "n") in lines[0]


def test_a_temp_fallback_shared_with_another_user_is_refused(tmp_path):
    """numba's cache files are pickles: a temp directory others can write is not used."""
    shared = tmp_path / f"hil-workbench-{os.getuid()}"
    shared.mkdir()
    shared.chmod(0o777)
    blocker = tmp_path / "file"
    blocker.write_text("")
    d, lines = hil_jit.choose_cache_dir({"XDG_CACHE_HOME": str(blocker)}, str(tmp_path))
    assert d is None and "not a private directory" in lines[0] and "caching off" in lines[0]


def test_no_notice_when_the_block_ends_before_the_threshold():
    assert hil_jit.NOTICE_AFTER_S == 1.0   # the default: anything over a second says so
    out = io.StringIO()
    with hil_jit.compiling_notice("the kernels", 3, stream=out):
        pass
    assert out.getvalue() == ""


# a fresh process with an empty cache: compile a kernel (cold), then load it (warm); the
# threshold is shortened through after_s and the block waits for the notice, so whether a
# line comes does not depend on how fast this machine compiles
_NOTICE = textwrap.dedent("""
    import sys, threading
    sys.path.insert(0, sys.argv[1])
    import hil_jit, kern
    said = threading.Event()

    class Out:
        def write(self, s):
            sys.stdout.write(s)
            said.set()

        def flush(self):
            sys.stdout.flush()

    with hil_jit.compiling_notice("the test kernel", 2, stream=Out(), after_s=0.01):
        kern.twice.compile("float64(float64)")
        assert said.wait(30)
    assert kern.twice(2.0) == 4.0
""")


def test_the_notice_says_compiling_on_a_cold_cache_and_loading_on_a_warm_one(python, tmp_path):
    (tmp_path / "kern.py").write_text("from hil_jit import jit\n\n\n@jit\ndef twice(x):\n"
                                      "    return 2.0 * x\n")
    cache = tmp_path / "cache"
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    lines = []
    for _ in range(2):
        res = subprocess.run([python, "-c", _NOTICE, str(tmp_path)], env=env, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        lines.append(res.stdout.strip())
    assert lines[0] == f"compiling the test kernel (first run, ~2 s; cached in {cache})"
    assert lines[1] == f"loading the test kernel from the cache in {cache} (compiled on an earlier run)"
    assert all(hil_jit.is_notice(line) for line in lines)



def test_with_caching_off_the_kernels_still_compile_and_the_notice_says_so(python, tmp_path):
    (tmp_path / "kern.py").write_text("import hil_jit\n"
                                      "hil_jit._chosen = None  # choose_cache_dir found nothing\n"
                                      "from hil_jit import jit\n\n\n@jit\ndef twice(x):\n"
                                      "    return 2.0 * x\n")
    res = subprocess.run([python, "-c", _NOTICE, str(tmp_path)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "compiling the test kernel (~2 s; caching off: every start compiles)"
    assert not (tmp_path / "__pycache__").exists() or not any(
        p.suffix in (".nbi", ".nbc") for p in (tmp_path / "__pycache__").iterdir())
