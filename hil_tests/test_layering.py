"""The import rules of docs/architecture.md ("Packages and who may import whom"), checked on
the source: each package imports only the layers below it, plant_server and
controller_target never import each other, and the tests of a package import nothing above
it (hil_tests/hil, hil_tests/network and the top-level tests may use everything)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# package -> the project packages it may import (besides itself)
ALLOWED = {
    "protocol": set(),
    "hil_config": set(),
    "hil_timing": set(),
    "hil_jit": set(),
    "robot_model": set(),
    "hil_recording": {"protocol", "hil_config", "hil_timing"},
    "plant_server": {"protocol", "hil_config", "hil_timing", "hil_recording", "robot_model",
                     "hil_jit"},
    "controller_target": {"protocol", "hil_config", "hil_timing", "hil_recording", "robot_model",
                          "hil_jit"},
}
ALLOWED["hil"] = set(ALLOWED) | {"hil"}
LEAVES = {p for p, below in ALLOWED.items() if not below}
PROJECT = set(ALLOWED) | {"hil_tests"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out & PROJECT


def _violations(root: Path, package: str, allowed: set[str]) -> list[str]:
    bad = []
    for path in sorted(root.rglob("*.py")):
        for top in sorted(_imports(path) - allowed - {package}):
            bad.append(f"{path.relative_to(REPO)} imports {top}")
    return bad


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_only_the_layers_below_it(package):
    allowed = ALLOWED[package] - {"hil_tests"}
    assert _violations(REPO / package, package, allowed) == [], (
        f"{package} may import only {sorted(allowed) or 'no project package'} "
        "(docs/architecture.md)")


@pytest.mark.parametrize("package", sorted(set(ALLOWED) - {"hil"}))
def test_the_tests_of_a_package_import_nothing_above_it(package):
    root = REPO / "hil_tests" / package
    if not root.is_dir():
        pytest.skip(f"no hil_tests/{package}")
    # the tests' own support code (conftest, hil_tests/*.py helpers) is shared by all tests,
    # and a test may build its inputs with the leaf packages (a Config, a clock, frames)
    allowed = ALLOWED[package] | LEAVES | {"hil_tests"}
    assert _violations(root, package, allowed) == [], (
        f"hil_tests/{package} may import {sorted(allowed)}: use the helpers in "
        "hil_tests/conftest.py instead of hil")
