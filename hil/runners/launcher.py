"""Start the plant and the controller as two OS processes, supervise them, stop them in order;
and ``hil up``'s whole run of one configuration on them (:func:`run_programs`: checks, the
optional fault proxy, Ctrl-C/SIGTERM, the merged report and recording, the exit code).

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
from typing import Callable, Protocol

from hil_jit import is_notice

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
    """``python -m MODULE ARGS`` with stdout/stderr pumped into lists by threads.

    ``wait_ready`` blocks until a stdout line contains `` ready`` (the programs print their
    bound address in it: ``host``/``port``); the tests start the programs with it too.
    ``args=None`` starts the program before its arguments are known
    (:mod:`hil.runners.preload`: it imports what it needs and waits); :meth:`run` gives them.
    """

    def __init__(self, name: str, module: str, args: list[str] | None, echo_stderr=None,
                 log_path: Path | None = None, *, env: dict | None = None,
                 cwd: Path | None = None) -> None:
        self.name = name
        deferred = args is None
        self.cmd = ([sys.executable, "-m", "hil.runners.preload", module] if deferred
                    else [sys.executable, "-m", module, *args])
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     stdin=subprocess.PIPE if deferred else None,
                                     text=True, start_new_session=True, preexec_fn=_die_with_parent,
                                     env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
                                     cwd=cwd)
        self.log = open(log_path, "w", encoding="utf-8") if log_path else None
        self.out: list[str] = []
        self.err: list[str] = []
        self.ready_line = ""
        self._ready = threading.Event()
        self._echo = echo_stderr
        self._pumps = [threading.Thread(target=self._pump, args=(stream, is_stdout), daemon=True)
                       for stream, is_stdout in ((self.proc.stdout, True), (self.proc.stderr, False))]
        for t in self._pumps:
            t.start()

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

    def run(self, args: list[str]) -> None:
        """A child started with ``args=None``: run the program with ``args`` now (a child
        that already died is left to :meth:`wait_ready` to report)."""
        try:
            self.proc.stdin.write(json.dumps(list(args)) + "\n")
            self.proc.stdin.close()
        except (BrokenPipeError, OSError):
            pass

    def _drain(self, timeout_s: float = 2.0) -> None:
        """After the process ended: let the pumps read what was still in the pipes."""
        for t in self._pumps:
            t.join(timeout_s)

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

    @property
    def address(self) -> tuple[str, int] | None:
        """The ``HOST:PORT`` of the ready line (None before it, or without one)."""
        return address_of(self.ready_line) if self.ready_line else None

    @property
    def host(self) -> str | None:
        return self.address[0] if self.address else None

    @property
    def port(self) -> int | None:
        return self.address[1] if self.address else None

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    def wait_for_stderr(self, pattern: str, timeout_s: float = 10.0) -> str:
        """The first stderr line matching the regex ``pattern``, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        while True:
            for line in list(self.err):
                if rx.search(line):
                    return line
            if time.monotonic() >= deadline:
                raise TimeoutError(f"{self.name}: no stderr line matching {pattern!r} within "
                                   f"{timeout_s:g} s:\n" + "".join(self.err[-30:]))
            time.sleep(0.01)

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(sig)
            except ProcessLookupError:
                pass

    def wait(self, timeout_s: float | None = None) -> int:
        """Until the child exits (its code); past ``timeout_s`` kill it and raise
        :class:`subprocess.TimeoutExpired`."""
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        self._drain()
        return code

    def stop(self, sig: int | None = None, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """``sig`` (default SIGINT), wait, then SIGKILL: never leave the child running."""
        self.signal(signal.SIGINT if sig is None else sig)
        try:
            self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
        self._drain()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def __enter__(self) -> "Child":
        return self

    def __exit__(self, *exc) -> None:
        self.kill()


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
class LaunchResult:
    """What the two programs left when they stopped: their reports, exit codes and stderr."""

    controller_report: dict | None
    plant_stats: dict | None
    controller_code: int | None
    plant_code: int | None
    interrupted: bool = False
    failure: str | None = None
    plant_stderr: list = field(default_factory=list)
    controller_stderr: list = field(default_factory=list)


class Launcher:
    """One run of the two programs: both started at once (the controller waits for its
    arguments while it imports, :mod:`hil.runners.preload`), the plant ready, then the
    controller told where to connect (ready), supervise."""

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
        # the controller's imports overlap the plant's start; its arguments need the plant's
        # (or the proxy's) address
        self.controller = Child("controller", "controller_target", None, self.echo,
                                self.workdir / "controller.log")
        try:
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
        except BaseException:
            self.controller.kill()
            raise
        self.controller.run(["--config", str(self.config_path), "--connect",
                             f"{target[0]}:{target[1]}", "--report", str(self.report_path),
                             *self.controller_args])
        # written whole, then renamed: whoever waits for the file never reads it half written
        # (a test read it empty once, between the open and the write)
        pids = self.workdir / "pids.json"
        tmp = pids.with_name(pids.name + ".tmp")
        tmp.write_text(json.dumps(
            {"plant": self.plant.proc.pid, "controller": self.controller.proc.pid}))
        os.replace(tmp, pids)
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

    def wait(self, poll_s: float = 0.05, on_poll=None,
             timeout_s: float | None = None) -> LaunchResult:
        """Until the controller ends (its duration or scenario), a child dies, interrupt(), or
        ``timeout_s`` wall-clock seconds passed (a failure)."""
        assert self.plant is not None and self.controller is not None
        failure = None
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if self._interrupted.is_set():
                break
            if deadline is not None and time.monotonic() > deadline:
                failure = f"the controller was still running after {timeout_s:g} s"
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

    def stop(self, failure: str | None = None) -> LaunchResult:
        """Controller first (drives off), then the plant; collect what they wrote."""
        c_code = self.controller.stop() if self.controller else None
        if self.proxy is not None:
            self.proxy.stop()
        p_code = self.plant.stop() if self.plant else None
        if failure is None and c_code not in (0, None) and not self._interrupted.is_set():
            failure = f"the controller exited with code {c_code}: {self.controller.last_error()}"
        return LaunchResult(_read_json(self.report_path), _read_json(self.stats_path), c_code, p_code,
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


# ---------------------------------------------------------------- hil up: one configuration
class Console(Protocol):
    """What the caller shows while :func:`run_programs` runs (``hil up`` prints; a test may
    record). ``started`` once both programs are ready, ``poll`` while they run, ``done`` when
    they stopped of themselves or by Ctrl-C, ``close`` always, last."""

    def started(self, launcher: "Launcher") -> None: ...
    def poll(self) -> None: ...
    def done(self) -> None: ...
    def close(self) -> None: ...


class _Quiet:
    def started(self, launcher: "Launcher") -> None:
        pass

    def poll(self) -> None:
        pass

    def done(self) -> None:
        pass

    def close(self) -> None:
        pass


@dataclass
class ProgramsRun:
    """One configuration run on the two programs: the merged report (``hil up --json``), the
    exit code ``hil up`` ends with, the merged recording (None: not recorded or not merged)."""

    report: dict
    exit_code: int
    recording: Path | None = None


def _joints(cfg) -> int:
    from hil.scenarios.assemble import robot_joint_defaults
    return len(robot_joint_defaults(cfg)["controller.kp"])


def _check_ports(ports, advice: str) -> None:
    for port, what in ports:
        if port and (holder := port_holder(port)):
            raise UserError(f"port {port} ({what}) is in use by {holder}; stop it, or {advice}",
                            exit_code=1)


def proxy_args_of(cfg) -> dict | None:
    """The fault proxy's arguments for ``link.via_proxy`` (None without it); a bad
    ``link.faults`` or a proxy port in use is one message now, not a proxy that fails."""
    if cfg.link.faults and not cfg.link.via_proxy:
        raise UserError(f"link.faults = {list(cfg.link.faults)!r} needs the fault proxy between "
                        "the two programs: add --via-proxy (or set link.via_proxy = true); "
                        "faults can also be added live with hil fault add")
    if not cfg.link.via_proxy:
        return None
    host = cfg.link.host
    from hil.faults.config import fault_set
    fault_set(cfg, allow_closing=True)   # a bad spec: one message now, not a proxy that fails to start
    args = dict(listen=(host, cfg.link.proxy_port), control=(host, cfg.link.proxy_control_port),
                n=_joints(cfg), wire=cfg.link.wire, seed=cfg.plant.seed,
                faults=tuple(cfg.link.faults))
    _check_ports(((cfg.link.proxy_port, "fault proxy"),
                  (cfg.link.proxy_control_port, "fault proxy control")),
                 "set link.proxy_port / link.proxy_control_port (0 = any free port)")
    return args


def echo_notices(name: str, line: str) -> None:
    """What ``hil up`` shows of a program's stderr (the rest is in its log): the lines that
    say what a slow start is doing (compiling the kernels or loading them from the cache, a
    cache directory fallback: hil_jit), prefixed with the program's name."""
    if is_notice(line):
        print(f"{name}: {line}", file=sys.stderr, flush=True)


def run_programs(cfg, workdir: Path, *, label: str = "", console: Console | None = None,
                 extra_ports: tuple = ()) -> ProgramsRun:
    """Run ``cfg`` on the plant and controller programs until the controller ends (its
    duration or scenario), a program dies, or Ctrl-C/SIGTERM (a second one kills both).

    ``workdir`` gets the effective config, the programs' reports and logs and, once both are
    ready, ``admin.json`` (``hil tune --session DIR`` reads it). ``extra_ports`` are
    (port, what) pairs that must be free too (``hil up --dash``)."""
    from hil import report as R
    from hil.scenarios.assemble import with_recording, write_config

    console = console or _Quiet()
    if cfg.record.path:
        from hil_recording import RecordPathError, check_record_path
        try:
            check_record_path(cfg.record.path)
        except RecordPathError as exc:
            raise UserError(str(exc)) from None
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = with_recording(cfg)
    cfg_path = write_config(cfg, workdir / "session.toml")
    _check_ports(((cfg.link.port, "plant data"), (cfg.link.admin_port, "controller admin"),
                  *extra_ports),
                 "choose another port (--port / --admin-port / --dash PORT, 0 = any free port)")
    launcher = Launcher(cfg_path, workdir, proxy_args=proxy_args_of(cfg), echo=echo_notices)
    hits = {"n": 0, "signal": signal.SIGINT}

    def on_sigint(signum, frame):
        hits["n"] += 1
        hits["signal"] = hits["signal"] if hits["n"] > 1 else signum
        if hits["n"] > 1:
            launcher.kill()
            raise KeyboardInterrupt
        launcher.interrupt()

    previous = signal.signal(signal.SIGINT, on_sigint)
    previous_term = signal.signal(signal.SIGTERM, on_sigint)
    try:
        launcher.start()
        if launcher.admin_address is not None:   # hil tune --session DIR reads this
            (workdir / "admin.json").write_text(json.dumps(
                {"admin": f"{launcher.admin_address[0]}:{launcher.admin_address[1]}",
                 "token_file": launcher.token_file}))
        console.started(launcher)
        result = launcher.wait(on_poll=console.poll)
        console.done()
    finally:
        console.close()
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, previous_term)
        if cfg.link.mode == "realtime":
            # a program killed while it kept the realtime CPU polling (SIGKILL, a crash)
            # could not give it back: its saved value is restored now
            from hil_timing.realtime import restore_leftovers
            restore_leftovers()
    exit_reason = result.failure
    if result.interrupted:
        how = "Ctrl-C" if hits["signal"] == signal.SIGINT else signal.Signals(hits["signal"]).name
        exit_reason = f"interrupted ({how}): controller and plant stopped, drives disabled"
    scenario = label or cfg.scenario.name
    rep = R.merge(result.controller_report, result.plant_stats, mode=cfg.link.mode,
                  scenario=scenario, exit_reason=exit_reason)
    merged = merge_recording(cfg, scenario=scenario, exit_reason=exit_reason)
    if result.interrupted:
        code = 128 + hits["signal"]   # 130 for Ctrl-C, 143 for SIGTERM, as a shell reports
    elif result.failure or rep["exit"] != "ok":
        code = 1
    else:
        code = 0
    return ProgramsRun(rep, code, merged)


def run_variants(cfg, variants, workdir: Path, *, console: Console | None = None,
                 extra_ports: tuple = (),
                 on_run: Callable[[str, ProgramsRun], None] | None = None
                 ) -> tuple[list[tuple[str, dict]], int]:
    """Each ``[[variant]]`` of a scenario in turn (its own workdir ``variantN`` and
    recording), until one is interrupted by Ctrl-C: ([(name, report)], worst exit code)."""
    from hil import report as R
    from hil.scenarios.assemble import apply_variant, variant_record_path, with_recording

    results = []
    code = 0
    for i, v in enumerate(variants):
        vcfg = apply_variant(cfg, v)
        if cfg.record.path:
            vcfg = with_recording(vcfg, variant_record_path(cfg.record.path, i + 1))
        run = run_programs(vcfg, workdir / f"variant{i + 1}", console=console,
                           label=f"{cfg.scenario.name}: {v.name}", extra_ports=extra_ports)
        if (fp := R.fixed_point(vcfg)) is not None:
            run.report["fixed_point"] = fp
        results.append((v.name, run.report))
        code = max(code, run.exit_code)
        if on_run is not None:
            on_run(v.name, run)
        if run.exit_code == 130:
            break
    return results, code


def merge_recording(cfg, *, scenario: str, exit_reason: str | None) -> Path | None:
    """Merge the recording's parts into ``record.path`` (deleting the parts); on failure keep
    the parts (``hil replay`` reads them too) and say so. Returns the merged file."""
    from hil_recording import RecordError, merge_parts

    if not cfg.record.path:
        return None
    path = Path(cfg.record.path)
    from robot_model import RobotModel

    n = RobotModel.from_config(type(cfg.robot)(model=cfg.robot.model)).n
    try:
        return merge_parts(path, n=n, recording_id=cfg.record.recording_id,
                           extra={"scenario": scenario, "exit_reason": exit_reason},
                           on_note=lambda line: print(f"hil up: {line}", file=sys.stderr))
    except RecordError as exc:   # names the cause and the parts, which are kept
        print(f"hil up: warning: {exc}", file=sys.stderr)
        return None
    except (OSError, RuntimeError) as exc:
        print(f"hil up: warning: could not merge the recording parts into {path}: {exc}; the "
              f"parts are kept (hil replay {path} reads them)", file=sys.stderr)
        return None


def start_viewer(cfg):
    """``record.viewer`` spawn|web: start one viewer here for both programs to stream to:
    (the config pointing at its URL, the viewer), or (cfg, None) for any other value."""
    from hil_config.schema import with_overrides
    from hil_recording.viewer import ViewerError, ViewerProcess

    if cfg.record.viewer not in ("spawn", "web"):
        return cfg, None
    try:
        viewer = ViewerProcess(cfg.record.viewer, grpc_port=cfg.record.grpc_port,
                               web_port=cfg.record.web_port)
    except ViewerError as exc:
        raise UserError(str(exc), exit_code=1) from None
    return with_overrides(cfg, {"record.viewer": viewer.url}), viewer
