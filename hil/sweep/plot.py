"""The picture of a sweep (``hil sweep --plot out.png``), drawn with matplotlib's Agg canvas.

One swept key: a bar chart of the figure per value (the seed's Kp vs RMS error chart), or a
scatter plot when the values are many (random samples). Two keys: a heat map over the grid
of their values (a scatter coloured by the figure for random samples). The best run (the
smallest |figure|) is marked; failed runs are shown as such, not left out silently.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.errors import UserError
from hil.sweep.spec import unit_of
from hil.sweep.table import best, cell_text

MAX_CATEGORIES = 30
FIGURE_NAMES = {"rmse_rad": ("RMS tracking error", "rad"),
                "max_abs_err_rad": ("max |tracking error|", "rad"),
                "ss_err_rad": ("steady-state error", "rad"),
                "ise": ("integral of squared error", "rad² s"),
                "overshoot_pct": ("overshoot", "%"),
                "duration_s": ("simulated duration", "s"), "ticks": ("ticks", ""),
                "stale_ticks": ("stale ticks", ""), "wall_s": ("wall-clock time per run", "s")}


def figure_label(figure: str) -> str:
    """``rmse_rad_j1`` -> 'RMS tracking error, joint 1 [rad]'."""
    base, _, which = figure.rpartition("_")
    if base not in FIGURE_NAMES:
        base, which = figure, ""
    name, unit = FIGURE_NAMES.get(base, (figure, ""))
    if which.startswith("j") and which[1:].isdigit():
        name += f", joint {which[1:]}"
    elif which == "max":
        name += ", worst joint"
    elif which == "mean":
        name += ", mean over joints"
    if base == "ss_err_rad" and which in ("max", "mean"):
        name = name.replace("steady-state error", "|steady-state error|")
    return f"{name} [{unit}]" if unit else name


def axis_label(key: str) -> str:
    unit = unit_of(key)
    return f"{key} [{unit}]" if unit else key


def _text(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return v if isinstance(v, str) else cell_text(v)


def _sort_key(v: Any):
    if isinstance(v, bool):
        return (1, int(v), "")
    if isinstance(v, (int, float)):
        return (0, v, "")
    return (2, 0, _text(v))


def _distinct(rows: list[dict], key: str) -> list[Any]:
    seen: dict[str, Any] = {}
    for r in rows:
        seen.setdefault(_text(r[key]), r[key])
    return sorted(seen.values(), key=_sort_key)


def _is_numeric(values: list[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def check_plottable(axes: list[str]) -> None:
    if len(axes) not in (1, 2):
        raise UserError(f"--plot draws one swept key (a bar chart) or two (a heat map); this "
                        f"sweep has {len(axes)} ({', '.join(axes)}); plot from the table instead")


def plot(path: Path, rows: list[dict], axes: list[str], figure: str, title: str) -> None:
    check_plottable(axes)
    if not rows:
        raise UserError("--plot: the table has no runs to draw")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5.2), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    top, _ = best(rows, figure)
    failed = sum(1 for r in rows if r.get("status") != "ok")
    if len(axes) == 1:
        _one(fig, ax, rows, axes[0], figure, top)
    else:
        _two(fig, ax, rows, axes[0], axes[1], figure, top)
    sub = f"{len(rows)} runs"
    if failed:
        sub += f", {failed} failed"
    if top is not None:
        sub += f"; best: run {top['run_id']}, {top[figure]:.4g}"
    ax.set_title(f"{title}\n{sub}", fontsize=10)
    fig.tight_layout()
    try:
        fig.savefig(path, format="png")
    except OSError as exc:
        raise UserError(f"cannot write {str(path)!r}: {exc.strerror or exc}") from None


def _value(r: dict, figure: str) -> float:
    v = r.get(figure) if r.get("status") == "ok" else None
    return math.nan if v is None else float(v)


def _one(fig, ax, rows, key, figure, top) -> None:
    values = _distinct(rows, key)
    if len(values) > MAX_CATEGORIES and _is_numeric(values):
        ok = [r for r in rows if not math.isnan(_value(r, figure))]
        ax.scatter([r[key] for r in ok], [_value(r, figure) for r in ok], s=18, color="C0")
        bad = [r for r in rows if math.isnan(_value(r, figure))]
        if bad:
            ax.scatter([r[key] for r in bad], [0.0] * len(bad), marker="x", color="C3",
                       label="failed")
            ax.legend()
        if top is not None:
            ax.scatter([top[key]], [top[figure]], s=80, facecolors="none", edgecolors="C2",
                       linewidths=2)
    else:
        # one bar per value; repeated values (a list sweep) are shown as their mean
        labels = [_text(v) for v in values]
        heights, n_failed = [], []
        for v in values:
            group = [r for r in rows if _text(r[key]) == _text(v)]
            vals = [x for x in (_value(r, figure) for r in group) if not math.isnan(x)]
            heights.append(float(np.mean(vals)) if vals else math.nan)
            n_failed.append(len(group) - len(vals))
        x = np.arange(len(values))
        colors = ["C2" if top is not None and _text(top[key]) == lab else "C0" for lab in labels]
        bars = ax.bar(x, [0.0 if math.isnan(h) else h for h in heights], color=colors, width=0.7)
        finite = [h for h in heights if not math.isnan(h)]
        pad = 0.01 * (max(finite) if finite else 1.0)
        for b, h, nf in zip(bars, heights, n_failed):
            text = "failed" if math.isnan(h) else f"{h:.3g}"
            ax.text(b.get_x() + b.get_width() / 2, (0 if math.isnan(h) else h) + pad, text,
                    ha="center", va="bottom", fontsize=8, color="C3" if math.isnan(h) else "black")
        ax.set_xticks(x, labels, rotation=0 if len(values) <= 10 else 45)
    ax.set_xlabel(axis_label(key))
    ax.set_ylabel(figure_label(figure))
    ax.grid(axis="y", alpha=0.3)


def _two(fig, ax, rows, ykey, xkey, figure, top) -> None:
    xs, ys = _distinct(rows, xkey), _distinct(rows, ykey)
    if (len(xs) > MAX_CATEGORIES or len(ys) > MAX_CATEGORIES) and _is_numeric(xs) and _is_numeric(ys):
        ok = [r for r in rows if not math.isnan(_value(r, figure))]
        sc = ax.scatter([r[xkey] for r in ok], [r[ykey] for r in ok],
                        c=[_value(r, figure) for r in ok], cmap="viridis_r", s=30)
        fig.colorbar(sc, ax=ax, label=figure_label(figure))
        if top is not None:
            ax.scatter([top[xkey]], [top[ykey]], s=120, facecolors="none", edgecolors="C3",
                       linewidths=2)
    else:
        xi = {_text(v): i for i, v in enumerate(xs)}
        yi = {_text(v): i for i, v in enumerate(ys)}
        grid = np.full((len(ys), len(xs)), math.nan)
        for r in rows:
            v = _value(r, figure)
            if not math.isnan(v):
                grid[yi[_text(r[ykey])], xi[_text(r[xkey])]] = v
        from matplotlib import colormaps
        im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto",
                       cmap=colormaps["viridis_r"].with_extremes(bad="0.85"))
        fig.colorbar(im, ax=ax, label=figure_label(figure))
        if grid.size <= 15 * 15:
            finite = grid[np.isfinite(grid)]
            mid = float(np.nanmean(finite)) if finite.size else 0.0
            for i in range(len(ys)):
                for j in range(len(xs)):
                    g = grid[i, j]
                    ax.text(j, i, "failed" if math.isnan(g) else f"{g:.3g}", ha="center",
                            va="center", fontsize=7,
                            color="C3" if math.isnan(g) else ("white" if g > mid else "black"))
        if top is not None:
            from matplotlib.patches import Rectangle
            j, i = xi[_text(top[xkey])], yi[_text(top[ykey])]
            ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fill=False, edgecolor="C3", lw=2))
        ax.set_xticks(range(len(xs)), [_text(v) for v in xs])
        ax.set_yticks(range(len(ys)), [_text(v) for v in ys])
    ax.set_xlabel(axis_label(xkey))
    ax.set_ylabel(axis_label(ykey))

