"""Start the plant and the controller as two OS processes, supervise them, stop them in order.

Children run in their own process group, so a terminal Ctrl-C reaches only ``hil``, which
then stops the controller first (its last command disables the drives), then the plant.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from hil.errors import UserError

READY_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 10.0


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM if hil dies (Linux), so no child is orphaned."""
    try:
        import ctypes
        ctypes.CDLL(None).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Child:
    """``python -m MODULE ARGS`` with stdout/stderr pumped into lists by threads."""

    def __init__(self, name: str, module: str, args: list[str], echo_stderr=None,
                 log_path: Path | None = None) -> None:
        self.name = name
        self.cmd = [sys.executable, "-m", module, *args]
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, start_new_session=True, preexec_fn=_die_with_parent,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1"))
        self.log = open(log_path, "w", encoding="utf-8") if log_path else None
        self.out: list[str] = []
        self.err: list[str] = []
        self.ready_line = ""
        self._ready = threading.Event()
        self._echo = echo_stderr
        threading.Thread(target=self._pump, args=(self.proc.stdout, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, False), daemon=True).start()

    def _pump(self, stream, is_stdout: bool) -> None:
        for line in stream:
            if is_stdout:
                self.out.append(line)
                if not self.ready_line and " ready" in line:
                    self.ready_line = line.strip()
                    self._ready.set()
            else:
                self.err.append(line)
                if self.log is not None:
                    self.log.write(line)
                    self.log.flush()
                if self._echo is not None:
                    self._echo(self.name, line.rstrip("\n"))
        if is_stdout:
            self._ready.set()

    def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> str:
        self._ready.wait(timeout_s)
        if not self.ready_line:
            try:
                code = self.proc.wait(1.0)  # reap a child that exited at once
            except subprocess.TimeoutExpired:
                code = None
            self.kill()
            last = self.last_error()
            why = f"exited with code {code}" if code is not None else f"not ready after {timeout_s:g} s"
            raise UserError(f"{self.name} {why}: {last}", exit_code=1)
        return self.ready_line

    def last_error(self) -> str:
        for line in reversed(self.err):
            if "error" in line.lower() or "Traceback" in line:
                return line.strip()
        return self.err[-1].strip() if self.err else "(no output)"

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """SIGINT, wait, then SIGKILL: never leave the child running."""
        self.signal(signal.SIGINT)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def address_of(ready_line: str, after: str = "") -> tuple[str, int] | None:
    """The first ``HOST:PORT`` in a ready line (after the word ``after``)."""
    text = ready_line.split(after, 1)[1] if after and after in ready_line else ready_line
    m = re.search(r"(\d+\.\d+\.\d+\.\d+|localhost|\[[0-9a-f:]+\]):(\d+)", text)
    return (m.group(1), int(m.group(2))) if m else None


def port_holder(port: int) -> str | None:
    """Best effort (Linux /proc): which process listens on TCP ``port``."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) > 9 and parts[3] == "0A" and int(parts[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(parts[9])
    if not inodes:
        return None
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:[") and link[8:-1] in inodes:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
                    return f"pid {pid} ({cmd[:120]})"
        except OSError:
            continue
    return "another process"


@dataclass
class RunResult:
    controller_report: dict | None
    plant_stats: dict | None
    controller_code: int | None
    plant_code: int | None
    interrupted: bool = False
    failure: str | None = None
    plant_stderr: list = field(default_factory=list)
    controller_stderr: list = field(default_factory=list)


class Launcher:
    """One session: plant first (wait ready), then the controller (wait ready), supervise."""

    def __init__(self, config_path: Path, workdir: Path, *, plant_args: list[str] = (),
                 controller_args: list[str] = (), echo=None, proxy_args: dict | None = None) -> None:
        self.config_path = config_path
        self.workdir = workdir
        self.plant_args = list(plant_args)
        self.controller_args = list(controller_args)
        self.echo = echo
        self.plant: Child | None = None
        self.controller: Child | None = None
        self.proxy_args = proxy_args
        self.proxy = None
        self.plant_address: tuple[str, int] | None = None
        self.admin_address: tuple[str, int] | None = None
        self.token_file: str | None = None
        self._interrupted = threading.Event()

    @property
    def stats_path(self) -> Path:
        return self.workdir / "plant_stats.json"

    @property
    def report_path(self) -> Path:
        return self.workdir / "controller_report.json"

    def start(self, connect: tuple[str, int] | None = None) -> None:
        """Start both; ``connect`` makes the controller connect elsewhere (the fault proxy)."""
        self.plant = Child("plant", "plant_server",
                           ["--config", str(self.config_path), "--stats", str(self.stats_path),
                            *self.plant_args], self.echo, self.workdir / "plant.log")
        line = self.plant.wait_ready()
        self.plant_address = address_of(line)
        target = connect or self.plant_address
        if self.proxy_args is not None:
            from hil.faults.process import ProxyProcess
            try:
                self.proxy = ProxyProcess(upstream=self.plant_address, **self.proxy_args)
            except UserError:
                self.plant.stop()
                raise
            target = self.proxy.listen
        self.controller = Child("controller", "controller_target",
                                ["--config", str(self.config_path), "--connect",
                                 f"{target[0]}:{target[1]}", "--report", str(self.report_path),
                                 *self.controller_args], self.echo, self.workdir / "controller.log")
        (self.workdir / "pids.json").write_text(json.dumps(
            {"plant": self.plant.proc.pid, "controller": self.controller.proc.pid}))
        try:
            line = self.controller.wait_ready()
        except UserError:
            self.plant.stop()
            raise
        self.admin_address = address_of(line, "admin")
        m = re.search(r"token-file (\S+)", line)
        self.token_file = m.group(1) if m else None

    def interrupt(self) -> None:
        self._interrupted.set()

    def wait(self, poll_s: float = 0.05, on_poll=None) -> RunResult:
        """Until the controller ends (its duration or scenario), a child dies, or interrupt()."""
        assert self.plant is not None and self.controller is not None
        failure = None
        while True:
            if self._interrupted.is_set():
                break
            if self.controller.returncode is not None:
                break
            if self.plant.returncode is not None:
                failure = (f"the plant exited with code {self.plant.returncode} while the controller "
                           f"was running: {self.plant.last_error()}")
                break
            if on_poll is not None:
                on_poll()
            time.sleep(poll_s)
        return self.stop(failure)

    def stop(self, failure: str | None = None) -> RunResult:
        """Controller first (drives off), then the plant; collect what they wrote."""
        c_code = self.controller.stop() if self.controller else None
        if self.proxy is not None:
            self.proxy.stop()
        p_code = self.plant.stop() if self.plant else None
        if failure is None and c_code not in (0, None) and not self._interrupted.is_set():
            failure = f"the controller exited with code {c_code}: {self.controller.last_error()}"
        return RunResult(_read_json(self.report_path), _read_json(self.stats_path), c_code, p_code,
                         self._interrupted.is_set(), failure,
                         list(self.plant.err) if self.plant else [],
                         list(self.controller.err) if self.controller else [])

    def kill(self) -> None:
        for child in (self.controller, self.proxy and self.proxy.child, self.plant):
            if child is not None:
                child.kill()


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
