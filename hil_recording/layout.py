"""The session record's layout: entities, timelines, blocks and the blueprint.

A session is one rerun recording (application ``hil``, one recording id). While it runs
each process writes a raw log (:mod:`hil_recording.rawlog`) -- ``s.plant.raw``,
``s.controller.raw`` (and ``s.proxy.raw`` for the fault proxy) for the session path
``s.rrd`` -- which ``hil up`` converts (:mod:`hil_recording.convert`) and merges into
``s.rrd`` (:func:`merge_parts`). Everything about the layout lives in this module; the reader
(:mod:`hil_recording.reader`), ``hil replay``, the blueprint and docs/recording.md use
the names defined here. rerun is imported lazily: nothing here costs anything unless a
recording is open.

Timelines (every time-varying row carries all three)::

    tick       sequence  controller: the tick index k given to Firmware.tick;
                         plant: the index of the state sample (= the state frame's seq)
    sim_time   duration  controller: the t_s given to Firmware.tick; plant: plant.t_s
    wall_time  timestamp time.time() when the row was handed to the recorder

Entities (``n`` = joint count; "packed" Scalars hold several quantities, one series each,
and the reader splits them back into ``series["plant/q"]`` etc.; see the Block tables)::

    plant/state            (N, 6n + 2) Scalars: q, qd, tau, friction, current,
                           temperature, [drives enabled, brakes]                telemetry
    plant/drive_state      StateChange (on change: enabled, disabled, braked)   kept
    plant/arm/joints       Points3D, plant/arm/skeleton LineStrips3D, at arm_rate_hz
    controller/signals     (N, 8n) Scalars: counts, q, qd, q_ref, qd_ref, error,
                           tau_cmd, q_fb                                        telemetry
    controller/tick        (N, 8 + n) Scalars: t_s, frame_row, enable, sampled,
                           stale_ticks, lateness, compute, rtt, duty            kept
    controller/safety_state  StateChange (every transition)                     kept
    wire/state/sent        state frames as the plant sent them (bytes, row)     kept
    wire/state/received    state frames as the controller decoded them          kept
    wire/command/sent      command frames as the controller sent them           kept
    wire/command/received  command frames as the plant decoded them             kept
    events/<role>          TextLog + kind, json, at, row                        kept
    session/<role>/config | info | robot_urdf | end     static (end = clean close)

"telemetry" rows may be dropped when the writer falls far behind (the drop is counted and
recorded as a ``drops`` event); "kept" rows are never dropped. The control loop never
calls rerun: it packs a record into a preallocated block (a few microseconds); a writer
thread writes the blocks every ``record.flush_interval_s``; rerun's ``send_columns``
batches are made from the raw log after the session.
"""


from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

APP_ID = "hil"

# ---------------------------------------------------------------- timelines
TICK = "tick"
SIM_TIME = "sim_time"
WALL_TIME = "wall_time"

# ---------------------------------------------------------------- roles and parts
PLANT = "plant"
CONTROLLER = "controller"
PROXY = "proxy"
HIL = "hil"
ROLES = (PLANT, CONTROLLER, PROXY)


RAW_SUFFIX = ".raw"


def _stem(session_path: str | Path) -> tuple[Path, str]:
    p = Path(session_path)
    return p, (p.name[:-4] if p.name.endswith(".rrd") else p.name)


def part_path(session_path: str | Path, role: str) -> Path:
    """``s.rrd`` -> ``s.<role>.raw``: the raw log one process writes for the session
    ``s.rrd`` (:mod:`hil_recording.rawlog`)."""
    p, stem = _stem(session_path)
    return p.with_name(f"{stem}.{role}{RAW_SUFFIX}")


def rrd_part_path(session_path: str | Path, role: str) -> Path:
    """``s.rrd`` -> ``s.<role>.rrd``: a part as a rerun file (what builds before the raw log
    wrote; still read and merged)."""
    p, stem = _stem(session_path)
    return p.with_name(f"{stem}.{role}.rrd")


def existing_parts(session_path: str | Path) -> list[Path]:
    """The part files of a session that exist on disk, in ROLES order (a role's raw log,
    else its rerun part)."""
    out = []
    for role in ROLES:
        for pp in (part_path(session_path, role), rrd_part_path(session_path, role)):
            if pp.exists():
                out.append(pp)
                break
    return out


def sessions_in(directory: str | Path) -> list[Path]:
    """The session paths (``d/s.rrd``) whose raw parts lie in ``directory``."""
    found = set()
    for role in ROLES:
        for f in Path(directory).glob(f"*.{role}{RAW_SUFFIX}"):
            found.add(f.with_name(f.name[:-len(f".{role}{RAW_SUFFIX}")] + ".rrd"))
    return sorted(found)


