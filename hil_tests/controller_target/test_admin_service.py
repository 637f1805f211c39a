"""AdminServer's control-thread side (``service``) and the status it serves, on a SimClock:
snapshot age, a fresh one at the next tick boundary, the settle after a change. No
sockets, no sleeps: the "tick boundary" is a call to ``service`` the test makes."""

from __future__ import annotations

import asyncio
import concurrent.futures
import json

from controller_target import admin as admin_mod
from controller_target.admin import STATUS_MAX_AGE_S, AdminServer
from controller_target.admin_requests import parse_request
from controller_target.firmware import Firmware
from controller_target.program import nominal_model
from hil_config.schema import from_dict
from hil_timing.clock import SimClock


class Rig:
    def __init__(self) -> None:
        cfg = from_dict({})
        self.fw = Firmware(cfg, nominal_model(cfg))
        self.clock = SimClock(100.0)
        self.admin = AdminServer("127.0.0.1", 0, n=self.fw.n, period_s=self.fw.T,
                                 clock=self.clock)
        self.snapshots = 0

    def snapshot(self) -> dict:
        self.snapshots += 1
        return {"firmware": self.fw.snapshot()}

    def boundary(self) -> None:
        """One tick boundary of the control loop."""
        self.admin.service(self.fw.apply_admin, self.snapshot, self.fw.state)


def status(rig: Rig, *, boundary_after: int | None = None) -> dict:
    """Ask for a status; ``boundary_after``: the loop reaches a tick boundary after that
    many event-loop turns (None: it never does)."""
    async def main():
        rig.admin._loop = asyncio.get_running_loop()
        task = asyncio.ensure_future(rig.admin._status())
        for turn in range(50):
            await asyncio.sleep(0)
            if task.done():
                break
            if boundary_after is not None and turn == boundary_after:
                rig.boundary()
        reply = await task
        return json.loads(reply) if isinstance(reply, bytes) else reply
    return asyncio.run(main())


def test_a_snapshot_is_published_when_asked_for_or_the_state_changes_only():
    rig = Rig()
    rig.boundary()                      # first boundary: the state is new -> published
    assert rig.snapshots == 1
    rig.boundary()
    assert rig.snapshots == 1           # nothing asked, nothing changed
    rig.admin.snapshot_wanted = True
    rig.boundary()
    assert rig.snapshots == 2 and not rig.admin.snapshot_wanted


def test_a_fresh_snapshot_is_served_at_once_and_formatted_once():
    rig = Rig()
    rig.boundary()
    rig.clock.advance(STATUS_MAX_AGE_S / 2)
    a, b = status(rig), status(rig)
    assert a == b and a["ok"] and rig.snapshots == 1 and "snapshot_age_s" not in a
    assert rig.admin._formatted[0] is rig.admin._snapshot


def test_an_old_snapshot_waits_for_the_next_tick_boundary():
    rig = Rig()
    rig.boundary()
    t_old = rig.admin._snapshot[0]
    rig.clock.advance(2 * STATUS_MAX_AGE_S)
    reply = status(rig, boundary_after=2)
    assert reply["ok"] and rig.snapshots == 2
    assert rig.admin._snapshot[0] == t_old + 2 * STATUS_MAX_AGE_S   # taken at that boundary


def test_a_loop_that_does_not_tick_gets_the_newest_snapshot_with_its_age(monkeypatch):
    monkeypatch.setattr(admin_mod, "SNAPSHOT_WAIT_S", 0.0)   # do not wait (real time)
    rig = Rig()
    rig.boundary()
    rig.clock.advance(1.5)              # the loop is blocked (waiting for the plant)
    reply = status(rig)
    assert reply["ok"] and reply["snapshot_age_s"] == 1.5 and rig.snapshots == 1


def test_after_a_change_the_status_shows_the_next_ticks_state():
    """An estop applied at a boundary: its consequences settle within a tick, so a status
    asked right after waits for the next boundary's snapshot even though one is fresh."""
    rig = Rig()
    rig.boundary()
    fut = concurrent.futures.Future()
    rig.admin.requests.put((parse_request({"cmd": "estop"}, rig.fw.n, rig.fw.T), fut))
    rig.boundary()                      # applied, published, settling
    assert fut.result(0)["ok"] and rig.snapshots == 2
    reply = status(rig, boundary_after=1)
    assert reply["ok"] and rig.snapshots == 3     # not the one published with the change
    rig.clock.advance(STATUS_MAX_AGE_S / 4)
    status(rig)
    assert rig.snapshots == 3           # settled: fresh snapshots are served again
