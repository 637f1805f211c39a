"""What a sweep runs: a spec (TOML file or ``--grid`` flags) expanded into numbered runs.

A run is a set of config overrides (``{"controller.kp[1]": 80, "link.delay_ms": 10}``)
applied to one base config and scenario. Three ways to say which runs (docs/sweeps.md):

* ``[grid]``: the cartesian product of each key's values, the first key outermost;
* ``[[run]]``: an explicit list, one table of overrides per run;
* ``[random]``: ``samples`` draws of each key from a distribution (``uniform``,
  ``loguniform``, ``integers``, ``choice``) with a seeded generator: same seed, same runs.

Runs are numbered 1.. in expansion order; the number is the run's identity in the results
table (``--resume`` matches on it). Keys are checked against the config schema here (a typo
stops the sweep before anything runs); values are checked per run, so one bad value fails
one run, not the sweep.
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import hil_config.schema as C
from hil.errors import UserError

SPEC_DIR = Path(__file__).with_name("specs")
VARIANT = "variant"  # the axis a scenario's [[variant]]s add; not a config key
KINDS = ("grid", "list", "random")
DISTRIBUTIONS = ("uniform", "loguniform", "integers", "choice")
RANGE_KEYS = frozenset({"start", "stop", "step", "num"})
_JOINT_KEY = re.compile(r"^(.+?)\[(\d+)\]$")


@dataclass(frozen=True)
class Run:
    """One point of the sweep: its number and the values of the swept keys."""

    run_id: int
    values: dict[str, Any]


@dataclass
class Base:
    """The config every run starts from (before its own overrides)."""

    config: str | None = None
    scenario: str | None = None
    duration_s: float | None = None
    set: dict[str, Any] = field(default_factory=dict)


@dataclass
class Spec:
    name: str
    kind: str                        # "grid" | "list" | "random"
    axes: list[str]                  # swept keys, in column order
    runs: list[Run]
    base: Base
    seed: int | None = None          # random: the generator's seed
    dask: str | None = None          # [dask] scheduler address
    metric: str | None = None        # default figure for --plot / --best
    run_timeout_s: float | None = None
    source: str = "--grid"
    grid: dict[str, list[Any]] | None = None  # grid: each axis's values




def spec_names() -> list[str]:
    return sorted(p.stem for p in SPEC_DIR.glob("*.toml"))


def find_spec(spec: str) -> Path:
    """A built-in spec name (``seed-kp``) or a path to a TOML file."""
    path = Path(spec)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise UserError(f"sweep spec {spec!r} does not exist; give a TOML file or a built-in "
                            f"spec ({', '.join(spec_names())})")
        return path
    path = SPEC_DIR / f"{spec}.toml"
    if not path.exists():
        raise UserError(f"unknown sweep spec {spec!r}; built-in specs: {', '.join(spec_names())}, "
                        "or give a path to a .toml file")
    return path


# ---------------------------------------------------------------- values
def _flatten(table: dict, prefix: str, is_leaf) -> dict[str, Any]:
    """``{"controller": {"kp": [..]}}`` -> ``{"controller.kp": [..]}`` (dotted TOML keys)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        key = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict) and not is_leaf(v):
            out.update(_flatten(v, key, is_leaf))
        else:
            out[key] = v
    return out


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"{where}: expected a finite number, got {v!r}")
    return v


def expand_range(where: str, r: dict) -> list[Any]:
    """``{start, stop, step}`` (stop included when it lands on a step) or ``{start, stop, num}``."""
    unknown = set(r) - RANGE_KEYS
    if unknown or "start" not in r or "stop" not in r or ("step" in r) == ("num" in r):
        raise UserError(f"{where} = {r!r}: expected a list of values, {{start, stop, step}} or "
                        "{start, stop, num}")
    a, b = _number(where, r["start"]), _number(where, r["stop"])
    if "num" in r:
        num = r["num"]
        if isinstance(num, bool) or not isinstance(num, int) or num < 1:
            raise UserError(f"{where}: num = {num!r}: expected an integer >= 1")
        vals = np.linspace(a, b, num)
        return [float(x) for x in vals]
    step = _number(where, r["step"])
    if step == 0 or (b - a) / step < 0:
        raise UserError(f"{where}: step = {step!r} does not lead from {a!r} to {b!r}")
    count = int(math.floor((b - a) / step + 1e-9)) + 1
    if count > 100_000:
        raise UserError(f"{where}: {count} values; that many is surely a mistake")
    ints = all(isinstance(x, int) for x in (a, b, step))
    return [a + i * step if ints else round(a + i * step, 12) for i in range(count)]


