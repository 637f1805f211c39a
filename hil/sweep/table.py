"""The results table of a sweep: one row per run, written as CSV, Parquet or JSON.

Columns, in order: ``run_id``; the swept keys (``controller.kp[1]``, ...); ``status`` (``ok``
or ``failed``); per report figure F (``rmse_rad``, ``max_abs_err_rad``, ``ss_err_rad``,
``ise``, ``overshoot_pct``) one column per joint ``F_j1`` .. ``F_jn`` and the aggregates over
joints ``F_max`` and ``F_mean`` of the magnitudes (``ss_err_rad`` is signed per joint);
``final_state``, ``exit``, ``duration_s`` (simulated), ``ticks``, ``stale_ticks``, ``wall_s``
(wall-clock time of the run, the one column that differs between two identical sweeps) and
``error``. Rows are sorted by run id. A figure that does not exist for a run (a failed run;
the overshoot of a joint that never stepped) is empty (CSV), null (JSON, Parquet).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

import hil_config.schema as C
from hil.errors import UserError
from hil.sweep.run import RunResult

FIGURES = ("rmse_rad", "max_abs_err_rad", "ss_err_rad", "ise", "overshoot_pct")
AGGREGATES = ("max", "mean")
TRIPPED = ("ESTOP", "SAFE_STOP")   # final states of a run the safety layer stopped
FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".json": "json"}
INT_COLUMNS = ("run_id", "ticks", "stale_ticks")
TEXT_COLUMNS = ("status", "final_state", "exit", "error")


def figure_columns(n_joints: int) -> list[str]:
    cols = []
    for f in FIGURES:
        cols += [f"{f}_j{j + 1}" for j in range(n_joints)] + [f"{f}_{a}" for a in AGGREGATES]
    return cols


def columns(axes: list[str], n_joints: int) -> list[str]:
    return (["run_id", *axes, "status", *figure_columns(n_joints), "final_state", "exit",
             "duration_s", "ticks", "stale_ticks", "wall_s", "error"])


def _num(x: Any) -> float | None:
    if x is None or isinstance(x, bool):
        return None
    x = float(x)
    return None if math.isnan(x) else x


def row(result: RunResult, values: dict[str, Any], n_joints: int) -> dict[str, Any]:
    """Flatten a run's report into a table row."""
    r: dict[str, Any] = {"run_id": result.run_id, **values, "status": result.status}
    joints = result.report.get("joints", []) if result.status == "ok" else []
    for f in FIGURES:
        per = [_num(joints[j].get(f)) if j < len(joints) else None for j in range(n_joints)]
        for j, v in enumerate(per):
            r[f"{f}_j{j + 1}"] = v
        mags = [abs(v) for v in per if v is not None]
        r[f"{f}_max"] = max(mags) if mags else None
        r[f"{f}_mean"] = sum(mags) / len(mags) if mags else None
    rep = result.report
    timing = rep.get("timing") or {}
    r.update(final_state=rep.get("final_state"), exit=rep.get("exit"),
             duration_s=_num(rep.get("duration_s")), ticks=timing.get("ticks"),
             stale_ticks=timing.get("stale_ticks"), wall_s=round(result.wall_s, 4),
             error=result.error)
    return r


def format_for(path: Path) -> str:
    fmt = FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise UserError(f"--out {str(path)!r}: unknown table format {path.suffix or '(none)'!r}; "
                        "use .csv, .parquet or .json")
    return fmt


