"""The fault matrix against a controller other than ours (``hil faults matrix --controller-cmd``).

A foreign controller (a user's Simulink model, real firmware, a script) has no admin port and
writes no report, so its rows are judged from what the plant and the proxy see: the plant's
counters (drive-watchdog trips, refused and rejected commands, disconnects and their
reasons, steps) and its log. The command is a template: ``{host}`` and ``{port}`` are the
proxy's address (connect there instead of the plant), ``{config}`` the session TOML that the
plant reads (n, period, wire, mode). It is started once per row, in its own process group,
and stopped with SIGINT (then SIGKILL) at the end of the row.

Rows whose expected outcome lives inside the controller (its stale-data watchdog, its
byte-order diagnosis, its tracking) cannot be judged this way; they are listed as such.
"""

from __future__ import annotations

import json
import os
import shlex
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

from protocol.errors import BYTE_ORDER

from hil.errors import UserError
from hil.runners.launcher import Child, _die_with_parent, address_of
from hil.scenarios.assemble import effective_config, write_config
from hil.faults.process import ProxyProcess
from hil.faults.spec import FaultSpec

SETTLE_S = 1.5  # the controller's start-up before a fault is injected


def command_argv(command: str, host: str, port: int, config: Path) -> list[str]:
    """The controller command as argv: split first (so that a path with spaces stays one
    argument), then fill ``{host}``, ``{port}`` and ``{config}`` into each argument."""
    try:
        parts = shlex.split(command)
        argv = [p.format(host=host, port=port, config=config) for p in parts]
    except (KeyError, IndexError, ValueError) as exc:
        raise UserError(f"--controller-cmd {command!r}: {exc}; use {{host}}, {{port}} and "
                        "{config} as placeholders, e.g. 'my_ctrl --connect {host}:{port}'") from None
    if not argv:
        raise UserError("--controller-cmd is empty; give the command line of the controller to test")
    return argv


class ForeignRig:
    """plant + proxy + the user's controller command for one row."""

    def __init__(self, workdir: Path, command: str, *, mode: str, wire: str,
                 faults: tuple = ()) -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.plant = self.proxy = self.controller = None
        cfg, _ = effective_config(None, None, {"link.mode": mode, "link.wire": wire,
                                               "link.port": 0, "scenario.duration_s": 600.0})
        self.cfg_path = write_config(cfg, self.workdir / "session.toml")
        self.stats_path = self.workdir / "plant_stats.json"
        try:
            self._start(command, wire, faults)
        except BaseException:
            self.stop()
            raise

    def _start(self, command: str, wire: str, faults: tuple) -> None:
        self.plant = Child("plant", "plant_server", ["--config", str(self.cfg_path), "--stats",
                                                     str(self.stats_path)],
                           log_path=self.workdir / "plant.log")
        self.plant_address = address_of(self.plant.wait_ready())
        self.proxy = ProxyProcess(upstream=self.plant_address, wire=wire, faults=faults)
        host, port = self.proxy.listen
        argv = command_argv(command, host, port, self.cfg_path)
        log_path = self.workdir / "controller.log"
        with open(log_path, "w") as log:
            try:
                self.controller = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                                   start_new_session=True,
                                                   preexec_fn=_die_with_parent)
            except OSError as exc:
                raise UserError(f"cannot start --controller-cmd {argv[0]!r}: {exc.strerror}") from None
        deadline = time.monotonic() + 30
        while "controller connected" not in self.plant_log():
            code = self.controller.poll()
            if code is not None or time.monotonic() > deadline:
                tail = log_path.read_text(errors="replace").strip().splitlines()[-5:]
                said = ("; its output ends: " + " | ".join(tail)) if tail else "; it printed nothing"
                why = (f"exited with code {code} before connecting" if code is not None else
                       "did not connect within 30 s")
                raise UserError(f"the controller command {argv[0]!r} {why} to {host}:{port}"
                                f"{said}", 1)
            time.sleep(0.05)

    def plant_log(self) -> str:
        return "".join(self.plant.err) if self.plant is not None else ""

    def stop(self) -> dict:
        c, self.controller = self.controller, None
        if c is not None:
            for sig, wait in ((signal.SIGINT, 10), (signal.SIGKILL, 5)):
                try:
                    os.killpg(c.pid, sig)   # the whole group: a wrapper script's children too
                except (ProcessLookupError, PermissionError):
                    break
                try:
                    c.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
            if c.poll() is None:
                c.kill()
                c.wait(5)
        p, self.proxy = self.proxy, None
        if p is not None:
            p.stop()
        if self.plant is not None:
            self.plant.stop()
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return {}