def _axis_values(where: str, v: Any) -> list[Any]:
    if isinstance(v, dict):
        values = expand_range(where, v)
    elif isinstance(v, list):
        values = v
    else:
        values = [v]
    if not values:
        raise UserError(f"{where}: no values")
    return values


def parse_grid_item(item: str) -> tuple[str, list[Any]]:
    """``controller.kp[2]=80,100,120`` or ``KEY=start:stop:step`` -> (key, values)."""
    key, sep, text = item.partition("=")
    key, text = key.strip(), text.strip()
    if not sep or not key or not text:
        raise UserError(f"--grid {item!r}: expected KEY=V1,V2,... or KEY=START:STOP:STEP, e.g. "
                        "--grid controller.kp[2]=80,100,120")
    parts = text.split(":")
    if len(parts) == 3 and not text.startswith("["):
        nums = [C.parse_value(p.strip()) for p in parts]
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in nums):
            return key, expand_range(f"--grid {key}", dict(zip(("start", "stop", "step"), nums)))
    as_array = C.parse_value(f"[{text}]")
    if isinstance(as_array, list):
        values = as_array
    else:  # bare words, e.g. plant.friction=none,lugre
        values = [C.parse_value(p.strip()) for p in text.split(",")]
    if not values or any(v == "" for v in values):
        raise UserError(f"--grid {item!r}: an empty value; expected KEY=V1,V2,...")
    return key, values


# ---------------------------------------------------------------- keys
def check_key(key: str, n_joints: int, where: str) -> None:
    """The key names a config key (``section.key`` or ``section.key[joint]``, 1-based)."""
    if key == VARIANT:
        raise UserError(f"{where}: '{VARIANT}' is not a config key; a scenario's [[variant]]s "
                        "become this axis by themselves")
    m = _JOINT_KEY.match(key)
    name, index = (m.group(1), int(m.group(2))) if m else (key, None)
    schema = {k: meta for k, meta, _ in C.iter_keys()}
    if name not in schema:
        close = difflib.get_close_matches(name, list(schema), n=1, cutoff=0.6)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise UserError(f"{where}: unknown config key '{name}'{hint} (hil config --markdown "
                        "lists every key)")
    if index is not None:
        if schema[name]["kind"] != "joints":
            raise UserError(f"{where}: [{index}] selects a joint, but {name} is not a per-joint key")
        if not 1 <= index <= n_joints:
            raise UserError(f"{where}: joint {index} is out of range 1..{n_joints}")


def unit_of(key: str) -> str:
    """The unit of a config key (for axis labels), '' if none or not a config key."""
    m = _JOINT_KEY.match(key)
    name = m.group(1) if m else key
    for k, meta, _ in C.iter_keys():
        if k == name:
            return meta.get("unit") or ""
    return ""


# ---------------------------------------------------------------- runs
def grid_runs(axes: dict[str, list[Any]]) -> list[Run]:
    keys = list(axes)
    return [Run(i + 1, dict(zip(keys, combo)))
            for i, combo in enumerate(itertools.product(*(axes[k] for k in keys)))]


def _is_distribution(v: Any) -> bool:
    return isinstance(v, dict) and len(v) == 1 and next(iter(v)) in DISTRIBUTIONS


def random_runs(params: dict[str, dict], samples: int, seed: int) -> list[Run]:
    """``samples`` runs; each key drawn in spec order from one ``numpy`` generator."""
    rng = np.random.default_rng(seed)
    runs = []
    for i in range(samples):
        values = {}
        for key, dist in params.items():
            (kind, arg), = dist.items()
            if kind == "choice":
                values[key] = arg[int(rng.integers(len(arg)))]
            elif kind == "integers":
                values[key] = int(rng.integers(arg[0], arg[1], endpoint=True))
            elif kind == "uniform":
                values[key] = float(rng.uniform(arg[0], arg[1]))
            else:  # loguniform
                values[key] = float(math.exp(rng.uniform(math.log(arg[0]), math.log(arg[1]))))
        runs.append(Run(i + 1, values))
    return runs


