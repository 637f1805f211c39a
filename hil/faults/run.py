"""Running the network-fault matrix: the rows of :mod:`hil.faults.rows` one after another
(or a foreign controller's, :mod:`hil.faults.foreign`), and what ``hil faults matrix``
prints of them: the table, the closing summary line and the ``--json`` document.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

from hil.errors import UserError
from hil.faults.rows import ROWS, RowResult


def run_rows(names: list[str] | None = None, workdir: Path | None = None,
             on_result: Callable[[RowResult], None] | None = None,
             controller_cmd: str | None = None) -> list[RowResult]:
    """Run the rows ``names`` (all: None) with their session files under ``workdir`` (a
    temporary directory, removed after: None); ``on_result`` is called after each row. A
    row that raises is a failed row, not a crash."""
    names = list(ROWS) if not names else names
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise UserError(f"unknown matrix row(s) {', '.join(unknown)}; rows: {', '.join(ROWS)}")
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="hil-faults-")
        workdir = Path(tmp.name)
    try:
        if controller_cmd:
            from hil.faults.foreign import run_foreign
            return run_foreign(controller_cmd, names, Path(workdir), RowResult, ROWS, on_result)
        cache: dict = {}
        out = []
        for name in names:
            fault, expected, fn = ROWS[name]
            t0 = time.monotonic()
            try:
                result = fn(Path(workdir) / name, cache)
            except Exception as exc:  # a row that breaks is a failed row, not a crash
                result = RowResult(name, fault, expected, f"error: {type(exc).__name__}: {exc}",
                                   False)
            result.figures["wall_s"] = round(time.monotonic() - t0, 2)
            out.append(result)
            if on_result is not None:
                on_result(result)
        return out
    finally:
        if tmp is not None:
            tmp.cleanup()


def judged(results: list[RowResult]) -> list[RowResult]:
    """The rows that were judged (with a foreign controller some are not: skip)."""
    return [r for r in results if not r.skipped]


def passed(results: list[RowResult]) -> bool:
    """The matrix's verdict (and exit code): at least one row judged, every judged row passed."""
    j = judged(results)
    return bool(j) and all(r.passed for r in j)


def render(results: list[RowResult]) -> str:
    """The table, in Markdown."""
    lines = ["| row | fault | expected | outcome | detection | recovery | pass |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        det = "-" if r.detection_ms is None else f"{r.detection_ms:.1f} ms"
        rec = "-" if r.recovery_ms is None else f"{r.recovery_ms:.0f} ms"
        lines.append(f"| {r.row} | {r.fault} | {r.expected} | {r.outcome} | {det} | {rec} | "
                     f"{r.verdict} |")
    return "\n".join(lines)


def summary(results: list[RowResult]) -> str:
    """The closing line: ``17/17 passed`` or ``15/17 passed; FAIL: latency, stall`` (rows not
    judged, with a foreign controller, are counted apart)."""
    j = judged(results)
    failed = [r.row for r in j if not r.passed]
    line = f"{len(j) - len(failed)}/{len(j)} passed"
    if failed:
        line += "; FAIL: " + ", ".join(failed)
    if len(j) < len(results):
        line += f"; {len(results) - len(j)} not judged (skip)"
    return line


def as_json(results: list[RowResult]) -> dict:
    """The ``--json`` document: every row, the verdict, how many rows were judged."""
    j = judged(results)
    return {"rows": [r.as_dict() for r in results], "passed": passed(results),
            "judged": len(j), "skipped": len(results) - len(j)}
