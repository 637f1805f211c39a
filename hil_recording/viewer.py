"""Live viewers for a session: ``--viewer none|spawn|web|URL``.

* ``spawn``: start the native rerun viewer (a window; needs a display) listening for gRPC on
  127.0.0.1 ``record.grpc_port``; it stays open after the session.
* ``web``: start ``rerun --serve-web`` bound to 127.0.0.1 (gRPC ``record.grpc_port``, HTTP
  ``record.web_port``), which serves the web viewer; its address is printed. It lives as
  long as the program that started it.
* a URL (``rerun+http://HOST:PORT/proxy``): stream to a viewer that is already running.

Both kinds of child run the ``rerun`` binary bundled with the installed rerun-sdk (what
``python -m rerun`` runs), so the viewer always matches the SDK version; it is started
directly, in its own process group, so that stopping it stops it. Nothing here imports the
rerun Python package.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

from hil_config.schema import VIEWER_MODES, VIEWER_URL_SCHEMES

START_TIMEOUT_S = 15.0
SPAWN_GRACE_S = 1.5   # a native viewer still running this long after it listens is up
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_GRPC = re.compile(r"Listening for gRPC connections on (\S+):(\d+)")
_WEB = re.compile(r"Hosting a web-viewer at (\S+?)(?: - connect at (\S+))?\s*$")


class ViewerError(ValueError):
    """A viewer cannot be started or reached; the message says why and what to do."""


def check_mode(value: str) -> str:
    if value in VIEWER_MODES or value.startswith(VIEWER_URL_SCHEMES):
        return value
    raise ViewerError(f"--viewer {value!r}: expected none, spawn, web or a viewer URL like "
                      "rerun+http://127.0.0.1:9876/proxy")


def check_url(url: str, timeout_s: float = 2.0) -> str:
    """Fail early (one clear line) when nothing listens at a viewer URL."""
    parts = urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "http://", 1))
    host, port = parts.hostname, parts.port
    if not host or not port:
        raise ViewerError(f"--viewer {url!r}: expected a URL like rerun+http://127.0.0.1:9876/proxy "
                          "(host and port)")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        raise ViewerError(f"--viewer {url}: nothing accepts connections at {host}:{port} "
                          f"({exc.strerror or exc}); start a viewer there (python -m rerun), or "
                          "use --viewer web") from None
    return url


def rerun_binary() -> str:
    """The viewer/CLI binary of the installed rerun-sdk (``RERUN_CLI_PATH`` overrides it)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise ViewerError("the rerun viewer is not installed (no rerun_cli package); install "
                          "rerun-sdk (pip install 'rerun-sdk~=0.41.0')")
    path = Path(next(iter(spec.submodule_search_locations))) / (
        "rerun.exe" if sys.platform.startswith("win") else "rerun")
    if not path.exists():
        raise ViewerError(f"the rerun viewer binary {path} is missing; reinstall rerun-sdk")
    return str(path)


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    try:
        import ctypes
        ctypes.CDLL(None).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class ViewerProcess:
    """A ``python -m rerun`` child; ``url`` is its gRPC URL, ``web_url`` (web) its page."""

    def __init__(self, mode: str, *, grpc_port: int = 9876, web_port: int = 9090,
                 files: tuple = (), timeout_s: float = START_TIMEOUT_S,
                 what: str = "--viewer spawn",
                 hint: str = "use --viewer web to serve the web viewer on localhost, or record "
                             "with --record and look at it later with hil replay --view --web"
                 ) -> None:
        if mode not in ("spawn", "web"):
            raise ViewerError(f"viewer mode {mode!r}: expected 'spawn' or 'web'")
        if mode == "spawn" and sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ViewerError(f"{what}: cannot open a viewer window, there is no display "
                              f"(DISPLAY and WAYLAND_DISPLAY are unset); {hint}")
        self.mode = mode
        cmd = [rerun_binary(), "--bind", "127.0.0.1", "--port", str(grpc_port)]
        if mode == "web":
            cmd += ["--serve-web", "--web-viewer-port", str(web_port)]
        else:
            cmd += ["--expect-data-soon"]
        cmd += [str(Path(f)) for f in files]
        self.cmd = cmd
        self.lines: list[str] = []
        self.url = ""
        self.web_url = ""
        self._seen = threading.Event()
        try:
            self.proc = subprocess.Popen(
                cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                text=True, start_new_session=True,
                preexec_fn=_die_with_parent if mode == "web" else None)
        except OSError as exc:
            raise ViewerError(f"cannot start the rerun viewer ({cmd[0]}): "
                              f"{exc.strerror or exc}; is rerun-sdk installed?") from None
        threading.Thread(target=self._pump, daemon=True).start()
        self._wait_ready(timeout_s)

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = _ANSI.sub("", raw).rstrip()
            self.lines.append(line)
            del self.lines[:-200]
            if (m := _GRPC.search(line)) and not self.url:
                host = "127.0.0.1" if m.group(1) in ("0.0.0.0", "::", "[::]") else m.group(1)
                self.url = f"rerun+http://{host}:{m.group(2)}/proxy"
            if (m := _WEB.search(line)) and not self.web_url:
                self.web_url = m.group(2) or m.group(1)
            if self.url and (self.mode == "spawn" or self.web_url):
                self._seen.set()
        self._seen.set()

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self._seen.wait(0.05) and (self.url or self.proc.poll() is not None):
                break
        ok = self.url and (self.mode == "spawn" or self.web_url) and self.proc.poll() is None
        if ok and self.mode == "spawn":  # the native viewer may still die (no GPU, no display)
            ok = self._port_open(deadline)
            try:
                self.proc.wait(SPAWN_GRACE_S)   # a window that cannot open fails at once
                ok = False
            except subprocess.TimeoutExpired:
                pass
        if not ok:
            code = self.proc.poll()
            self.stop()
            last = next((ln for ln in reversed(self.lines) if "error" in ln.lower()),
                        self.lines[-1] if self.lines else "(no output)")
            why = f"exited with code {code}" if code is not None else f"not ready after {timeout_s:g} s"
            raise ViewerError(f"the rerun viewer ({self.mode}) {why}: {last.strip()[:300]}")

    def _port_open(self, deadline: float) -> bool:
        parts = urlsplit(self.url.replace("rerun+", "", 1))
        while time.monotonic() < deadline and self.proc.poll() is None:
            try:
                socket.create_connection((parts.hostname, parts.port), timeout=0.2).close()
                return True
            except OSError:
                time.sleep(0.05)
        return False

    def running(self) -> bool:
        return self.proc.poll() is None

    def serve_until_interrupted(self) -> None:
        """Block while the viewer runs; Ctrl-C (or its exit) ends it."""
        try:
            while self.running():
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the viewer (its own process group: whatever it started goes too)."""
        if self.proc.poll() is None:
            self._signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.proc.wait(5)

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)   # the group this child leads (start_new_session)
        except (ProcessLookupError, PermissionError):
            pass


def sink_url(mode: str, *, grpc_port: int, web_port: int) -> tuple[str | None, ViewerProcess | None]:
    """(gRPC URL to stream to or None, the viewer child this started or None)."""
    check_mode(mode)
    if mode in ("", "none"):
        return None, None
    if mode in ("spawn", "web"):
        proc = ViewerProcess(mode, grpc_port=grpc_port, web_port=web_port)
        return proc.url, proc
    return check_url(mode), None
