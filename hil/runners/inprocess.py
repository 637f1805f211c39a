"""Plant core + firmware core in one process, lockstep, no sockets (sweeps, bench, replay).

The controller runs the same loop body as the controller program
(``controller_target/loop.py``, ``Executive.run_lockstep``: lockstep pacing, the lockstep
driver's delay lines) over an in-memory transport (:class:`MemoryLockstepLink`) whose peer
is the plant endpoint, stepped when a command is sent. Frames still go through the wire
codec (encode, then decode), so every value is rounded to float32 exactly as on TCP: a run
here gives the same command frames as ``hil up --mode lockstep`` with the same config.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from controller_target.executive import Executive
from controller_target.firmware import Firmware
from controller_target.driver import command_frame
from controller_target.program import nominal_model
from plant_server.core import Plant, PlantParams
from plant_server.endpoint import PlantEndpoint
from protocol import Decoder, FrameKind, Wire, encode
from hil_config.schema import Config
from robot_model import RobotModel


def build_models(cfg: Config) -> tuple[RobotModel, RobotModel]:
    """(true model for the plant, nominal model for the firmware)."""
    return RobotModel.from_config(cfg.robot), nominal_model(cfg)


@dataclass
class Cores:
    """The two cores of one in-process run: the plant and its endpoint, the firmware (what
    the runners wire to the loop body; "session" is kept for a recording)."""

    cfg: Config
    plant: Plant
    endpoint: PlantEndpoint
    firmware: Firmware


def make_cores(cfg: Config) -> Cores:
    true, nominal = build_models(cfg)
    plant = Plant(true, PlantParams.from_config(cfg, true))
    plant.reset(true.pose(cfg.scenario.q0), seed=cfg.plant.seed)
    fw = Firmware(cfg, nominal, keep_history=True)  # a bounded in-process run: keep the series
    return Cores(cfg, plant, PlantEndpoint(cfg, plant), fw)


class MemoryLockstepLink:
    """The controller's transport in process, lockstep: ``send_command`` encodes the
    command; the plant endpoint steps with it when the controller asks for the next state
    (``recv_state``, or :meth:`flush` after the last tick), i.e. after the controller has
    recorded its tick, as over TCP; both directions go through the codec. The plant
    recorder (``prec``) and ``on_step(k, frame, command)`` see each step as ``hil up``
    would record it; ``on_wire`` is the controller recorder's hook, as on
    :class:`~controller_target.link.PlantLink`."""

    address = "in-process"
    link_up_cause = "in-process link"
    states_duplicated = states_missing = send_stalls = 0

    def __init__(self, cfg: Config, s: Cores, *, prec=None, on_step=None) -> None:
        self.s = s
        self.wire = Wire.parse(cfg.link.wire)
        n = s.plant.n
        self.dec_state = Decoder(FrameKind.STATE, n, cfg.link.wire)
        self.dec_cmd = Decoder(FrameKind.COMMAND, n, cfg.link.wire)
        self.prec = prec
        self.on_step = on_step
        self.on_wire = None
        self.connected = False
        self.connects = 0
        self._seq = 0
        self._state = s.endpoint.state_frame(s.plant.state)   # the plant's frame to send next
        self._given = None                                    # the one the controller got
        self._sent: tuple | None = None                       # (k, bytes) not stepped yet
        self._command: tuple | None = None                    # stepped, not recorded yet

    def connect(self, timeout_s: float, backoff_s: float = 0.0, backoff_max_s: float = 0.0,
                should_stop=None) -> None:
        self.connected = True
        self.connects += 1

    def close(self, graceful: bool = False) -> None:
        self.connected = False

    def recv_state(self, timeout_s: float):
        self.flush()
        state = self._state
        data = encode(state, self.wire)
        prec = self.prec
        if prec is not None:
            prec.wire_frame("downstream", state, state.sim_time_s, data, state.seq)
            prec.plant_state(state.seq, self.s.plant.state)
            self.record_command()
        self.dec_state.feed(data)
        self._given = frame = self.dec_state.next_frame()
        if self.on_wire is not None:
            self.on_wire("downstream", frame)
        return frame

    def send_command(self, duty, *, ack: int = 0, sim_time_s: float = 0.0, enable: bool = True):
        cmd = command_frame(self._seq, duty, ack=ack, sim_time_s=sim_time_s, enable=enable)
        data = encode(cmd, self.wire)
        if self.on_wire is not None:
            self.on_wire("upstream", cmd, data)
        self._sent = (self._seq, data)
        self._seq += 1
        return cmd

    def record_command(self) -> None:
        """The plant's record of the command it stepped last (made after the state frame
        that answers it, as ``PlantLoop._lockstep_command`` makes it)."""
        if self._command is not None:
            frame, t_s, tick, wall = self._command
            self._command = None
            self.prec.wire_frame("upstream", frame, t_s, tick=tick, wall_s=wall)

    def flush(self) -> None:
        """The plant takes the command sent last (if any) and steps one period."""
        if self._sent is None:
            return
        k, data = self._sent
        self._sent = None
        self.dec_cmd.feed(data)
        received = self.dec_cmd.next_frame()
        s = self.s
        if self.prec is not None:   # recorded after the state it earns, as the plant does
            self._command = (received, s.plant.t_s, s.endpoint.seq - 1, time.time())
        if self.on_step is not None:
            self.on_step(k, self._given, received)
        self._state, _ = s.endpoint.lockstep(received)


def run_lockstep(cfg: Config, duration_s: float | None = None, *, on_step=None,
                 max_steps: int | None = None, recorders: tuple = (None, None)) -> Cores:
    """Run a whole session; ``duration_s`` None = cfg (0 = until the scenario is done).

    ``recorders`` = (PlantRecorder or None, ControllerRecorder or None) record the session
    through the same hooks as the two programs (the caller closes them).
    """
    s = make_cores(cfg)
    duration = cfg.scenario.duration_s if duration_s is None else duration_s
    prec, crec = recorders
    link = MemoryLockstepLink(cfg, s, prec=prec, on_step=on_step)
    if crec is not None:
        crec.attach(s.firmware)
        link.on_wire = crec.wire_frame
    loop = Executive(cfg, s.firmware, link, recorder=crec, timing=False, max_ticks=max_steps)
    loop.run_lockstep(duration)
    link.flush()   # the plant applies the last command
    if prec is not None:
        link.record_command()
    s.loop = loop  # type: ignore[attr-defined]
    return s