def recording_id_for(path: str | Path) -> str:
    """A recording id derived from the session path, so that two programs started by hand
    with the same ``--record`` path land in the same session (``hil up`` sets its own)."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, "hil-session:" + str(Path(path).resolve())))


# ---------------------------------------------------------------- entities
@dataclass(frozen=True)
class Block:
    """One quantity inside a multi-series Scalars entity (one series per joint unless
    ``names`` is given). The reader returns each block as its own ``series[name]``."""

    name: str
    unit: str
    what: str
    label: str = ""
    names: tuple[str, ...] | None = None

    def width(self, n: int) -> int:
        return len(self.names) if self.names is not None else n

    def series_names(self, n: int) -> list[str]:
        if self.names is not None:
            return list(self.names)
        return [f"{self.label} {j + 1}" for j in range(n)]


def block_slices(blocks: tuple[Block, ...], n: int) -> dict[str, slice]:
    """name -> column slice of each block in its entity's (N, width) matrix."""
    out, start = {}, 0
    for b in blocks:
        out[b.name] = slice(start, start + b.width(n))
        start += b.width(n)
    return out


# The plant's telemetry: one (N, 6n + 2) Scalars entity per state sample, from PlantState
PLANT_STATE = "plant/state"
PLANT_BLOCKS = (
    Block("plant/q", "rad", "true joint angle", "q"),
    Block("plant/qd", "rad/s", "true joint velocity", "qd"),
    Block("plant/tau", "N m", "actuator torque applied (mean over the step)", "tau"),
    Block("plant/friction", "N m", "friction torque (mean over the step)", "friction"),
    Block("plant/current", "A", "amplifier current", "i"),
    Block("plant/temperature", "degC", "winding temperature", "T"),
    Block("plant/drives", "0/1", "drives enabled, brakes engaged", names=("enabled", "braked")),
)
PLANT_ATTRS = ("q_rad", "qd_rad_s", "tau_nm", "friction_nm", "current_a", "temperature_c")
PLANT_DRIVE_STATE = "plant/drive_state"
ARM_JOINTS = "plant/arm/joints"
ARM_SKELETON = "plant/arm/skeleton"

# The controller's telemetry: one (N, 8n + 3) Scalars entity per tick. The firmware
# attributes are read after each tick (duty first: it is kept, never dropped, in
# controller/duty; the rest may be decimated).
CONTROLLER_ATTRS = ("duty", "counts", "q", "qd", "q_ref", "qd_ref", "tau_cmd", "q_fb")
CONTROLLER_SIGNALS = "controller/signals"
CONTROLLER_BLOCKS = (
    Block("controller/counts", "counts", "encoder counters (32-bit, motor side)", "counts"),
    Block("controller/q", "rad", "estimated joint angle", "q"),
    Block("controller/qd", "rad/s", "estimated joint velocity", "qd"),
    Block("controller/q_ref", "rad", "reference joint angle", "q_ref"),
    Block("controller/qd_ref", "rad/s", "reference joint velocity", "qd_ref"),
    Block("controller/error", "rad", "tracking error q_ref - q", "e"),
    Block("controller/tau_cmd", "N m", "torque command (after saturation)", "tau_cmd"),
    Block("controller/q_fb", "rad", "angle fed back to the law (Smith predictor output)", "q_fb"),
)
# What the firmware was given and produced, per tick: one (N, 8 + n) Scalars entity, kept
# (never dropped). --check re-drives the firmware from it and the wire frames.
CONTROLLER_TICK = "controller/tick"
TICK_BLOCKS = (
    Block("controller/t_s", "s", "the t_s given to Firmware.tick (exact)", names=("t_s",)),
    Block("controller/frame_row", "row", "row in wire/state/received of the frame the firmware "
          "was given (after the delay lines); -1: none", names=("frame_row",)),
    Block("controller/enable", "0/1", "drives-enable flag of the tick's command", names=("enable",)),
    Block("controller/sampled", "0/1", "the tick entered the tracking metrics (drives on)",
          names=("sampled",)),
    Block("controller/stale_ticks", "count", "stale-data trips so far", names=("stale_ticks",)),
    Block("controller/lateness", "s", "release lateness (realtime; NaN in lockstep)",
          names=("lateness",)),
    Block("controller/compute", "s", "tick compute time", names=("compute",)),
    Block("controller/rtt", "s", "round trip to the plant (NaN: not measured this tick)",
          names=("rtt",)),
    Block("controller/duty", "1", "PWM duty of the tick's command", "duty"),
)
CONTROLLER_STATE = "controller/safety_state"

