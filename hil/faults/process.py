"""``hil proxy`` as a child process, for the launcher and the fault suite::

    with ProxyProcess(upstream=("127.0.0.1", plant_port)) as proxy:   # ports from the OS
        controller connects to proxy.listen
        proxy.add_fault(FaultSpec("stall", "downstream", start_s=2, duration_s=0.1))
        proxy.stats()
"""

from __future__ import annotations

from hil.runners.launcher import Child, address_of
from hil.faults.api import ControlClient
from hil.faults.addresses import format_address
from hil.faults.spec import FaultSpec

READY_TIMEOUT_S = 20.0


class ProxyProcess:
    """Start ``python -m hil proxy`` and wait for its ready line; ``listen`` and ``control``
    are the bound addresses, ``client`` a :class:`ControlClient` on the control API."""

    def __init__(self, *, upstream: tuple[str, int], listen: tuple[str, int] = ("127.0.0.1", 0),
                 control: tuple[str, int] = ("127.0.0.1", 0), n: int = 6, wire: str = "raw",
                 seed: int = 0, faults: tuple = (), extra_args: tuple = (), echo_stderr=None,
                 ready_timeout_s: float = READY_TIMEOUT_S) -> None:
        args = ["proxy", "--listen", format_address(listen), "--upstream", format_address(upstream),
                "--control", format_address(control), "--n", str(n), "--wire", wire,
                "--seed", str(seed), *extra_args]
        for spec in faults:
            args += ["--fault", spec.to_text() if isinstance(spec, FaultSpec) else str(spec)]
        self.child = Child("hil proxy", "hil", args, echo_stderr)
        line = self.child.wait_ready(ready_timeout_s)
        self.listen = address_of(line)
        self.control = address_of(line, "control")
        self.client = ControlClient(*self.control)

    def add_fault(self, spec: "FaultSpec | dict | str") -> dict:
        return self.client.add(spec)

    def update_fault(self, name: str, **changes) -> dict:
        return self.client.update(name, **changes)

    def remove_fault(self, name: str) -> dict:
        return self.client.remove(name)

    def clear_faults(self) -> list:
        return self.client.clear()

    def stats(self) -> dict:
        return self.client.stats()

    @property
    def stderr(self) -> str:
        return "".join(self.child.err)

    def stop(self) -> int:
        """SIGINT (the proxy closes its connections and exits 0), SIGKILL if it hangs."""
        return self.child.stop()

    def __enter__(self) -> "ProxyProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