# ---------------------------------------------------------------- cells
def cell_text(v: Any) -> str:
    """A value as CSV text: numbers round-trip exactly, lists as TOML arrays."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(cell_text(x) if not isinstance(x, str) else json.dumps(x)
                               for x in v) + "]"
    return str(v)


def _from_text(col: str, text: str, axes: set[str]) -> Any:
    if text == "":
        return None if col != "error" else ""
    if col in axes:
        return C.parse_value(text)
    if col in TEXT_COLUMNS:
        return text
    if col in INT_COLUMNS:
        return int(text)
    return float(text)


# ---------------------------------------------------------------- write / read
def write(path: Path, rows: list[dict], cols: list[str]) -> None:
    """Write the table atomically (a reader never sees half a file), sorted by run id."""
    rows = sorted(rows, key=lambda r: r["run_id"])
    fmt = format_for(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if fmt == "csv":
            with open(tmp, "w", newline="", encoding="utf-8") as f:
                w = csv.writer(f, lineterminator="\n")
                w.writerow(cols)
                for r in rows:
                    w.writerow([cell_text(r.get(c)) for c in cols])
        elif fmt == "json":
            with open(tmp, "w", encoding="utf-8") as f:
                json.dump([{c: r.get(c) for c in cols} for r in rows], f, indent=1,
                          allow_nan=False)
                f.write("\n")
        else:
            _write_parquet(tmp, rows, cols)
        os.replace(tmp, path)
    except OSError as exc:
        raise UserError(f"cannot write the results table {str(path)!r}: "
                        f"{exc.strerror or exc}") from None


def _write_parquet(tmp: Path, rows: list[dict], cols: list[str]) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise UserError("a .parquet table needs pyarrow (pip install pyarrow); .csv and .json "
                        "work without it") from None
    arrays = {}
    for c in cols:
        vals = [r.get(c) for r in rows]
        if any(isinstance(v, (list, tuple)) for v in vals):
            vals = [None if v is None else cell_text(v) for v in vals]
        elif (any(isinstance(v, float) for v in vals)
              and all(v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))
                      for v in vals)):
            vals = [None if v is None else float(v) for v in vals]
        try:
            arrays[c] = pa.array(vals)
        except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed types: keep them as text
            arrays[c] = pa.array([None if v is None else cell_text(v) for v in vals])
    pq.write_table(pa.table(arrays), tmp)


def read(path: Path) -> tuple[list[str], list[dict]]:
    """(columns, rows) of a table this module wrote."""
    fmt = format_for(path)
    try:
        if fmt == "csv":
            with open(path, newline="", encoding="utf-8") as f:
                reader = csv.reader(f)
                cols = next(reader, None)
                if not cols or cols[0] != "run_id":
                    raise UserError(f"{str(path)!r} is not a sweep results table (its first "
                                    "column is not run_id)")
                axes = set(axis_columns(cols))
                rows = [{c: _from_text(c, t, axes) for c, t in zip(cols, line)} for line in reader]
        elif fmt == "json":
            data = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(data, list) or not all(isinstance(r, dict) and "run_id" in r for r in data):
                raise UserError(f"{str(path)!r} is not a sweep results table (expected a JSON "
                                "array of rows with run_id)")
            cols = list(data[0]) if data else ["run_id"]
            rows = data
        else:
            try:
                import pyarrow.parquet as pq
            except ImportError:
                raise UserError("reading a .parquet table needs pyarrow (pip install pyarrow)") from None
            table = pq.read_table(path)
            cols = table.column_names
            axes = set(axis_columns(cols))
            rows = table.to_pylist()
            for r in rows:
                for c in axes:
                    if isinstance(r.get(c), str):
                        r[c] = C.parse_value(r[c])
    except FileNotFoundError:
        raise UserError(f"results table {str(path)!r} does not exist") from None
    except OSError as exc:
        raise UserError(f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    except (ValueError, csv.Error) as exc:
        raise UserError(f"{str(path)!r} is not a readable sweep results table: {exc}") from None
    return cols, sorted(rows, key=lambda r: r["run_id"])


def axis_columns(cols: list[str]) -> list[str]:
    """The swept keys of a table: the columns between run_id and status."""
    if "status" not in cols:
        raise UserError("not a sweep results table: it has no status column")
    return cols[1:cols.index("status")]


def n_joints_of(cols: list[str]) -> int:
    return sum(1 for c in cols if c.startswith(f"{FIGURES[0]}_j"))


# ---------------------------------------------------------------- best
def resolve_figure(name: str, cols: list[str]) -> str:
    """``rmse_rad`` -> ``rmse_rad_max`` (the worst joint); ``rmse_rad_j2``, ``_mean``... as is."""
    if name in FIGURES:
        name = f"{name}_max"
    numeric = [c for c in cols if c not in ("run_id", "status", "final_state", "exit", "error")
               and c not in axis_columns(cols)]
    if name not in numeric:
        raise UserError(f"unknown figure {name!r}; use one of {', '.join(FIGURES)} (the worst "
                        f"joint), with _j1.._j{n_joints_of(cols)}, _max or _mean, or one of "
                        "duration_s, ticks, stale_ticks, wall_s")
    return name


def best(rows: list[dict], figure: str) -> tuple[dict | None, int]:
    """The finished run with the smallest |figure| (ties: lowest run id) and how many tripped
    runs (final state ESTOP/SAFE_STOP) were left out."""
    ok = [r for r in rows if r.get("status") == "ok" and r.get(figure) is not None]
    tripped = [r for r in ok if r.get("final_state") in TRIPPED]
    ok = [r for r in ok if r.get("final_state") not in TRIPPED]
    if not ok:
        return None, len(tripped)
    return min(ok, key=lambda r: (abs(r[figure]), r["run_id"])), len(tripped)


def overrides_text(values: dict[str, Any]) -> list[str]:
    """``KEY=VALUE`` lines, as ``hil up --set`` takes them."""
    return [f"{k}={cell_text(v) if not isinstance(v, str) else v}" for k, v in values.items()]