def _check_distribution(key: str, dist: Any) -> None:
    if not _is_distribution(dist):
        raise UserError(f"[random] {key} = {dist!r}: expected one of "
                        + ", ".join(f"{{ {d} = ... }}" for d in DISTRIBUTIONS))
    (kind, arg), = dist.items()
    where = f"[random] {key}: {kind}"
    if kind == "choice":
        if not isinstance(arg, list) or not arg:
            raise UserError(f"{where} = {arg!r}: expected a non-empty list of values")
        return
    if not isinstance(arg, list) or len(arg) != 2:
        raise UserError(f"{where} = {arg!r}: expected [low, high]")
    lo, hi = (_number(where, x) for x in arg)
    if kind == "integers" and not all(isinstance(x, int) for x in arg):
        raise UserError(f"{where} = {arg!r}: expected two integers [low, high] (both included)")
    if not lo <= hi:
        raise UserError(f"{where} = {arg!r}: low must not exceed high")
    if kind == "loguniform" and lo <= 0:
        raise UserError(f"{where} = {arg!r}: expected 0 < low <= high")


# ---------------------------------------------------------------- spec files
def _table(data: dict, name: str, where: str) -> dict:
    v = data.get(name, {})
    if not isinstance(v, dict):
        raise UserError(f"{where}: [{name}] must be a table")
    return v


