"""Start the real programs as OS processes for end-to-end tests (bounded in time)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


class Program:
    """``python -m MODULE ARGS`` with stdout/stderr collected by threads.

    ``wait_ready`` blocks until a stdout line contains ``ready`` (or fails with the process's
    stderr in the message), and parses ``host:port`` from it.
    """

    def __init__(self, module: str, *args: str, env: dict | None = None) -> None:
        self.cmd = [sys.executable, "-m", module, *args]
        full_env = dict(os.environ, PYTHONUNBUFFERED="1")
        if env:
            full_env.update(env)
        self.proc = subprocess.Popen(self.cmd, cwd=REPO, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=full_env)
        self.out: list[str] = []
        self.err: list[str] = []
        self._ready = threading.Event()
        self.ready_line = ""
        threading.Thread(target=self._pump, args=(self.proc.stdout, self.out, True), daemon=True).start()
        threading.Thread(target=self._pump, args=(self.proc.stderr, self.err, False), daemon=True).start()

    def _pump(self, stream, sink, watch_ready):
        for line in stream:
            sink.append(line)
            if watch_ready and not self._ready.is_set() and " ready" in line:
                self.ready_line = line
                self._ready.set()
        if watch_ready:
            self._ready.set()

    def wait_ready(self, timeout: float = 30.0) -> "Program":
        if not self._ready.wait(timeout) or not self.ready_line:
            self.kill()
            raise AssertionError(f"{' '.join(self.cmd)} did not get ready within {timeout} s:\n"
                                 + "".join(self.err[-30:]))
        m = re.search(r" (\S+):(\d+) ", self.ready_line)
        self.host, self.port = (m.group(1), int(m.group(2))) if m else (None, None)
        return self

    def wait_for_stderr(self, pattern: str, timeout: float = 10.0) -> str:
        deadline = time.monotonic() + timeout
        rx = re.compile(pattern)
        while time.monotonic() < deadline:
            for line in list(self.err):
                if rx.search(line):
                    return line
            time.sleep(0.01)
        raise AssertionError(f"no stderr line matching {pattern!r} within {timeout} s:\n"
                             + "".join(self.err[-30:]))

    @property
    def stderr(self) -> str:
        return "".join(self.err)

    @property
    def stdout(self) -> str:
        return "".join(self.out)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill()
                raise AssertionError(f"{' '.join(self.cmd)} did not exit within {timeout} s of "
                                     f"{signal.Signals(sig).name}:\n" + "".join(self.err[-30:]))
        time.sleep(0.05)  # let the pump threads drain
        return self.proc.returncode

    def wait(self, timeout: float = 30.0) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{' '.join(self.cmd)} still running after {timeout} s:\n"
                                 + "".join(self.err[-30:]))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def __enter__(self) -> "Program":
        return self

    def __exit__(self, *exc) -> None:
        self.kill()


def plant(*args: str) -> Program:
    return Program("plant_server", "--port", "0", *args).wait_ready()