def _watchdog(command: str, workdir: Path, fault: str) -> tuple[bool, str, dict]:
    rig = ForeignRig(workdir, command, mode="realtime", wire="raw")
    try:
        time.sleep(SETTLE_S)
        rig.proxy.add_fault(FaultSpec(fault, "upstream"))
        time.sleep(0.5)
    finally:
        stats = rig.stop()
    ok = stats.get("watchdog_trips", 0) >= 1
    return ok, f"plant drive watchdog tripped {stats.get('watchdog_trips')}x (drives off, brakes on)", stats


def _byte_swap(command: str, workdir: Path) -> tuple[bool, str, dict]:
    rig = ForeignRig(workdir, command, mode="lockstep", wire="raw",
                     faults=(FaultSpec("byte_swap", "upstream"),))
    try:
        time.sleep(SETTLE_S)
    finally:
        stats = rig.stop()
    closes = [d for d in stats.get("disconnects", []) if d.get("code") == BYTE_ORDER]
    ok = bool(closes)
    return ok, (f"the plant refused the swapped commands and closed {len(closes)}x" if closes else
                f"the plant accepted {stats.get('commands', 0)} swapped commands: read back they "
                "were plausible duties, so nothing told them apart"), stats


def _reconnects(command: str, workdir: Path, faults: tuple, what: str) -> tuple[bool, str, dict]:
    rig = ForeignRig(workdir, command, mode="lockstep", wire="raw")
    alive = False
    try:
        time.sleep(SETTLE_S)
        for f in faults:
            rig.proxy.add_fault(f)
        time.sleep(1.0)
        for f in faults:
            rig.proxy.remove_fault(f.name)
        time.sleep(2.0)
        alive = rig.controller.poll() is None
    finally:
        stats = rig.stop()
    ok = stats.get("connections", 0) >= 2 and alive
    return ok, (f"{what}: the controller reconnected ({stats.get('connections')} connections), "
                f"still running: {alive}; plant alive"), stats


def _intruder(command: str, workdir: Path) -> tuple[bool, str, dict]:
    rig = ForeignRig(workdir, command, mode="realtime", wire="raw")
    try:
        time.sleep(SETTLE_S)
        with socket.create_connection(rig.plant_address, timeout=5) as s:
            s.sendall(struct.pack("<6f", 1e30, 0, 0, 0, 0, 0))
            try:
                s.recv(10)
            except (ConnectionResetError, socket.timeout):
                pass
        time.sleep(0.5)
    finally:
        stats = rig.stop()
    ok = stats.get("refused", 0) >= 1 and stats.get("connections") == 1
    return ok, (f"second client refused ({stats.get('refused')}); the controller's session was "
                f"not interrupted ({stats.get('connections')} connection)"), stats


PLANT_SIDE_ROWS = {
    "stall_upstream": lambda c, w: _watchdog(c, w, "stall"),
    "blackhole_upstream": lambda c, w: _watchdog(c, w, "blackhole"),
    "byte_swap_upstream": _byte_swap,
    "reset_peer": lambda c, w: _reconnects(c, w, (FaultSpec("reset_peer", "downstream", name="rst"),),
                                           "reset"),
    "limit_data": lambda c, w: _reconnects(c, w, (FaultSpec("limit_data", "downstream",
                                                             {"bytes": 24_000}, name="lim"),),
                                           "limit_data"),
    "intruders": _intruder,
}


def run_foreign(command: str, names: list[str], workdir: Path, result_cls, rows: dict,
                on_result=None) -> list:
    command_argv(command, "127.0.0.1", 0, workdir / "session.toml")  # a bad template: say so once
    out = []
    for name in names:
        fault, expected, _ = rows[name]
        fn = PLANT_SIDE_ROWS.get(name)
        t0 = time.monotonic()
        if fn is None:
            result = result_cls(name, fault, expected, "not judged: the expected outcome is inside "
                                 "the controller (needs controller_target's admin port)", False)
            result.figures["skipped"] = True
        else:
            try:
                ok, text, stats = fn(command, workdir / name)
                result = result_cls(name, fault, expected, text, ok)
                result.figures["plant"] = {k: stats.get(k) for k in ("watchdog_trips", "refused",
                                                                       "connections", "commands")}
            except UserError:
                raise   # the command itself is wrong (cannot start, never connects): stop here
            except Exception as exc:
                result = result_cls(name, fault, expected, f"error: {type(exc).__name__}: {exc}", False)
        result.figures["wall_s"] = round(time.monotonic() - t0, 2)
        out.append(result)
        if on_result is not None:
            on_result(result)
    return out
