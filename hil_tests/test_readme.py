"""README.md's test command (the one .ci/run runs) ends with pytest's closing summary, so
that a person and CI both see "N passed, M failed": `-q` in pyproject's addopts plus a `-q`
in the command would make pytest -qq, which prints no summary line at all."""

import re
import shlex
import subprocess
import sys

from hil_tests.programs import REPO


def readme_test_command() -> list[str]:
    text = (REPO / "README.md").read_text()
    m = re.search(r"<!-- test-command -->\s*```sh\n(.+?)\n```", text, re.S)
    assert m, "README.md has no ```sh block after <!-- test-command -->"
    return shlex.split(m.group(1))


def test_the_test_command_prints_a_closing_summary(tmp_path):
    argv = readme_test_command()
    assert argv[1:3] == ["-m", "pytest"], argv
    (tmp_path / "test_two.py").write_text("def test_ok():\n    pass\n\n"
                                          "def test_not_ok():\n    assert False\n")
    # the command's own flags, with this repo's pytest config, on a file of two tests
    r = subprocess.run([sys.executable, *argv[1:], "-c", str(REPO / "pyproject.toml"),
                        "-p", "no:cacheprovider", str(tmp_path / "test_two.py")],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1
    assert re.search(r"\b1 failed, 1 passed in [0-9.]+s", r.stdout), r.stdout
