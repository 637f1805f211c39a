"""Assembling the effective configuration of a run: file + scenario + command-line flags.

``hil up`` writes the effective config to one TOML file that both programs read, so that the
plant and the controller can never disagree about n, period, wire or mode.
"""

from __future__ import annotations

import copy
import tomllib
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hil_config.schema as C
from hil.errors import UserError

SCENARIO_DIR = Path(__file__).parent


def scenario_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


@dataclass
class Variant:
    name: str
    overrides: dict[str, Any] = field(default_factory=dict)


def _read_toml(path: Path, what: str) -> dict:
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{what} {str(path)!r} does not exist") from None
    except OSError as exc:
        raise UserError(f"cannot read {what} {str(path)!r}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{what} {str(path)!r} is not valid TOML: {exc}") from None


def load_scenario(spec: str | None) -> tuple[dict, list[Variant]]:
    """A scenario name (built in) or a TOML file: (config overlay, variants)."""
    if spec is None:
        return {}, []
    path = Path(spec)
    if not (path.suffix == ".toml" or path.exists()):
        path = SCENARIO_DIR / f"{spec}.toml"
        if not path.exists():
            raise UserError(f"unknown scenario {spec!r}; built-in scenarios: "
                            f"{', '.join(scenario_names())}, or give a path to a .toml file")
    data = _read_toml(path, "scenario file")
    variants = []
    for i, v in enumerate(data.pop("variant", [])):
        if not isinstance(v, dict) or not isinstance(v.get("set", {}), dict):
            raise UserError(f"scenario {spec!r}: [[variant]] {i + 1} must be a table with a name "
                            "and a set = {{key = value}} table")
        variants.append(Variant(str(v.get("name", f"variant {i + 1}")), dict(v.get("set", {}))))
    return data, variants


def deep_merge(base: dict, overlay: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in overlay.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def robot_joint_defaults(cfg: C.Config) -> dict[str, list[float]]:
    """The robot description's value of every per-joint key left unset (None) in a config."""
    import numpy as np

    from controller_target.gains import default_gains
    from robot_model import RobotModel

    try:
        model = RobotModel.from_config(type(cfg.robot)(model=cfg.robot.model))
    except ValueError as exc:
        raise UserError(f"robot.model = {cfg.robot.model!r}: {exc}") from None
    d = model.drive
    kp, kd = default_gains(model)
    g = np.abs(np.asarray(d.gear_ratio, dtype=float))
    vec = lambda a: [float(x) for x in np.asarray(a, dtype=float)]  # noqa: E731
    return {
        "controller.kp": vec(kp), "controller.kd": vec(kd),
        "controller.encoder.lines": vec(d.encoder_lines),
        "controller.safety.torque_assert_nm": vec(d.peak_torque_nm),
        "controller.nominal.link_mass_scale": [1.0] * model.n,
        "plant.actuator.peak_torque_nm": vec(d.peak_torque_nm),
        "plant.actuator.torque_constant_nm_a": vec(d.torque_constant_nm_a),
        "plant.actuator.current_limit_a": vec(np.asarray(d.peak_torque_nm) / (g * np.asarray(d.torque_constant_nm_a))),
        "plant.thermal.resistance_ohm": vec(d.winding_resistance_ohm),
        "plant.thermal.thermal_resistance_k_w": vec(d.thermal_resistance_k_w),
        "plant.thermal.time_constant_s": vec(d.thermal_time_constant_s),
        "robot.link_mass_add_kg": [0.0] * model.n,
    }


def effective_config(config_file: str | None, scenario: str | None,
                     overrides: dict[str, Any]) -> tuple[C.Config, list[Variant]]:
    """Defaults <- --config file <- scenario <- flags; validated."""
    base = C.load(config_file)
    overlay, variants = load_scenario(scenario)
    try:
        cfg = C.from_dict(deep_merge(C.to_dict(base), overlay)) if overlay else base
    except C.ConfigError as exc:
        raise UserError(f"scenario {scenario!r}: {exc}") from None
    defaults = robot_joint_defaults(cfg) if overrides or variants else None
    n = len(next(iter(defaults.values()))) if defaults else None
    if overrides:
        cfg = C.with_overrides(cfg, overrides, n, defaults)
    for v in variants:  # validate the variants now, not after the first run
        C.with_overrides(cfg, v.overrides, n, defaults)
    return cfg, variants


def apply_variant(cfg: C.Config, variant: Variant) -> C.Config:
    defaults = robot_joint_defaults(cfg)
    return C.with_overrides(cfg, variant.overrides, len(defaults["controller.kp"]), defaults)


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``--set controller.kp[2]=120`` -> {"controller.kp[2]": 120}."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {item!r}: expected KEY=VALUE, e.g. --set controller.kp[2]=120")
        out[key.strip()] = C.parse_value(value.strip())
    return out


def write_config(cfg: C.Config, path: Path) -> Path:
    path.write_text(C.dumps(cfg), encoding="utf-8")
    return path


# ---------------------------------------------------------------- recording (hil up --record)
def variant_record_path(path: str, index: int) -> str:
    """``s.rrd`` -> ``s.variant1.rrd``: one recording per variant of a scenario."""
    p = Path(path)
    stem = p.name[:-4] if p.name.endswith(".rrd") else p.name
    return str(p.with_name(f"{stem}.variant{index}.rrd"))


def with_recording(cfg: C.Config, path: str | None = None) -> C.Config:
    """One run's record settings: a fresh recording id shared by both programs and an
    absolute recording path (each program writes its part next to it)."""
    rc = cfg.record
    if not rc.path and rc.viewer == "none":
        return cfg
    overrides: dict[str, Any] = {"record.recording_id": str(uuid.uuid4())}
    if path or rc.path:
        overrides["record.path"] = str(Path(path or rc.path).resolve())
    return C.with_overrides(cfg, overrides)
