"""The rig of a fault-matrix row: plant_server, the fault proxy and controller_target as
three OS processes on loopback, the controller connected through the proxy.

A :class:`Rig` starts the three for one row, lets the row watch the controller through its
admin port (:meth:`Rig.status`, :meth:`Rig.wait_state`), add and remove faults, and at the
end collects the reports: the controller's JSON report and the plant's ``--stats``
counters. What a row makes of them is in :mod:`hil.faults.rows`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

from hil.admin_client import request
from hil.errors import UserError
from hil.runners.launcher import Child, address_of
from hil.scenarios.assemble import effective_config, write_config
from hil.faults.process import ProxyProcess
from hil.faults.spec import FaultSpec


class Rig:
    """plant + proxy + controller for one row, all three real processes on loopback."""

    def __init__(self, workdir: Path, *, mode: str = "lockstep", wire: str = "raw",
                 overrides: dict | None = None, faults: tuple = (), seed: int = 1) -> None:
        self.workdir = Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        # the seed's bare PD + G: the matrix's figures (docs/faults.md) judge the feedback loop
        # against delays and stalls, which the default law's feed-forwards would mask
        o = {"link.mode": mode, "link.wire": wire, "link.port": 0, "link.admin_port": 0,
             "controller.computed_torque_ff": False, "controller.friction.compensation": "none"}
        o.update(overrides or {})
        cfg, _ = effective_config(None, None, o)
        self.cfg = cfg
        self.cfg_path = write_config(cfg, self.workdir / "session.toml")
        self.stats_path = self.workdir / "plant_stats.json"
        self.report_path = self.workdir / "controller_report.json"
        self.plant = self.proxy = self.controller = None
        try:
            self.plant = Child("plant", "plant_server", ["--config", str(self.cfg_path), "--stats",
                                                         str(self.stats_path)],
                               log_path=self.workdir / "plant.log")
            self.plant_address = address_of(self.plant.wait_ready())
            self.proxy = ProxyProcess(upstream=self.plant_address, n=6, wire=wire, seed=seed,
                                      faults=faults)
            host, port = self.proxy.listen
            self.controller = Child("controller", "controller_target",
                                    ["--config", str(self.cfg_path), "--connect", f"{host}:{port}",
                                     "--report", str(self.report_path)],
                                    log_path=self.workdir / "controller.log")
            self.admin = address_of(self.controller.wait_ready(), "admin")
        except BaseException:
            self.kill()  # what had started: a row that cannot start leaves no process behind
            raise
        self.t_start = time.monotonic()

    def __enter__(self) -> "Rig":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        """A row that fails half-way kills the three processes; one that got to its end has
        stopped them itself (:meth:`stop`, :meth:`finish`) to read their reports."""
        if exc_type is not None:
            self.kill()

    # ------------------------------------------------------------------ observation
    def status(self) -> dict:
        return request(self.admin, {"cmd": "status"}, timeout_s=5.0)

    def command(self, cmd: str) -> dict:
        return request(self.admin, {"cmd": cmd}, timeout_s=5.0)

    def wait_state(self, states: tuple[str, ...] | str, timeout_s: float = 20.0,
                   min_t_s: float = 0.0) -> dict:
        states = (states,) if isinstance(states, str) else states
        deadline = time.monotonic() + timeout_s
        st: dict = {}
        while time.monotonic() < deadline:
            try:
                st = self.status()
            except UserError:
                st = {}
            if st.get("state") in states and st.get("t_s", 0) >= min_t_s:
                return st
            if self.controller.returncode is not None:
                break
            time.sleep(0.02)
        raise RowFailed(f"controller did not reach {'/'.join(states)} within {timeout_s:g} s "
                        f"(last state {st.get('state')}, t = {st.get('t_s')}); {self.log_tails()}")

    def log_tails(self, lines: int = 3) -> str:
        """The last lines each process logged, for a row that failed."""
        parts = []
        for name, child in (("plant", self.plant), ("proxy", self.proxy.child),
                            ("controller", self.controller)):
            tail = [x.strip() for x in list(child.err)[-lines:] if x.strip()]
            parts.append(f"{name}: " + (" | ".join(tail) if tail else "(nothing)"))
        return "; ".join(parts)

    def inject(self, spec: FaultSpec) -> float:
        """Add a fault now; returns the controller's time (t_s) at injection."""
        before = self.status() if self.admin else {"t_s": 0.0}
        t0 = time.monotonic()
        self.proxy.add_fault(spec)
        return before["t_s"] + (time.monotonic() - t0) / 2

    def wait_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Poll ``done()`` (it may ask the admin port or the proxy; a request that fails counts
        as not yet) until it holds, ``timeout_s`` passes or the controller exits."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.controller.returncode is None:
            try:
                if done():
                    return True
            except UserError:  # the admin port or the proxy's control API did not answer
                pass
            time.sleep(0.05)
        return False

    def reconnected(self) -> bool:
        """The controller has reconnected to the plant at least once (admin status)."""
        return self.status().get("timing", {}).get("reconnects", 0) >= 1

    def proxy_connections(self) -> int:
        """Connections the proxy has accepted so far (a reconnect is a new one)."""
        return self.proxy.stats()["connections"]["total"]

    def finish(self, timeout_s: float = 60.0) -> tuple[dict | None, dict | None]:
        """Wait for the controller to end (or stop it), then stop the plant; (report, stats)."""
        try:
            self.controller.proc.wait(timeout_s)
        except Exception:
            pass
        return self.stop()

    def stop(self) -> tuple[dict | None, dict | None]:
        """Stop the controller (its report is written), the proxy and the plant (its
        counters are written); (report, stats), each None if it could not be read."""
        self.controller.stop()
        self.proxy.stop()
        self.plant.stop()
        return read_json(self.report_path), read_json(self.stats_path)

    def kill(self) -> None:
        for p in (self.controller, self.plant):
            if p is not None:
                p.kill()
        try:
            if self.proxy is not None:
                self.proxy.stop()
        except Exception:
            pass


class RowFailed(AssertionError):
    """A row could not get the session it needs (the controller never reached a state)."""


def read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def lockstep_baseline(workdir: Path, cache: dict, wire: str = "raw", duration: float = 1.5) -> dict:
    key = ("baseline", wire, duration)
    if key not in cache:
        rig = Rig(workdir / f"baseline-{wire}", mode="lockstep", wire=wire,
                  overrides={"scenario.duration_s": duration})
        cache[key], _ = rig.finish()
    return cache[key]


def running_rig(workdir: Path, attempts: int = 3, **kw) -> tuple[Rig, int]:
    """A realtime rig that reached RUNNING (t >= 0.5 s) without tripping on its own.

    With the seed's 5 ms stale-data limit a multi-millisecond VM stall trips the e-stop by
    itself now and then; a row must see the fault it injects, not that. Such a start is
    discarded (and counted in the row's figures) and the session started again."""
    spurious = 0
    for attempt in range(attempts):
        with Rig(workdir / f"attempt{attempt}", **kw) as rig:
            rig.wait_state(("RUNNING", "SAFE_STOP"), min_t_s=0.5)
            if rig.status()["state"] == "RUNNING":
                return rig, spurious
            spurious += 1
            rig.stop()
    raise RowFailed(f"the session tripped by itself {spurious} times before the fault was "
                    "injected (VM stalls longer than the stale-data limit)")