def _int(where: str, v: Any, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
        raise UserError(f"{where} = {v!r}: expected an integer >= {minimum}")
    return v


def _resolve_path(value: Any, spec_dir: Path, where: str, *, named: bool) -> str:
    """A path in a spec is relative to the spec's folder; ``named`` allows a built-in name."""
    if not isinstance(value, str) or not value:
        raise UserError(f"{where} = {value!r}: expected a file name" + (" or a built-in name" if named else ""))
    p = Path(value)
    if named and p.suffix != ".toml" and not (spec_dir / p).exists():
        return value
    return str(p if p.is_absolute() else spec_dir / p)


def load_spec(path: Path, *, seed: int | None = None, samples: int | None = None) -> Spec:
    """Read and expand a spec file (``seed`` / ``samples`` override its [random] values)."""
    where = f"sweep spec {str(path)!r}"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"cannot read {where}: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{where} is not valid TOML: {exc}") from None
    known = {"sweep", "set", "grid", "run", "random", "dask"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise UserError(f"{where}: unknown section(s) {', '.join(unknown)}; expected "
                        + ", ".join(f"[{k}]" for k in sorted(known)))
    head = _table(data, "sweep", where)
    head_keys = {"name", "config", "scenario", "duration_s", "metric", "run_timeout_s"}
    if set(head) - head_keys:
        raise UserError(f"{where}: unknown key(s) in [sweep]: {', '.join(sorted(set(head) - head_keys))}; "
                        f"expected {', '.join(sorted(head_keys))}")
    spec_dir = path.resolve().parent
    base = Base(
        config=_resolve_path(head["config"], spec_dir, f"{where}: config", named=False)
        if "config" in head else None,
        scenario=_resolve_path(head["scenario"], spec_dir, f"{where}: scenario", named=True)
        if "scenario" in head else None,
        duration_s=_number(f"{where}: duration_s", head["duration_s"]) if "duration_s" in head else None,
        set=_flatten(_table(data, "set", where), "", lambda v: False))
    kinds = [k for k, sec in (("grid", "grid"), ("list", "run"), ("random", "random")) if sec in data]
    if len(kinds) != 1:
        raise UserError(f"{where}: needs exactly one of [grid], [[run]] or [random], found "
                        f"{', '.join(kinds) if kinds else 'none'}")
    kind = kinds[0]
    spec_seed = None
    axes = None
    if kind == "grid":
        axes = {k: _axis_values(f"[grid] {k}", v)
                for k, v in _flatten(_table(data, "grid", where), "",
                                     lambda v: set(v) <= RANGE_KEYS).items()}
        runs = grid_runs(axes)
        axis_names = list(axes)
    elif kind == "list":
        items = data["run"]
        if not isinstance(items, list) or not all(isinstance(r, dict) for r in items):
            raise UserError(f"{where}: [[run]] must be an array of tables of overrides")
        flat = [_flatten(r, "", lambda v: False) for r in items]
        axis_names = list(dict.fromkeys(k for r in flat for k in r))
        for i, r in enumerate(flat):
            missing = [k for k in axis_names if k not in r]
            if missing:
                raise UserError(f"{where}: [[run]] {i + 1} does not set {', '.join(missing)}; every "
                                "run sets the same keys (put common values in [set])")
        runs = [Run(i + 1, r) for i, r in enumerate(flat)]
    else:
        table = dict(_table(data, "random", where))
        n = samples if samples is not None else _int(f"{where}: [random] samples",
                                                      table.pop("samples", None), 1)
        table.pop("samples", None)
        spec_seed = seed if seed is not None else _int(f"{where}: [random] seed",
                                                       table.pop("seed", 0), 0)
        table.pop("seed", None)
        params = _flatten(table, "", _is_distribution)
        if not params:
            raise UserError(f"{where}: [random] has no keys to draw")
        for k, d in params.items():
            _check_distribution(k, d)
        runs = random_runs(params, n, spec_seed)
        axis_names = list(params)
    dask = _table(data, "dask", where)
    if set(dask) - {"scheduler"} or not isinstance(dask.get("scheduler", ""), str):
        raise UserError(f"{where}: [dask] takes one key, scheduler = \"tcp://HOST:8786\" "
                        "(or \"local\")")
    timeout = head.get("run_timeout_s")
    return Spec(name=str(head.get("name", path.stem)), kind=kind, axes=axis_names, runs=runs,
                base=base, seed=spec_seed, grid=axes, dask=dask.get("scheduler"),
                metric=head.get("metric"),
                run_timeout_s=_number(f"{where}: run_timeout_s", timeout) if timeout is not None else None,
                source=str(path))


def inline_spec(grid: list[str]) -> Spec:
    """A grid spec from ``--grid`` flags alone."""
    return add_grid(Spec(name="sweep", kind="grid", axes=[], runs=[], base=Base(), grid={}), grid)


def add_grid(spec: Spec, grid: list[str]) -> Spec:
    """Cross a spec's runs with ``--grid`` axes (innermost); on a grid spec a ``--grid`` key
    already swept replaces that axis."""
    if not grid:
        return spec
    extra: dict[str, list[Any]] = {}
    for item in grid:
        key, values = parse_grid_item(item)
        if key in extra:
            raise UserError(f"--grid {key} is given twice; list all its values in one --grid")
        extra[key] = values
    if spec.kind == "grid":
        axes = {**(spec.grid or {}), **extra}
        spec.grid, spec.runs, spec.axes = axes, grid_runs(axes), list(axes)
        return spec
    clash = [k for k in extra if k in spec.axes]
    if clash:
        raise UserError(f"--grid {clash[0]}: the spec already sweeps it ([{'run' if spec.kind == 'list' else spec.kind}])")
    inner = grid_runs(extra)
    spec.runs = [Run(i + 1, {**a.values, **b.values})
                 for i, (a, b) in enumerate(itertools.product(spec.runs, inner))]
    spec.axes = spec.axes + list(extra)
    return spec


def add_variants(spec: Spec, variants: list) -> Spec:
    """Cross the runs with a scenario's [[variant]]s (outermost axis ``variant``)."""
    if not variants:
        return spec
    names = [v.name for v in variants]
    if len(set(names)) != len(names):
        raise UserError(f"the scenario's [[variant]] names repeat ({', '.join(names)}); a sweep "
                        "tells the variants apart by name")
    spec.runs = [Run(i + 1, {VARIANT: v.name, **r.values})
                 for i, (v, r) in enumerate(itertools.product(variants, spec.runs))]
    spec.axes = [VARIANT] + spec.axes
    return spec


def check_spec(spec: Spec, n_joints: int) -> None:
    """Every swept and fixed key exists; nothing is both swept and fixed; there is a run."""
    for key in spec.axes:
        if key != VARIANT:
            check_key(key, n_joints, f"swept key {key!r}")
    for key in spec.base.set:
        check_key(key, n_joints, f"fixed key {key!r}")
        if key in spec.axes:
            raise UserError(f"{key} is both swept and fixed (--set / [set]); drop one of them")
    if not spec.runs or not spec.axes:
        raise UserError("the sweep has nothing to vary; give --grid KEY=V1,V2,... or a spec with "
                        "[grid], [[run]] or [random]")
