"""``hil replay --serve``: a recorded plant, served through plant_server's own shell.

:class:`RecordedPlant` is a plant source that plays the recorded state frames: each step
(a control period in lockstep, a state-frame period in realtime) gives the next one.
:class:`~plant_server.server.PlantServer` serves it as it serves the simulated plant, so
everything a controller meets there applies here too: one controller at a time (a second
one is refused, unless ``plant.takeover``), the hello exchange and its timeout on the
framed wire, the lockstep step timeout, the realtime idle timeout, the drive watchdog, the
standstill brake and every command rule of the endpoint. The positions and torques are the
recorded ones; sequence numbers, acks and the drives flag are this session's. In realtime
the recording starts playing when the first controller's stream starts and plays at
``speed`` times the recorded rate. When it has played to its end the server stops in order
(exit 0).
"""

from __future__ import annotations

import asyncio
import logging
from types import SimpleNamespace

import numpy as np

import hil_recording as REC
from hil_config.schema import Config
from hil_recording.reader import SessionRecording
from hil_timing.clock import RealClock
from plant_server.core import PlantEnded, PlantState
from plant_server.server import PlantServer
from protocol import Decoder, FrameKind, Mode

from hil.errors import UserError

log = logging.getLogger("plant")


class RecordedPlant:
    """What PlantServer and PlantEndpoint use of a Plant, played from recorded state frames.

    ``t_s`` is this session's simulated time (the drive and timeout rules run on it); each
    state reports the recorded simulated time of its frame."""

    def __init__(self, frames: list[bytes], sim_times_s, n: int, wire: str,
                 frame_rate_hz: float) -> None:
        if not frames:
            raise ValueError("no state frames to play")
        self.n = n
        self.frames = frames
        self.sim_times_s = np.asarray(sim_times_s, dtype=np.float64)
        # one recorded frame per physics step: the server then sends one per step
        self.p = SimpleNamespace(physics_rate_hz=frame_rate_hz)
        self.decoder = Decoder(FrameKind.STATE, n, wire)
        self.t_s = 0.0
        self.drives_enabled = False
        self.playing = True      # lockstep: every step is a command answered
        self.index = 0
        self._hold = False       # the next step gives the current frame again (see play)
        self._zero = np.zeros(n)
        self._state = self._at(0)

    @property
    def state(self) -> PlantState:
        return self._state

    @property
    def played(self) -> int:
        """Recorded frames handed out so far (the first one included)."""
        return self.index + 1

    def hold(self) -> None:
        """Realtime: hold the first frame (the physics thread steps from the start) ..."""
        self.playing = False

    def play(self) -> None:
        """... until a controller's stream starts; its first step gives the first frame."""
        if not self.playing:   # (the physics thread reads these: _hold first)
            self._hold = True
            self.playing = True

    def set_drives(self, enabled: bool) -> None:
        self.drives_enabled = bool(enabled)

    def step(self, duty: np.ndarray, dt_s: float, *, switch_substeps: int = 0) -> PlantState:
        """The next recorded state (``duty`` is the endpoint's business, not the
        recording's); PlantEnded after the last one."""
        if self._hold:
            self._hold = False
        elif self.playing:
            if self.index + 1 >= len(self.frames):
                raise PlantEnded(f"the recording ended ({len(self.frames)} state frames played)")
            self.index += 1
        self.t_s += dt_s
        self._state = self._at(self.index)
        return self._state

    def _at(self, i: int) -> PlantState:
        self.decoder.feed(self.frames[i])
        frame = self.decoder.next_frame()
        q = np.asarray(frame.q_rad, dtype=np.float64)
        z = self._zero
        return PlantState(float(self.sim_times_s[i]), q, z, q,
                          np.asarray(frame.tau_nm, dtype=np.float64), z, z, z,
                          self.drives_enabled, not self.drives_enabled)


class ScaledClock:
    """A clock ``speed`` times faster than ``clock``: the server's deadlines, in simulated
    seconds, come ``1 / speed`` as far apart on the wall clock."""

    def __init__(self, clock, speed: float) -> None:
        self._clock = clock
        self.speed = speed

    @property
    def spin_s(self) -> float:
        return self._clock.spin_s

    @spin_s.setter
    def spin_s(self, value: float) -> None:   # wall-clock seconds, as the clock's own
        self._clock.spin_s = value

    def now(self) -> float:
        return self._clock.now() * self.speed

    def sleep_until(self, t: float) -> float:
        return self._clock.sleep_until(t / self.speed) * self.speed


def recorded_plant(rec: SessionRecording) -> tuple[Config, RecordedPlant]:
    """The recording's config and its plant, ready to serve; UserError if it holds no
    state frames."""
    states = rec.wire.get(REC.WIRE_STATE_SENT) or rec.wire.get(REC.WIRE_STATE_RECEIVED)
    if states is None or not len(states):
        raise UserError(f"{rec.paths[0]} holds no state frames to serve")
    cfg = rec.config
    n = int(next(iter(rec.info.values()))["n"])
    rate = (1.0 / cfg.controller.period_s if cfg.link.mode == "lockstep"
            else cfg.plant.state_rate_hz)
    return cfg, RecordedPlant(states.frames, states.sim_time_s, n, cfg.link.wire, rate)


def serve(rec: SessionRecording, *, host: str, port: int, speed: float, ready, done) -> int:
    """Serve the recorded plant until it has played to its end or a stop is requested
    (SIGINT, SIGTERM). ``ready(server, plant, cfg)`` once listening, ``done(server, plant,
    reason)`` at the end (the command prints them)."""
    cfg, plant = recorded_plant(rec)
    return asyncio.run(_serve(cfg, plant, host, port, speed, ready, done))


async def _serve(cfg: Config, plant: RecordedPlant, host: str, port: int, speed: float,
                 ready, done) -> int:
    clock = None
    if Mode.parse(cfg.link.mode) is Mode.REALTIME:
        clock = ScaledClock(RealClock(spin_s=cfg.plant.wake_spin_s, yield_until_s=50e-6), speed)
        plant.hold()
    server = PlantServer(cfg, plant, host=host, port=port, clock=clock)
    server.on_streaming = plant.play
    try:
        await server.start()
    except OSError as exc:
        raise UserError(f"cannot listen on {host}:{port}: {exc.strerror}; choose another --port "
                        "(0 = any free port)", exit_code=1) from None
    server.stop_on_signals()
    ready(server, plant, cfg)
    await server.wait_closed()
    done(server, plant, server.data.stopped or "stopped")
    return 0


__all__ = ["RecordedPlant", "ScaledClock", "recorded_plant", "serve"]
