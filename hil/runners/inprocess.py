"""Plant core + firmware core in one process, lockstep, no sockets (sweeps, bench, replay).

Frames still go through the wire codec (encode, then decode), so every value is rounded to
float32 exactly as on TCP: a run here gives the same command frames as ``hil up --mode
lockstep`` with the same config.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller_target.executive import FirmwareTap
from controller_target.firmware import Firmware
from controller_target.lockstep import LockstepController
from controller_target.program import nominal_model
from plant_server.core import Plant, PlantParams
from plant_server.endpoint import PlantEndpoint
from protocol import Decoder, FrameKind, encode
from hil_config.schema import Config
from robot_model import RobotModel


def build_models(cfg: Config) -> tuple[RobotModel, RobotModel]:
    """(true model for the plant, nominal model for the firmware)."""
    return RobotModel.from_config(cfg.robot), nominal_model(cfg)


@dataclass
class Session:
    cfg: Config
    plant: Plant
    endpoint: PlantEndpoint
    firmware: Firmware
    controller: LockstepController


def make_session(cfg: Config) -> Session:
    true, nominal = build_models(cfg)
    plant = Plant(true, PlantParams.from_config(cfg, true))
    plant.reset(true.pose(cfg.scenario.q0), seed=cfg.plant.seed)
    fw = Firmware(cfg, nominal, keep_history=True)  # a bounded in-process run: keep the series
    return Session(cfg, plant, PlantEndpoint(cfg, plant), fw, LockstepController(cfg, fw))


def run_lockstep(cfg: Config, duration_s: float | None = None, *, on_step=None,
                 max_steps: int | None = None, recorders: tuple = (None, None)) -> Session:
    """Run a whole session; ``duration_s`` None = cfg (0 = until the scenario is done).

    ``recorders`` = (PlantRecorder or None, ControllerRecorder or None) record the session
    through the same hooks as the two programs (the caller closes them).
    """
    s = make_session(cfg)
    wire = cfg.link.wire
    n = s.plant.n
    dec_state = Decoder(FrameKind.STATE, n, wire)
    dec_cmd = Decoder(FrameKind.COMMAND, n, wire)
    duration = cfg.scenario.duration_s if duration_s is None else duration_s
    T = cfg.controller.period_s
    state_frame = s.endpoint.state_frame(s.plant.state)
    prec, crec = recorders
    if crec is not None:
        crec.attach(s.firmware)
        tap = FirmwareTap(s.firmware)
        s.controller = LockstepController(cfg, tap)
        crec.link_event("link_up", "in-process link")
    s.firmware.link_event("link_up", "in-process link")
    k = 0
    nan = math.nan
    while True:
        data = encode(state_frame, wire)
        if prec is not None:
            prec.wire_frame("downstream", state_frame, state_frame.sim_time_s, data,
                            state_frame.seq)
            prec.plant_state(state_frame.seq, s.plant.state)
        dec_state.feed(data)
        frame = dec_state.next_frame()
        if crec is not None:
            crec.wire_frame("downstream", frame)
        cmd = s.controller.step(k, frame)
        data = encode(cmd, wire)
        if crec is not None:
            crec.wire_frame("upstream", cmd, data)
            crec.tick(k, tap.t_s, tap.frame, tap.out, s.firmware, nan, nan, nan)
        dec_cmd.feed(data)
        received = dec_cmd.next_frame()
        if prec is not None:
            prec.wire_frame("upstream", received, s.plant.t_s, tick=s.endpoint.seq - 1)
        if on_step is not None:
            on_step(k, frame, received)
        state_frame, _ = s.endpoint.lockstep(received)
        k += 1
        t = k * T
        if duration > 0 and t >= duration - 1e-12:
            break
        if duration <= 0 and s.firmware.scenario_done():
            break
        if max_steps is not None and k >= max_steps:
            break
    return s
