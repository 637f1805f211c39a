"""``hil replay --export csv|npz``: the recording's time series, for analysis elsewhere."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

from hil_recording.reader import SessionRecording

from hil.errors import UserError
from hil.replay.common import rows_at


def export(rec: SessionRecording, fmt: str, out: Path) -> dict:
    """Every time series (Scalars blocks) with its timelines, as npz arrays or one CSV."""
    series = dict(sorted(rec.series.items()))
    if not series:
        raise UserError(f"{rec.paths[0]} holds no time series to export")
    rows = sum(len(s.tick) for s in series.values())
    if fmt == "npz":
        arrays = {}
        for name, s in series.items():
            arrays[name] = s.values
            arrays[f"{name}@tick"] = s.tick
            arrays[f"{name}@sim_time_s"] = s.sim_time_s
            arrays[f"{name}@wall_time_s"] = s.wall_time_s
        if out.suffix != ".npz":
            out = out.with_name(out.name + ".npz")   # what numpy would write anyway
    try:
        if fmt == "npz":
            np.savez_compressed(out, **arrays)
        else:
            _write_csv(rec, series, out)
    except OSError as exc:
        raise UserError(f"cannot write {out}: {exc.strerror or exc}; choose another --out "
                        "(its directory must exist)", exit_code=1) from None
    return {"series": list(series), "rows": rows, "path": str(out)}


def _cell(v) -> str:
    """A CSV number: Python's shortest round-trip repr of a float64 (``np.float64(0.001)``
    would be numpy's repr), empty for NaN."""
    v = float(v)
    return "" if math.isnan(v) else repr(v)


def _write_csv(rec: SessionRecording, series: dict, out: Path) -> None:
    """One row per (source, tick): source, tick, sim_time_s, wall_time_s, then one column
    per series (``plant/q[1]`` ...); a source's rows leave the other's columns empty."""
    n_of = {name: s.values.shape[1] for name, s in series.items()}
    columns = [f"{name}[{j + 1}]" for name in series for j in range(n_of[name])]
    buf = io.StringIO()
    buf.write("source,tick,sim_time_s,wall_time_s," + ",".join(columns) + "\n")
    groups: dict[str, list] = {}
    for name in series:
        groups.setdefault(name.split("/", 1)[0], []).append(name)
    start = 0
    offsets = {}
    for name in series:
        offsets[name] = start
        start += n_of[name]
    for source, names in groups.items():
        base = series[names[0]]
        tick = base.tick
        block = np.full((len(tick), len(columns)), np.nan)
        for name in names:
            s = series[name]
            rows = rows_at(tick, s.tick) if not np.array_equal(s.tick, tick) else np.arange(len(tick))
            ok = rows >= 0
            block[rows[ok], offsets[name]:offsets[name] + n_of[name]] = s.values[ok]
        for i in range(len(tick)):
            cells = [_cell(base.sim_time_s[i]), _cell(base.wall_time_s[i])]
            cells += [_cell(v) for v in block[i]]
            buf.write(f"{source},{int(tick[i])}," + ",".join(cells) + "\n")
    out.write_text(buf.getvalue(), encoding="utf-8")