# wire frames, byte-exact, one entity per (frame kind, end of the link)
WIRE_STATE_SENT = "wire/state/sent"
WIRE_STATE_RECEIVED = "wire/state/received"
WIRE_COMMAND_SENT = "wire/command/sent"
WIRE_COMMAND_RECEIVED = "wire/command/received"
WIRE_ENTITIES = {
    (PLANT, "downstream"): WIRE_STATE_SENT, (PLANT, "upstream"): WIRE_COMMAND_RECEIVED,
    (CONTROLLER, "downstream"): WIRE_STATE_RECEIVED, (CONTROLLER, "upstream"): WIRE_COMMAND_SENT,
}
PACKED = {PLANT_STATE: PLANT_BLOCKS, CONTROLLER_SIGNALS: CONTROLLER_BLOCKS,
          CONTROLLER_TICK: TICK_BLOCKS}
ENTITY_ROLE = {PLANT_STATE: PLANT, PLANT_DRIVE_STATE: PLANT, ARM_JOINTS: PLANT,
               CONTROLLER_SIGNALS: CONTROLLER, CONTROLLER_TICK: CONTROLLER,
               CONTROLLER_STATE: CONTROLLER,
               **{e: role for (role, _), e in WIRE_ENTITIES.items()}}


def events_entity(role: str) -> str:
    return f"events/{role}"


def session_entity(role: str, what: str) -> str:
    """Static entities: ``session/<role>/config`` (TOML), ``info``, ``robot_urdf``, ``end``."""
    return f"session/{role}/{what}"


# event kinds whose rows ``hil replay --check`` re-applies (``at`` = before tick row #at)
REPLAYED_EVENTS = ("admin", "link")

# ---------------------------------------------------------------- blueprint


def blueprint(n: int) -> Any:
    """The default viewer layout: per-joint q vs q_ref and torques, the arm in 3D, the
    safety-state timeline, signals, timing and the event log. One place for it (the parts
    and the merged file carry it). Series inside the packed entities are picked with
    ``SeriesLines(visible_series=...)`` overrides per view."""
    import rerun as rr
    import rerun.blueprint as rrb

    plant = block_slices(PLANT_BLOCKS, n)
    ctrl = block_slices(CONTROLLER_BLOCKS, n)
    tick = block_slices(TICK_BLOCKS, n)
    widths = {e: sum(b.width(n) for b in blocks) for e, blocks in PACKED.items()}

    def show(entity: str, columns: list[int]) -> Any:
        return rr.SeriesLines(visible_series=[i in columns for i in range(widths[entity])])

    def view(name: str, picks: dict[str, list[int]]) -> Any:
        return rrb.TimeSeriesView(name=name, origin="/", contents=list(picks),
                                  overrides={e: show(e, c) for e, c in picks.items()})

    def col(sl: slice, j: int) -> int:
        return sl.start + j

    def cols(sl: slice) -> list[int]:
        return list(range(sl.start, sl.stop))

    tracking = rrb.Grid(*[view(f"joint {j + 1}: q vs q_ref", {
        CONTROLLER_SIGNALS: [col(ctrl["controller/q_ref"], j), col(ctrl["controller/q"], j)],
        PLANT_STATE: [col(plant["plant/q"], j)]}) for j in range(n)], name="q vs q_ref")
    torques = rrb.Grid(*[view(f"joint {j + 1}: torque [N m]", {
        CONTROLLER_SIGNALS: [col(ctrl["controller/tau_cmd"], j)],
        PLANT_STATE: [col(plant["plant/tau"], j), col(plant["plant/friction"], j)]})
        for j in range(n)], name="torques")
    signals = rrb.Grid(
        view("duty", {CONTROLLER_TICK: cols(tick["controller/duty"])}),
        view("tracking error [rad]", {CONTROLLER_SIGNALS: cols(ctrl["controller/error"])}),
        view("velocity [rad/s]", {PLANT_STATE: cols(plant["plant/qd"]),
                                  CONTROLLER_SIGNALS: cols(ctrl["controller/qd"])}),
        view("current [A]", {PLANT_STATE: cols(plant["plant/current"])}),
        view("temperature [degC]", {PLANT_STATE: cols(plant["plant/temperature"])}),
        view("timing [s]", {CONTROLLER_TICK: [tick["controller/lateness"].start,
                                              tick["controller/compute"].start,
                                              tick["controller/rtt"].start]}),
        name="signals")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Tabs(tracking, torques, signals),
            rrb.Vertical(
                rrb.Spatial3DView(name="arm", origin="plant/arm"),
                rrb.StateTimelineView(name="states", contents=[CONTROLLER_STATE,
                                                               PLANT_DRIVE_STATE]),
                rrb.TextLogView(name="events", origin="events"),
                row_shares=[3, 1, 2]),
            column_shares=[3, 2]),
        collapse_panels=True)
