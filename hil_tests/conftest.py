"""Shared test helpers: free loopback ports, the repo root, the interpreter to spawn, and the
in-process pieces that tests of the lower packages (controller_target, plant_server,
hil_recording, ...) need from ``hil`` (a connected plant/controller pair, a whole lockstep
run, an admin request): those tests import them from here, never ``hil`` itself, so that
the layering shows and a change in ``hil`` is fixed in one place."""

from __future__ import annotations

import socket
import struct
import sys
from pathlib import Path

import numpy as np
import pytest

from controller_target.driver import LockstepDriver, command_frame
from hil_config.schema import Config
from protocol import CommandFrame, StateFrame

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def free_port() -> int:
    """A TCP port on 127.0.0.1 that the OS reported free (bind to port 0, read, release)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class BlockClient:
    """A client of a plant on loopback as a Simulink TCP/IP Receive/Send pair is one: socket +
    struct only, fixed-size float32 blocks (the raw wire)."""

    def __init__(self, port, n=6, timeout=5.0):
        self.n = n
        self.s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def read(self, nbytes):
        buf = b""
        while len(buf) < nbytes:
            chunk = self.s.recv(nbytes - len(buf))
            if not chunk:
                raise EOFError(f"closed after {len(buf)} of {nbytes} bytes")
            buf += chunk
        return buf

    def state(self):
        v = struct.unpack(f"<{2 * self.n}f", self.read(8 * self.n))
        return np.array(v[:self.n]), np.array(v[self.n:])

    def send(self, duty):
        self.s.sendall(struct.pack(f"<{self.n}f", *duty))

    def close(self):
        self.s.close()


def lockstep_pair(cfg):
    """One configuration's plant and controller connected in memory, not yet stepped:
    ``.plant`` (core), ``.endpoint`` (the plant's command rules), ``.firmware`` and
    ``.controller`` (a :class:`LockstepStepper`); step it with
    ``cmd = pair.controller.step(k, frame)``, ``frame, _ = pair.endpoint.lockstep(cmd)``."""
    from hil.runners.inprocess import make_cores
    cores = make_cores(cfg)
    cores.controller = LockstepStepper(cfg, cores.firmware)
    return cores


def run_lockstep(cfg, duration_s: float | None = None, **kwargs):
    """A whole in-process lockstep run of ``cfg`` through the wire codec (the pair of
    :func:`lockstep_pair`, stepped; ``on_step``, ``max_steps``, ``recorders`` as
    ``hil.runners.inprocess.run_lockstep``); returns the stepped pair."""
    from hil.runners.inprocess import run_lockstep as run
    return run(cfg, duration_s, **kwargs)


def admin_request(address: tuple[str, int], req: dict, **kwargs) -> dict:
    """One request to a running controller's admin port (with the session token where the
    command needs it), as ``hil tune`` sends it."""
    from hil.admin_client import request
    return request(address, req, **kwargs)


@pytest.fixture(scope="session")
def python() -> str:
    return sys.executable


@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


# Deterministic property tests: the same examples on every run and every machine.
from hypothesis import settings as _hyp_settings  # noqa: E402

_hyp_settings.register_profile("deterministic", derandomize=True, deadline=None,
                               print_blob=True)
_hyp_settings.load_profile("deterministic")


class LockstepStepper:
    """For tests that step the firmware by hand: ``step(k, frame) -> CommandFrame``, tick
    ``k`` at simulated time ``k T`` through the lockstep driver (delay lines, send rule), as
    one iteration of ``ControllerLoop.run_lockstep_body`` without a transport; ``out`` is the
    firmware's TickOutput of the last step."""

    def __init__(self, cfg: Config, firmware) -> None:
        self.fw = firmware
        self.T = cfg.controller.period_s
        self.driver = LockstepDriver(cfg)
        self.seq = 0
        self.out = None

    @property
    def states(self):
        return self.driver.states

    @property
    def commands(self):
        return self.driver.commands

    def link_reset(self) -> None:
        """A new connection: what was in flight on the old one is gone."""
        self.driver.reset()

    def step(self, k: int, frame: StateFrame) -> CommandFrame:
        d = self.driver
        t_s = k * self.T
        given = d.receive(t_s, frame)
        self.out = out = self.fw.tick(k, t_s, given)
        duty, enable = out
        d.command(t_s, t_s, duty, enable, given)
        c = d.pop_due(t_s)
        cmd = command_frame(self.seq, c.duty, ack=c.ack, sim_time_s=c.sim_time_s, enable=c.enable)
        self.seq += 1
        return cmd


def pytest_sessionstart(session):
    """Both programs' kernels compiled (or loaded) into the kernel cache before the first
    test: on a fresh machine the programs the tests start then load them in tenths of a
    second instead of each compiling for seconds inside a test's time bound (the cold
    start itself is tested with a cache of its own: hil_tests/hil/test_startup.py)."""
    from controller_target.kernels import compile_kernels as compile_firmware
    from plant_server.kernels import compile_kernels as compile_plant

    compile_plant(numpy_path=True)
    compile_firmware()


def pytest_sessionfinish(session, exitstatus):
    """Leave the machine as the suite found it: a realtime program a test killed (SIGKILL)
    could not give its CPU's idle states back (hil_timing.realtime.PollWhenIdle)."""
    from hil_timing.realtime import restore_leftovers
    restore_leftovers()
